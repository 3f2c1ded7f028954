"""A selection task lost with its worker runs again on a fresh one and resumes from the last epoch's checkpoint."""
from __future__ import annotations

import json

import pytest

from tests.conftest import write_dist

from ._helpers import TINY

#: A trainable detector (Mask R-CNN's network) whose worker dies once, at the start of its second epoch.
DOOMED = {
    "doomed_plugin.__init__": """
        import posekit
        from posekit.plugins.detectors.learned import LEARNED_PARAMS

        @posekit.hookimpl
        def posekit_plugins():
            yield posekit.PluginRecord(
                name="doomed", kind="detector", factory="doomed_plugin.detector:DoomedDetector",
                summary="Mask R-CNN whose training process dies once", params=LEARNED_PARAMS,
                trainable=posekit.Trainable("doomed_plugin.model:ARCHITECTURE", levels=(2, 6)))
    """,
    "doomed_plugin.detector": """
        from posekit.plugins.detectors.learned import LEARNED_PARAMS, LearnedDetector

        class DoomedDetector(LearnedDetector):
            name = "doomed"
            params_spec = LEARNED_PARAMS
    """,
    "doomed_plugin.model": """
        import os
        from pathlib import Path

        from posekit.plugins.detectors.maskrcnn.model import MaskRCNNArchitecture

        class Doomed(MaskRCNNArchitecture):
            def build(self, spec):
                model = super().build(spec)
                forward = model.forward

                def dying_forward(images, targets=None):
                    marker = Path(os.environ["DOOMED_MARKER"])
                    if model.training and Path(os.environ["DOOMED_CHECKPOINT"]).exists() and not marker.exists():
                        marker.write_text(str(os.getpid()))
                        os._exit(3)  # as a killed worker: no exception, no cleanup
                    return forward(images, targets)

                model.forward = dying_forward
                return model

        ARCHITECTURE = Doomed()
    """,
}


@pytest.mark.slow
def test_a_lost_worker_resumes_training_from_its_checkpoint(plugin_site, tiny_root, tmp_path, monkeypatch, capfd):
    from posekit.executors import ProcessExecutor
    from posekit.selection import select

    write_dist(plugin_site, "doomed-detector", {"doomed": "doomed_plugin"}, modules=DOOMED)
    store = tmp_path / "store"
    folder = store / "tiny" / "doomed" / "cutpaste"
    monkeypatch.setenv("DOOMED_CHECKPOINT", str(folder / "checkpoint.pt"))
    monkeypatch.setenv("DOOMED_MARKER", str(tmp_path / "died"))
    messages = []
    (sel,) = select([tiny_root], tmp_path / "registry.toml", detectors=["doomed"], trainsets=["cutpaste"],
                    verifiers=["none"], setting="quick", train_overrides=TINY, val_images=1, store=store,
                    executor=ProcessExecutor(workers=1, max_attempts=2), work_dir=tmp_path / "sel",
                    echo=messages.append)
    assert (tmp_path / "died").is_file()  # the first worker died in its second epoch
    err = capfd.readouterr().err
    assert "resuming from" in err and "after epoch 1" in err
    assert err.count("epoch 1:") == 1 and err.count("epoch 2:") == 1  # epoch 1 was not trained again
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["epochs_run"] == 2 and meta["complete"] is True and len(meta["history"]) == 2
    assert any("doomed/cutpaste trained and scored" in m and "(2 attempts)" in m for m in messages)
    assert sel.winner.candidate.detector == "doomed" and sel.written
