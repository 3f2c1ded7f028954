"""Profiles: the kinds of synthetic dataset, mirroring the BOP core datasets.

A :class:`Profile` names its objects (see :mod:`posekit.synth.objects`) and
how scenes are made of them: how many targets and distractors, heaped in a
bin or spread on a table, and the range of camera poses.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import PosekitError

__all__ = ["Profile", "PROFILES", "get_profile", "SplitSize", "QUICK_SIZES", "FULL_SIZES", "parse_sizes"]


@dataclass(frozen=True)
class SplitSize:
    """Number of scenes and images per scene of one split."""

    scenes: int
    images: int


#: ``--quick``: small enough for tests and the demo.
QUICK_SIZES: dict[str, SplitSize] = {"train_pbr": SplitSize(2, 10), "val": SplitSize(2, 10), "test": SplitSize(2, 10)}
#: The default size.
FULL_SIZES: dict[str, SplitSize] = {"train_pbr": SplitSize(10, 50), "val": SplitSize(4, 10), "test": SplitSize(6, 10)}


def parse_sizes(text: str, base: dict[str, SplitSize]) -> dict[str, SplitSize]:
    """``"train_pbr=4x25,val=2x10"`` -> sizes, other splits as in ``base``; a split with 0 scenes is left out."""
    out = dict(base)
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            name, size = part.split("=")
            scenes, images = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise PosekitError(f"--sizes: cannot read {part!r}; write SPLIT=SCENESxIMAGES, "
                               "e.g. train_pbr=4x25") from None
        if name not in base:
            raise PosekitError(f"--sizes: unknown split {name!r}; splits are {', '.join(base)}")
        if scenes < 0 or images < 1:
            raise PosekitError(f"--sizes: {part!r}: need scenes >= 0 and images >= 1")
        out[name] = SplitSize(scenes, images)
    return {k: v for k, v in out.items() if v.scenes > 0}


@dataclass(frozen=True)
class Profile:
    """How the scenes of one synthetic dataset are made.

    Attributes:
        name: profile name (``lmo-like``, ...).
        summary: one line.
        targets: (min, max) distinct target objects per scene (clipped to the catalogue).
        copies: (min, max) instances of each chosen target.
        distractors: (min, max) non-target objects per scene.
        drop_radius_mm: targets are dropped within this radius of the table centre.
        distance_mm: (min, max) camera distance to the look-at point.
        elevation_deg: (min, max) camera elevation above the table.
        bin: heap the targets in a bin (IC-BIN-like) instead of spreading them on the table.
        walls: (min, max) textured walls behind the table.
        ycb_distractors: fraction of distractors that are YCB scans (the rest are primitives).
    """

    name: str
    summary: str
    targets: tuple[int, int]
    copies: tuple[int, int] = (1, 1)
    distractors: tuple[int, int] = (3, 6)
    drop_radius_mm: float = 200.0
    distance_mm: tuple[float, float] = (600.0, 1000.0)
    elevation_deg: tuple[float, float] = (25.0, 75.0)
    bin: bool = False
    walls: tuple[int, int] = (0, 2)
    ycb_distractors: float = 0.5


PROFILES: dict[str, Profile] = {
    p.name: p
    for p in (
        Profile("lmo-like", "textured household objects (YCB scans) in clutter with occlusion (LM-O-like)",
                targets=(6, 8), distractors=(4, 7), drop_radius_mm=140.0, distance_mm=(650.0, 1000.0)),
        Profile("tless-like", "texture-less industrial parts, symmetric and similar to each other (T-LESS-like)",
                targets=(5, 9), copies=(1, 2), distractors=(3, 6), drop_radius_mm=110.0,
                distance_mm=(500.0, 800.0), elevation_deg=(30.0, 80.0), ycb_distractors=0.0),
        Profile("icbin-like", "heaps of many instances of two objects in a bin (IC-BIN-like)",
                targets=(2, 2), copies=(5, 9), distractors=(0, 2), distance_mm=(700.0, 1000.0),
                elevation_deg=(50.0, 85.0), bin=True),
        Profile("ycbv-like", "textured objects with symmetric shapes and asymmetric textures (YCB-V-like)",
                targets=(4, 6), distractors=(3, 6), drop_radius_mm=150.0, distance_mm=(600.0, 1000.0),
                elevation_deg=(25.0, 70.0)),
    )
}


def get_profile(name: str) -> Profile:
    """The profile called ``name``; an unknown name raises PosekitError listing the profiles."""
    try:
        return PROFILES[name]
    except KeyError:
        raise PosekitError(f"unknown synth profile {name!r}; profiles are: {', '.join(PROFILES)}") from None
