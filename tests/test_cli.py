import subprocess
import sys

from click.testing import CliRunner

from posekit import __version__
from posekit.cli import cli, main


def run(*args):
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def test_version():
    res = run("--version")
    assert res.exit_code == 0 and __version__ in res.output


def test_plugins_table_lists_builtins():
    res = run("plugins")
    assert res.exit_code == 0
    lines = res.output.splitlines()
    assert lines[0].split()[:3] == ["KIND", "NAME", "DISTRIBUTION"]
    assert any(line.split()[:3] == ["verifier", "none", "posekit"] for line in lines)


def test_plugins_cli_does_not_import_torch():
    code = "import sys; from posekit.cli import main; sys.argv=['posekit','plugins'];\ntry:\n main()\nexcept SystemExit: pass\nprint('TORCH' if 'torch' in sys.modules else 'OK')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().endswith("OK")


def test_user_error_is_one_line_without_traceback(capsys, monkeypatch):
    import pytest

    from posekit.cli import plugins as plugins_cmd
    from posekit.errors import PluginError

    def boom():
        raise PluginError("nothing here")

    monkeypatch.setattr("posekit.manager.plugin_table", boom)
    with pytest.raises(SystemExit) as exc:
        main(["plugins"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.strip() == "error: nothing here" and "Traceback" not in err
    assert plugins_cmd.command.name == "plugins"
