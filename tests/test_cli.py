"""The ``sb3-meso`` console script dispatches to the module entry points."""

import pytest

from sb3_meso import cli


def test_dispatches_to_module_main(monkeypatch):
    calls = []
    monkeypatch.setattr("sb3_meso.train.main", lambda argv: calls.append(("train", argv)))
    monkeypatch.setattr("sb3_meso.enjoy.main", lambda argv: calls.append(("enjoy", argv)))
    monkeypatch.setattr("sb3_meso.experiments.report.main", lambda argv: calls.append(("report", argv)))
    cli.main(["train", "--algo", "meso", "--env", "Pendulum-v1"])
    cli.main(["enjoy", "--algo", "meso"])
    cli.main(["report", "results"])
    assert calls == [
        ("train", ["--algo", "meso", "--env", "Pendulum-v1"]),
        ("enjoy", ["--algo", "meso"]),
        ("report", ["results"]),
    ]


def test_unknown_command_exits_with_usage():
    with pytest.raises(SystemExit) as error:
        cli.main(["trian"])
    assert "unknown command 'trian'" in str(error.value) and "usage: sb3-meso" in str(error.value)


def test_help_lists_commands_with_what_each_does(capsys):
    cli.main(["--help"])
    out = capsys.readouterr().out
    for command, words in (("train", "RL Zoo"), ("enjoy", "trained agent"), ("compare", "grid"), ("report", "figures")):
        (line,) = [line for line in out.splitlines() if line.strip().startswith(command + " ")]
        assert words in line, line
    assert "--version" in out


def test_version(capsys):
    from sb3_meso import __version__

    cli.main(["--version"])
    assert capsys.readouterr().out.strip() == f"sb3-meso {__version__}"


def test_console_script_is_declared():
    from importlib.metadata import entry_points

    (script,) = [ep for ep in entry_points(group="console_scripts") if ep.name == "sb3-meso"]
    assert script.value == "sb3_meso.cli:main"
