"""The ``sb3-meso`` console script dispatches to the module entry points."""

import pytest

from sb3_meso import cli


def test_dispatches_to_module_main(monkeypatch):
    calls = []
    monkeypatch.setattr("sb3_meso.train.main", lambda argv: calls.append(("train", argv)))
    monkeypatch.setattr("sb3_meso.enjoy.main", lambda argv: calls.append(("enjoy", argv)))
    cli.main(["train", "--algo", "meso", "--env", "Pendulum-v1"])
    cli.main(["enjoy", "--algo", "meso"])
    assert calls == [("train", ["--algo", "meso", "--env", "Pendulum-v1"]), ("enjoy", ["--algo", "meso"])]


def test_unknown_command_exits_with_usage():
    with pytest.raises(SystemExit) as error:
        cli.main(["trian"])
    assert "unknown command 'trian'" in str(error.value) and "usage: sb3-meso" in str(error.value)


def test_help_lists_commands(capsys):
    cli.main(["--help"])
    out = capsys.readouterr().out
    assert all(command in out for command in ("train", "enjoy", "compare", "report"))


def test_console_script_is_declared():
    from importlib.metadata import entry_points

    (script,) = [ep for ep in entry_points(group="console_scripts") if ep.name == "sb3-meso"]
    assert script.value == "sb3_meso.cli:main"
