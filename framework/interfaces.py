"""The three plugin interfaces: detector, pose estimator, verifier.

A plugin is a class with a ``name`` and keyword parameters. It is built by
:func:`posekit.get_plugin`, which fills in the defaults its registration
record declares and checks every value against their typed declaration
(:class:`~posekit.params.ParamSpec`); a class that sets ``params_spec`` to the
same declaration gets the same defaults and checks when built directly; :meth:`Plugin.setup` is called once with the dataset split
before the first frame, so a plugin can load models, ground truth (the oracle)
or trained weights.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from .params import ParamSpec
from .types import Detection, Frame, ObjectModel, PoseHypothesis

if TYPE_CHECKING:  # pragma: no cover
    from .datasets import BopSplit

__all__ = ["Plugin", "Detector", "PoseEstimator", "Verifier", "KINDS"]


class Plugin(ABC):
    """Common base: a name, its parameters, an optional one-time setup."""

    #: The name the plugin is registered under (set by each subclass).
    name: ClassVar[str] = ""
    #: The plugin kind: "detector", "pose" or "verifier".
    kind: ClassVar[str] = ""
    #: The typed parameter declaration (the registration record's), or None: parameters unchecked.
    params_spec: ClassVar[ParamSpec | None] = None

    def __init__(self, **params: Any) -> None:
        spec = type(self).params_spec
        if spec is not None:
            params = spec.resolve(params, owner=f"{self.kind} plugin {self.name!r}")
        self.params: dict[str, Any] = dict(params)

    def setup(self, split: BopSplit) -> None:  # noqa: B027 - optional hook
        """Prepare for frames of ``split`` (called once, before the first frame)."""

    def export_state(self) -> Any:
        """What :meth:`setup` built that is costly to rebuild (picklable), or None.

        Distributed runs call it once on the driver after :meth:`setup` and hand
        the value to every worker's :meth:`import_state`, so that workers do not
        rebuild it (PPF tables, for instance). Plugins without such state keep
        this default.
        """
        return None

    def import_state(self, state: Any) -> None:  # noqa: B027 - optional hook
        """Install a value of :meth:`export_state`; :meth:`setup` is called after it
        and must then skip what is already installed."""

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in sorted(self.params.items()))
        return f"{type(self).__name__}({args})"


class Detector(Plugin):
    """Stage one: find object instances in a frame (usually from its RGB)."""

    kind: ClassVar[str] = "detector"

    @abstractmethod
    def detect(self, frame: Frame) -> list[Detection]:
        """Return the instances in ``frame``: masks of the frame's size, scores in [0, 1]."""


class PoseEstimator(Plugin):
    """Stage two: recover poses from depth."""

    kind: ClassVar[str] = "pose"

    @abstractmethod
    def estimate(
        self,
        frame: Frame,
        detections: Sequence[Detection] | None,
        models: Mapping[int, ObjectModel],
    ) -> list[PoseHypothesis]:
        """Estimate poses.

        Args:
            frame: the RGB-D image; ``frame.instances`` (obj_id -> count, empty when
                unknown) says how many instances of each target the evaluation scores.
            detections: instances to estimate, one hypothesis list per detection of
                that detection's object; None searches the whole scene for every
                object in ``models``.
            models: the object models to consider, by obj_id.
        """


class Verifier(Plugin):
    """Optional stage three: pick among symmetric poses the one the image supports."""

    kind: ClassVar[str] = "verifier"

    @abstractmethod
    def verify(
        self,
        frame: Frame,
        hypotheses: Sequence[PoseHypothesis],
        models: Mapping[int, ObjectModel],
    ) -> list[PoseHypothesis]:
        """Return one hypothesis per input hypothesis, possibly with a different pose.

        ``frame.instances`` (obj_id -> count, empty when unknown) says how many of an
        object's hypotheses the evaluation scores: the best that many by score.
        """


#: Plugin kind -> interface class.
KINDS: dict[str, type[Plugin]] = {
    "detector": Detector,
    "pose": PoseEstimator,
    "verifier": Verifier,
}
