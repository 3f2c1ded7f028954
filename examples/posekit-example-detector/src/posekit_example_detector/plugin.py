"""Registration: posekit finds this module through the ``posekit`` entry point."""
import posekit


@posekit.hookimpl
def posekit_plugins():
    yield posekit.PluginRecord(
        name="depth-blobs",
        kind="detector",
        factory="posekit_example_detector.detector:DepthBlobDetector",
        summary="example plugin: depth blobs above the dominant plane, one object id",
        params=posekit.ParamSpec(
            posekit.Param("obj_id", 0, "the object id given to every blob; 0 = the split's first object", min=0),
            posekit.Param("min_height_mm", 8.0, "pixels this far in front of the table plane are foreground, mm",
                          above=0),
            posekit.Param("min_area_px", 150, "smaller blobs are dropped, pixels", min=1),
            posekit.Param("seed", 0, "seeds the RANSAC plane fit", min=0),
        ),
    )
