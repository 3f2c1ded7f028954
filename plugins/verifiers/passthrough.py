"""The ``none`` verifier: hypotheses pass unchanged (no symmetry resolution)."""
from __future__ import annotations

from collections.abc import Mapping, Sequence

from posekit.interfaces import SymmetryResolver
from posekit.types import Frame, ObjectModel, PoseHypothesis


class PassThrough(SymmetryResolver):
    """Returns its input: the configuration without a symmetry resolver."""

    name = "none"

    def resolve(
        self,
        frame: Frame,
        hypotheses: Sequence[PoseHypothesis],
        models: Mapping[int, ObjectModel],
    ) -> list[PoseHypothesis]:
        return list(hypotheses)
