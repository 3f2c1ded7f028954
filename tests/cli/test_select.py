"""`posekit select`: bad input is one line and exit code 2, before any training."""
from __future__ import annotations

import pytest

from posekit.cli import main


@pytest.mark.parametrize("args,message", [
    (["--param", "detector.nope=1"], "none of the detector candidates"),
    (["--param", "pose.icp=maybe"], "parameter icp='maybe' is not allowed"),
    (["--param", "train.epochs=abc"], "training setting epochs='abc' is invalid"),
    (["--poses", "ppf-full"], "pose plugin 'ppf-full' uses no detector"),
    (["--detectors", "oracle"], "reads the ground truth"),
    (["--verifiers", "none,nope"], "no verifier plugin named 'nope'"),
    (["--keep", "0"], "Invalid value for '--keep'"),
    (["--max-time", "0"], "Invalid value for '--max-time'"),
])
def test_bad_input(tiny_root, tmp_path, args, message, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        main(["select", "--dataset", str(tiny_root), "--quick", *args])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "registry.toml").exists() and not list(tmp_path.rglob("checkpoint.pt"))
