"""The ``none`` verifier: hypotheses pass unchanged (no symmetry resolution)."""
from __future__ import annotations

from collections.abc import Mapping, Sequence

from posekit.interfaces import Verifier
from posekit.types import Frame, ObjectModel, PoseHypothesis


class NoVerifier(Verifier):
    """Returns its input: the configuration without a verifier."""

    name = "none"

    def verify(
        self,
        frame: Frame,
        hypotheses: Sequence[PoseHypothesis],
        models: Mapping[int, ObjectModel],
    ) -> list[PoseHypothesis]:
        return list(hypotheses)
