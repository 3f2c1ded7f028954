"""Registration: posekit finds this module through the ``posekit`` entry point."""
import posekit


@posekit.hookimpl
def posekit_plugins():
    yield posekit.PluginRecord(
        name="depth-blobs",
        kind="detector",
        factory="posekit_example_detector.detector:DepthBlobDetector",
        summary="example plugin: depth blobs above the dominant plane, one object id",
        defaults={"obj_id": 0, "min_height_mm": 8.0, "min_area_px": 150, "seed": 0},
    )
