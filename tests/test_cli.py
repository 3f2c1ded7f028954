import re
import subprocess
import sys

import click
import pytest
from click.testing import CliRunner

from posekit import __version__
from posekit.cli import cli, main
from posekit.cli._common import ENVIRONMENT, DeviceType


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


# -- one CLI vocabulary (issue 15, items 11-12) ----------------------------------------------------------
COMMANDS = sorted(cli.list_commands(None))
#: The environment variables each command reads (and must name in its help).
READS = {"run": {"POSEKIT_REGISTRY", "POSEKIT_STORE", "POSEKIT_CACHE"},
         "compare": {"POSEKIT_REGISTRY", "POSEKIT_STORE", "POSEKIT_CACHE"},
         "select": {"POSEKIT_REGISTRY", "POSEKIT_STORE"}, "detect": {"POSEKIT_STORE"},
         "train-detector": {"POSEKIT_STORE"}, "plugins": {"POSEKIT_DISABLE_PLUGIN_AUTOLOAD"}}
#: Commands that draw no progress bar (every other one takes --quiet).
NO_PROGRESS = {"plugins", "show", "check"}


def _command(name):
    return cli.get_command(None, name)


def _options(name):
    return {opt: p for p in _command(name).params if isinstance(p, click.Option) and not p.hidden for opt in p.opts}


def _help(name):
    res = CliRunner().invoke(cli, [name, "--help"], terminal_width=100)
    assert res.exit_code == 0, res.output
    return res.output


def test_top_level_help_keeps_whole_descriptions_and_names_the_environment():
    res = CliRunner().invoke(cli, ["--help"], terminal_width=80)
    commands = res.output[res.output.index("Commands:"):]
    assert res.exit_code == 0 and "..." not in commands
    for name in COMMANDS:
        first = _command(name).get_short_help_str(limit=10_000)
        assert " ".join(first.split()) in " ".join(res.output.split()), name
    for var in ENVIRONMENT:
        assert var in res.output
    assert "Exit codes:" in res.output and "3    finished, but some images were skipped" in res.output


@pytest.mark.parametrize("name", COMMANDS)
def test_every_help_ends_with_examples_and_names_what_it_reads(name):
    text = _help(name)
    assert "Examples:" in text, name
    examples = text[text.index("Examples:"):].split("Environment:")[0].splitlines()[1:]
    commands = [line.strip() for line in examples if line.strip()]
    assert all(re.match(r"(\w+=\S+ )?posekit ", c) for c in commands), commands
    assert any(re.match(rf"(\w+=\S+ )?posekit {name}( |$)", c) for c in commands), commands
    for var in READS.get(name, set()):
        assert var in text, (name, var)
    assert _command(name).context_settings.get("show_default") is True, name
    for p in _command(name).params:
        assert not re.search(r"\(default|\[default", p.help or "", re.IGNORECASE), (name, p.name, p.help)


@pytest.mark.parametrize("name", COMMANDS)
def test_every_option_follows_the_vocabulary(name):
    opts = _options(name)
    assert not any(isinstance(p, click.Argument) for p in _command(name).params), f"{name} takes a positional"
    if "--out" in opts:
        t = opts["--out"].type
        assert isinstance(t, click.Path) and not t.dir_okay and opts["--out"].metavar == "FILE", name
    if "--out-dir" in opts:
        t = opts["--out-dir"].type
        assert isinstance(t, click.Path) and not t.file_okay and opts["--out-dir"].metavar == "DIR", name
    if "--dataset" in opts:
        t = opts["--dataset"].type
        assert isinstance(t, click.Path) and not t.file_okay and opts["--dataset"].metavar == "DIR", name
    if "--param" in opts:
        assert opts["--param"].metavar == "KIND.KEY=VALUE" and opts["--param"].multiple, name
    if "--device" in opts:
        assert isinstance(opts["--device"].type, DeviceType), name
    if "--store" in opts:
        t = opts["--store"].type
        assert isinstance(t, click.Path) and not t.file_okay and opts["--store"].metavar == "DIR", name
    if "--registry" in opts:
        t = opts["--registry"].type
        assert isinstance(t, click.Path) and not t.dir_okay and opts["--registry"].metavar == "FILE", name
    if "--limit" in opts:
        t = opts["--limit"].type
        assert isinstance(t, click.IntRange) and t.min == 1 and opts["--limit"].default is None, name
    if "--split" in opts:
        assert opts["--split"].help and opts["--split"].default is not None, name
    if name not in NO_PROGRESS:
        assert "--quiet" in opts, f"{name} has no --quiet"


def test_show_takes_the_dataset_by_option_and_symmetries_takes_dataset_or_models():
    assert "--dataset" in _options("show") and "--dataset" in _options("symmetries")
    assert "bare" in (_options("symmetries")["--models"].help or "")
    res = CliRunner().invoke(cli, ["show", "some/folder"])
    assert res.exit_code == 2


def test_synth_out_points_to_out_dir(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--profile", "lmo-like", "--out", "x"])
    assert exc.value.code == 2
    assert capsys.readouterr().err.strip() == ("error: synth writes a folder: give it as --out-dir DIR (--out is "
                                               "always a file in posekit); see 'posekit synth --help'")


def test_usage_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--limit", "0"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.strip().splitlines()) == 1 and err.startswith("error: ")
