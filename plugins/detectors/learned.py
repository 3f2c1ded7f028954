"""What every trainable detector plugin shares: finding the trained model, loading it, detecting.

A learned detector runs a trained model folder (weights.pt, model.onnx,
meta.json; see :mod:`posekit.training.store`): the one named by the ``model``
parameter, else the model store's entry for the dataset given to
:meth:`~LearnedDetector.setup` (``trainset`` picks the training set; empty: the
one of best validation mAP). ONNX Runtime runs it by default, torch on request.

A trainable detector's plugin class is a three-line subclass (its ``name`` is
the architecture a model folder must hold) whose record carries
:data:`LEARNED_PARAMS` (or a copy with other defaults) and a
:class:`~posekit.hookspecs.Trainable`; see ``posekit.plugins.detectors.maskrcnn``.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

from posekit.errors import PluginError
from posekit.interfaces import Detector
from posekit.params import Param, ParamSpec
from posekit.types import Detection, Frame

if TYPE_CHECKING:  # pragma: no cover
    from posekit.datasets import BopSplit
    from posekit.training.runtime import DetectorRuntime

__all__ = ["LearnedDetector", "LEARNED_PARAMS"]

#: Parameters of the learned detectors (their registration records carry them).
LEARNED_PARAMS = ParamSpec(
    Param("model", "", "a trained detector folder (train-detector --out); \"\" = the model store's entry"),
    Param("trainset", "", "with model \"\": the store entry's training set; \"\" = the best by validation mAP"),
    Param("store", "", "the model store folder; \"\" = $POSEKIT_STORE or ~/.cache/posekit/models"),
    Param("runtime", "onnx", "ONNX Runtime or torch", choices=("onnx", "torch")),
    # auto by measurement (docs/detectors.md, "int8 heads"): the quick detectors' inference 35-42 % faster on the CPU,
    # val and test mask mAP@0.5 within 0.012 of float32 on all four profiles.
    Param("precision", "auto", "int8: the heads' convolutions and matrix products in 8-bit integers (ONNX Runtime "
          "on the CPU, a model exported with them); auto = int8 where it runs and the model has it; fp32",
          choices=("auto", "fp32", "int8")),
    Param("device", "cpu", "device of the network", type="device"),
    # Low: the pose stage re-scores every detection (its score times the fit of the
    # recovered pose), so a weak detection of the right object still wins over a
    # confident one whose pose does not fit. Measured with a quick Mask R-CNN on
    # lmo-like (val mAP 0.21): AR 0.35 at 0.25, 0.43 at 0.05.
    Param("score_threshold", 0.05, "detections scoring lower are dropped", min=0, max=1),
    Param("mask_threshold", 0.5, "mask probability threshold after pasting", above=0, below=1),
    Param("max_detections", 30, "most detections per image, best first (each costs the pose stage a search); "
          "at most the network's own (train.max_detections, 30 by default)", min=1),
    Param("threads", 0, "intra-op threads of the runtime; 0 = its default", min=0),
)


class LearnedDetector(Detector):
    """A trained instance-segmentation network as a posekit detector.

    Subclasses set ``name`` (the trainable detector's, which a model folder's meta.json
    must name) and ``params_spec`` (their record's declaration).

    Parameters (``self.params``):
        model: a trained detector folder (as written by ``posekit train-detector --out``);
            "" takes the model store's entry for the dataset given to setup.
        trainset: with model "", the training set of the store entry ("cutpaste",
            "cutpaste+pbr"); "" takes the entry of best validation mAP.
        store: the model store folder ("" = $POSEKIT_STORE or ~/.cache/posekit/models).
        runtime: "onnx" (ONNX Runtime) or "torch".
        precision: "auto", "fp32" or "int8" (the heads in 8-bit integers; ONNX Runtime on the CPU).
        device: "cpu" or "cuda".
        score_threshold: detections scoring lower are dropped.
        mask_threshold: mask probability threshold after pasting.
        max_detections: most detections per image, best first (each costs the pose stage a
            search; BOP images hold up to about 20 target instances).
        threads: intra-op threads of the runtime (0: its default).
    """

    params_spec: ClassVar[ParamSpec] = LEARNED_PARAMS

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self._runtime: DetectorRuntime | None = None

    @property
    def model_dir(self):
        return None if self._runtime is None else self._runtime.path

    @property
    def precision(self) -> str | None:
        """What the loaded model runs in: "fp32", or "int8" (its heads); None before a model is loaded."""
        return None if self._runtime is None else self._runtime.precision

    @property
    def obj_ids(self) -> list[int] | None:
        """The objects the loaded model was trained for (meta.json's); None before a model is loaded."""
        return None if self._runtime is None else [int(o) for o in self._runtime.meta["obj_ids"]]

    @property
    def meta(self) -> dict[str, Any]:
        """The loaded model's meta.json (loads the ``model`` folder if not yet loaded)."""
        return self._loaded().meta

    def _load(self, folder) -> None:
        from posekit.training.runtime import DetectorRuntime

        runtime = DetectorRuntime(folder, self.params["runtime"], self.params["device"], int(self.params["threads"]),
                                  str(self.params["precision"]))
        found = runtime.meta.get("detector")
        if found != self.name:
            raise PluginError(f"{folder}: holds a {found} model, not {self.name}; "
                              f"use the {found} detector or another model folder")
        self._runtime = runtime

    def _loaded(self) -> DetectorRuntime:
        if self._runtime is None:
            if not self.params["model"]:
                raise PluginError(f"{self.name}: no model loaded; call setup(split) first, or give model=FOLDER")
            self._load(self.params["model"])
        assert self._runtime is not None
        return self._runtime

    def setup(self, split: BopSplit) -> None:
        """Load the model for ``split``'s dataset (``model`` folder, else the store's entry)."""
        from posekit.training.store import ModelStore

        if self.params["model"]:
            folder = self.params["model"]
        else:
            entry = ModelStore(self.params["store"] or None).get(split.dataset.name, self.name,
                                                                  self.params["trainset"] or None)
            folder = entry.path
        self._load(folder)
        check_objects(folder, self._runtime.meta, split.dataset)

    def detect(self, frame: Frame) -> list[Detection]:
        """Instances in ``frame``: masks of its size, scores in [0, 1], the dataset's obj_ids."""
        return self._loaded().detect(
            frame.rgb,
            score_threshold=float(self.params["score_threshold"]),
            mask_threshold=float(self.params["mask_threshold"]),
            max_detections=int(self.params["max_detections"]),
        )


#: Relative difference of an object's diameter (meta.json against models_info.json) that makes it another object.
DIAMETER_MATCH = 1e-3


def check_objects(folder, meta: Mapping[str, Any], dataset) -> None:
    """A :class:`PluginError` when the model in ``folder`` was trained on objects ``dataset`` does not have.

    An id the dataset lacks is one; so is an object of the same id with another diameter
    (meta.json records the training dataset's): a registry entry copied from another dataset, or
    ``detector.model`` naming another dataset's folder, ran that dataset's detector here, silently.
    A meta.json that predates the diameters is checked against its training dataset's
    models_info.json (``dataset_root``) where that folder still exists, else by the ids only.
    """
    name = f"{dataset.name!r} ({dataset.root})"
    unknown = sorted(set(int(o) for o in meta["obj_ids"]) - set(dataset.obj_ids))
    if unknown:
        raise PluginError(f"{folder}: trained on objects {unknown} that dataset {name} does not have; "
                          "train a detector for this dataset")
    for obj, trained in sorted(_trained_diameters(meta).items()):
        here = dataset.models_info.get(obj, {}).get("diameter")
        if here is None or abs(float(here) - trained) <= DIAMETER_MATCH * max(trained, float(here)):
            continue
        raise PluginError(
            f"{folder}: trained on dataset {meta.get('dataset')!r}, whose object {obj} has diameter {trained:g} mm; "
            f"object {obj} of dataset {name} has {float(here):g} mm: this detector was trained on other objects. "
            f"Point the registry entry (or detector.model) at a model of this dataset, or train one: "
            f"posekit train-detector --dataset {dataset.root}")


def _trained_diameters(meta: Mapping[str, Any]) -> dict[int, float]:
    """obj_id -> diameter (mm) of the objects the model was trained on, as far as meta.json tells."""
    if meta.get("diameters"):
        return {int(o): float(d) for o, d in meta["diameters"].items()}
    import json
    from pathlib import Path

    from posekit.datasets.bop import find_models_folder
    from posekit.errors import DatasetError

    try:
        root = Path(meta.get("dataset_root", ""))
        info = json.loads((root / find_models_folder(root) / "models_info.json").read_text())
        return {int(o): float(info[str(o)]["diameter"]) for o in meta["obj_ids"] if str(o) in info}
    except (OSError, ValueError, KeyError, TypeError, DatasetError):
        return {}
