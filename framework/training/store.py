"""The model store: trained detectors cached per dataset, detector and training set.

Layout::

    <store>/<dataset-name>/<detector>/<trainset>/
        weights.pt     {"spec": ModelSpec dict, "state_dict": ...} of the best epoch
        model.onnx     the exported inference graph
        meta.json      dataset, obj_ids, training set, input size, val mAP, posekit version, ...

The store is ``$POSEKIT_STORE`` when set, else ``~/.cache/posekit/models``; a
``store`` argument overrides both. ``+`` in a training-set name is kept (it is a
valid file-name character). This module does not import torch.
"""
from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import PluginError
from ..fileio import atomic_write

__all__ = ["STORE_ENV", "MODEL_FILES", "INT8_FILE", "store_root", "ModelStore", "StoreEntry", "load_meta", "write_meta"]

STORE_ENV = "POSEKIT_STORE"
META_FILE, WEIGHTS_FILE, ONNX_FILE = "meta.json", "weights.pt", "model.onnx"
MODEL_FILES = (META_FILE, WEIGHTS_FILE, ONNX_FILE)
#: The optional int8-heads model (:mod:`posekit.training.quantize`), beside the float32 one.
INT8_FILE = "model.int8.onnx"
_REQUIRED_META = ("dataset", "detector", "trainset", "obj_ids", "input_size", "spec")


def store_root(store: str | os.PathLike[str] | None = None) -> Path:
    """The store folder: ``store`` if given, else ``$POSEKIT_STORE``, else ``~/.cache/posekit/models``."""
    if store:
        return Path(store).expanduser()
    env = os.environ.get(STORE_ENV, "")
    if env:
        return Path(env).expanduser()
    return Path.home() / ".cache" / "posekit" / "models"


def load_meta(model_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check a trained detector folder's meta.json.

    Raises:
        PluginError: the folder or its meta.json is missing or incomplete.
    """
    folder = Path(model_dir)
    path = folder / META_FILE
    if not path.is_file():
        raise PluginError(f"{folder}: not a trained detector folder (no {META_FILE}); "
                          "train one with `posekit train-detector --dataset DIR --detector NAME --out DIR`")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise PluginError(f"{path}: cannot read: {exc}") from None
    missing = [k for k in _REQUIRED_META if k not in meta]
    if missing:
        raise PluginError(f"{path}: missing {', '.join(missing)}; retrain with `posekit train-detector`")
    return meta


def write_meta(model_dir: str | os.PathLike[str], meta: Mapping[str, Any]) -> Path:
    """Write meta.json atomically."""
    return atomic_write(Path(model_dir) / META_FILE, json.dumps(dict(meta), indent=2) + "\n")


@dataclass(frozen=True)
class StoreEntry:
    """One trained detector: its folder and metadata."""

    path: Path
    meta: Mapping[str, Any]

    @property
    def dataset(self) -> str:
        return str(self.meta["dataset"])

    @property
    def detector(self) -> str:
        return str(self.meta["detector"])

    @property
    def trainset(self) -> str:
        return str(self.meta["trainset"])

    @property
    def val_map(self) -> float:
        """Best validation mask mAP@0.5 during training (-1 when unknown)."""
        return float(self.meta.get("val_map50", -1.0))

    @property
    def onnx_path(self) -> Path:
        return self.path / ONNX_FILE


class ModelStore:
    """Trained detectors under one folder (see the module docstring for the layout)."""

    def __init__(self, root: str | os.PathLike[str] | None = None) -> None:
        self.root = store_root(root)

    def __repr__(self) -> str:
        return f"ModelStore({str(self.root)!r})"

    def entry_dir(self, dataset: str, detector: str, trainset: str) -> Path:
        for what, value in (("dataset", dataset), ("detector", detector), ("trainset", trainset)):
            if not value or "/" in value or value in (".", ".."):
                raise PluginError(f"model store: bad {what} name {value!r}")
        return self.root / dataset / detector / trainset

    def list(self, dataset: str | None = None, detector: str | None = None) -> list[StoreEntry]:
        """Complete entries (meta.json and model files present), sorted by dataset, detector, trainset."""
        out = []
        for meta_path in sorted(self.root.glob(f"{dataset or '*'}/{detector or '*'}/*/{META_FILE}")):
            folder = meta_path.parent
            if not all((folder / name).is_file() for name in MODEL_FILES):
                continue
            try:
                out.append(StoreEntry(folder, load_meta(folder)))
            except PluginError:
                continue  # a broken entry is skipped; find() says what is missing
        return out

    def find(self, dataset: str, detector: str, trainset: str | None = None) -> StoreEntry | None:
        """The entry for ``trainset``, or with ``trainset`` None the one of best validation mAP."""
        entries = [e for e in self.list(dataset, detector) if trainset in (None, "", e.trainset)]
        if not entries:
            return None
        return max(entries, key=lambda e: e.val_map)

    def get(self, dataset: str, detector: str, trainset: str | None = None) -> StoreEntry:
        """Like :meth:`find`, but a missing entry is a PluginError saying how to make it."""
        entry = self.find(dataset, detector, trainset)
        if entry is None:
            which = f" trained on {trainset}" if trainset else ""
            have = ", ".join(f"{e.detector}/{e.trainset}" for e in self.list(dataset)) or "none"
            raise PluginError(
                f"no trained {detector} detector{which} for dataset {dataset!r} in the model store {self.root} "
                f"(entries for it: {have}); run `posekit train-detector --dataset DIR --detector {detector}` "
                "or `posekit select`, or pass model=FOLDER"
            )
        return entry

    def save(self, model_dir: str | os.PathLike[str]) -> StoreEntry:
        """Copy a trained detector folder into its place in the store (replacing an older one)."""
        src = Path(model_dir)
        meta = load_meta(src)
        missing = [n for n in MODEL_FILES if not (src / n).is_file()]
        if missing:
            raise PluginError(f"{src}: incomplete trained detector, missing {', '.join(missing)}")
        dest = self.entry_dir(str(meta["dataset"]), str(meta["detector"]), str(meta["trainset"]))
        if dest.resolve() == src.resolve():
            return StoreEntry(dest, meta)
        dest.mkdir(parents=True, exist_ok=True)
        names = [WEIGHTS_FILE, ONNX_FILE, META_FILE]  # meta last: an entry is complete once it exists
        if (src / INT8_FILE).is_file():
            names.insert(2, INT8_FILE)
        else:  # an older entry's int8 heads are not this model's
            (dest / INT8_FILE).unlink(missing_ok=True)
        for name in names:
            with open(src / name, "rb") as fh:
                atomic_write(dest / name, lambda out, fh=fh: shutil.copyfileobj(fh, out), binary=True)
        return StoreEntry(dest, load_meta(dest))
