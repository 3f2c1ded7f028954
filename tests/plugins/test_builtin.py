"""posekit's own registration: trainable detectors are records with a Trainable capability, data only."""
from __future__ import annotations

import subprocess
import sys

import pytest

from posekit.manager import get_record, list_trainable


def test_the_trainable_records():
    recs = {r.name: r for r in list_trainable()}
    assert set(recs) >= {"maskrcnn", "retinamask"}
    assert recs["maskrcnn"].trainable.levels == (2, 6) and recs["retinamask"].trainable.levels == (2, 7)
    assert recs["maskrcnn"].trainable.epoch_cost == 1.0 and recs["retinamask"].trainable.epoch_cost > 1.0
    assert get_record("detector", "oracle").trainable is None and not get_record("detector", "oracle").selectable
    assert get_record("detector", "precomputed").selectable


@pytest.mark.parametrize("name", ["maskrcnn", "retinamask"])
def test_architectures_load_only_when_asked(name):
    code = (f"import sys; from posekit.manager import get_trainable; r = get_trainable({name!r}); "
            "assert 'torch' not in sys.modules, 'the record imported torch'; "
            "from posekit.training.models import Architecture, architecture; "
            f"assert isinstance(architecture({name!r}), Architecture); print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "ok", out.stderr


def test_a_record_checks_its_trainable_capability():
    from posekit.hookspecs import PluginRecord, Trainable

    with pytest.raises(ValueError, match="only a detector can be trainable"):
        PluginRecord("x", "pose", "m:C", trainable=Trainable("m:A"))
    with pytest.raises(ValueError, match="'module:attr'"):
        Trainable("no-colon")
    with pytest.raises(ValueError, match="2 <= lowest <= 5"):
        Trainable("m:A", levels=(1, 6))
    with pytest.raises(ValueError, match="epoch_cost must be > 0"):
        Trainable("m:A", epoch_cost=0)


def test_not_trainable_is_a_clear_error():
    from posekit.errors import PluginError
    from posekit.manager import get_trainable

    with pytest.raises(PluginError, match="detector 'oracle' .* cannot be trained; trainable detectors: maskrcnn"):
        get_trainable("oracle")
