"""``oracle``: the ground-truth visible masks of a frame, to measure the pose stage alone.

With perfect detections, the errors left in a pose evaluation are the pose
estimator's (and the verifier's) own.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

from posekit.errors import PluginError
from posekit.interfaces import Detector
from posekit.params import Param, ParamSpec
from posekit.types import Detection, Frame

if TYPE_CHECKING:  # pragma: no cover
    from posekit.datasets import BopSplit

__all__ = ["OracleDetector", "ORACLE_PARAMS"]

ORACLE_PARAMS = ParamSpec(
    Param("min_visib_fract", 0.0, "instances less visible than this (visib_fract) are left out; "
          "0 keeps every instance with a visible pixel", min=0, max=1),
)


class OracleDetector(Detector):
    """One detection per ground-truth instance with a non-empty visible mask (score 1.0).

    Parameters (``self.params``):
        min_visib_fract: instances less visible than this (scene_gt_info.json's
            visib_fract) are left out; 0 keeps every instance with a visible pixel.
    """

    name: ClassVar[str] = "oracle"
    params_spec = ORACLE_PARAMS

    def __init__(self, **params) -> None:
        super().__init__(**params)
        self._split: BopSplit | None = None
        self._keys: set[tuple[int, int]] = set()

    def setup(self, split: BopSplit) -> None:
        """Keep ``split``: its ground truth is what :meth:`detect` returns."""
        self._split = split
        self._keys = set(split.image_keys())

    def detect(self, frame: Frame) -> list[Detection]:
        """The GT instances of ``frame``'s (scene_id, im_id) in the split given to :meth:`setup`.

        Raises:
            PluginError: without :meth:`setup`; for a frame that is not in the split;
                for masks of another size than the frame.
        """
        split = self._split
        if split is None:
            raise PluginError("oracle detector: call setup(split) before detect(); it reads that split's GT masks")
        if frame.key not in self._keys:
            raise PluginError(f"oracle detector: scene {frame.scene_id} image {frame.im_id} is not in split "
                              f"{split.name!r} of {split.dataset.name} ({split.path}); "
                              "set it up with the frame's split")
        min_visib = float(self.params["min_visib_fract"])
        size = (frame.camera.height, frame.camera.width)
        out = []
        for gt in split.gt(frame.scene_id, frame.im_id):
            if gt.visib_fract >= 0 and gt.visib_fract < min_visib:
                continue
            mask = split.mask(frame.scene_id, frame.im_id, gt.gt_index)
            if mask.shape != size:
                raise PluginError(f"oracle detector: {split.path} scene {frame.scene_id} image {frame.im_id}: "
                                  f"mask {gt.gt_index} is {mask.shape[1]}x{mask.shape[0]}, "
                                  f"frame is {size[1]}x{size[0]}")
            if mask.any():
                out.append(Detection.from_mask(gt.obj_id, 1.0, mask))
        return out
