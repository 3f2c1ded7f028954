"""``precomputed``: detections read from a JSON file (BOP's default detections format).

BOP publishes default detections for its test sets (COCO-style JSON: scene_id,
image_id, category_id, score, bbox, segmentation as RLE, time); this detector
replays such a file, or one that ``posekit.detections_io.write_detections``
wrote, so any detector's output can feed the pose stage.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

from posekit.detections_io import (
    SCORE_TOLERANCE,
    DetectionRecord,
    read_detection_records,
)
from posekit.errors import DatasetError
from posekit.interfaces import Detector
from posekit.params import Param, ParamSpec
from posekit.types import Detection, Frame

if TYPE_CHECKING:  # pragma: no cover
    from posekit.datasets import BopSplit

__all__ = ["PRECOMPUTED_PARAMS", "PrecomputedDetector"]

PRECOMPUTED_PARAMS = ParamSpec(
    Param("path", "", "the detections JSON file; {dataset} and {split} are replaced by the split's names"),
    Param("min_score", 0.0, "detections scoring below this are dropped", min=0, max=1),
    Param("score_tolerance", SCORE_TOLERANCE, "scores up to this far outside [0, 1] are clipped into it",
          min=0, max=1),
)


class PrecomputedDetector(Detector):
    """Replays detections from a file.

    Parameters (``self.params``):
        path: the JSON file. ``{dataset}`` and ``{split}`` are replaced by the
            split's dataset name and split name; a relative path is looked up in
            the working directory, then in the dataset folder.
        min_score: detections scoring below this are dropped.
        score_tolerance: scores up to this far outside [0, 1] are clipped into it.
    """

    name: ClassVar[str] = "precomputed"
    params_spec = PRECOMPUTED_PARAMS

    def __init__(self, **params) -> None:
        super().__init__(**params)
        self._records: dict[tuple[int, int], list[DetectionRecord]] | None = None
        self._resolved: Path | None = None
        self.times: dict[tuple[int, int], float] = {}

    def resolve_path(self, split: BopSplit | None = None) -> Path:
        """The file this detector reads, for ``split`` (see the ``path`` parameter)."""
        raw = str(self.params["path"])
        if not raw:
            raise DatasetError("precomputed detector: set its 'path' parameter to a detections JSON file")
        if split is not None:
            raw = raw.replace("{dataset}", split.dataset.name).replace("{split}", split.name)
        path = Path(raw).expanduser()
        if not path.is_absolute() and not path.exists() and split is not None:
            candidate = split.dataset.root / path
            if candidate.exists():
                return candidate
        return path

    def setup(self, split: BopSplit) -> None:
        """Read the file for ``split`` (masks stay run-length encoded until asked for).

        A file with detections of none of the split's target images (another dataset's or split's,
        or an empty list) is a DatasetError: every image would get no detection and no pose, silently.
        A file covering some of them is kept (the others get none).
        """
        path = self.resolve_path(split)
        self._load(path)
        targets = set(split.target_keys())
        assert self._records is not None
        if not targets or targets & set(self._records):
            return
        first = ", ".join(f"{s}/{i}" for s, i in sorted(targets)[:3])
        if not self._records:
            raise DatasetError(f"{path}: the file has no detections; the target images of "
                               f"{split.dataset.name}/{split.name} ({first}, ...) would get no pose")
        theirs = ", ".join(f"{s}/{i}" for s, i in sorted(self._records)[:3])
        raise DatasetError(
            f"{path}: none of its detections is of a target image of {split.dataset.name}/{split.name}: it has "
            f"images {theirs}, ... (scene/image), the split {first}, ...: detections of another dataset or split? "
            f"(in the path, {{dataset}} and {{split}} stand for the split's names)")

    def _load(self, path: Path) -> None:
        self._records, self.times = read_detection_records(path, float(self.params["score_tolerance"]))
        self._resolved = path

    def detect(self, frame: Frame) -> list[Detection]:
        """The file's detections of ``frame``'s image (empty if it has none), masks at the frame's size.

        A detection whose mask has another size than the frame, or whose RLE does
        not decode, is left out and listed in :attr:`dropped` as (reason, message)
        naming the file and entry; the image's other detections are kept.
        """
        if self._records is None:
            self._load(self.resolve_path())
        size = (frame.camera.height, frame.camera.width)
        #: (reason, message) per detection of the last frame that was left out (the pipeline counts them).
        self.dropped: list[tuple[str, str]] = []
        out = []
        for rec in self._records.get(frame.key, []):
            if rec.score < float(self.params["min_score"]):
                continue
            if tuple(rec.size) != size:
                why = (f"{rec.source} (obj_id {rec.obj_id}): mask is {rec.size[1]}x{rec.size[0]}, but image "
                       f"{frame.key} is {size[1]}x{size[0]}: detections of another dataset?")
                self.dropped.append(("mask of wrong size", why))
                continue
            try:
                out.append(rec.decode())
            except DatasetError as exc:
                self.dropped.append(("bad segmentation", f"{exc} (obj_id {rec.obj_id})"))
        return out
