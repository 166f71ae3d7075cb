"""The ``sb3-meso`` console script dispatches to the module entry points; its messages; its start-up time."""

import importlib
import subprocess
import sys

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
    assert "unknown command 'trian' (did you mean 'train'?)" in str(error.value) and "usage: sb3-meso" in str(error.value)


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


@pytest.mark.parametrize("argv", [["--version"], ["--help"]])
def test_version_and_help_answer_without_importing_torch(argv):
    """The light commands import neither torch nor SB3 (what made them slow), in-process and as the console entry."""
    code = (
        f"import sys; from sb3_meso import cli; cli.main({argv!r}); "
        "print('torch' in sys.modules, 'stable_baselines3' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[-1] == "False False", "sb3-meso imported torch or SB3 to answer"
    result = subprocess.run([sys.executable, "-m", "sb3_meso.cli", *argv], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "sb3-meso" in result.stdout


def test_the_package_still_gives_its_classes():
    import sb3_meso

    assert sb3_meso.__all__ == ["MeSO", "MeSOCrossQ", "MeSOTQC", "TrainingDivergedError", "__version__"]
    from sb3_meso import MeSO, MeSOCrossQ, MeSOTQC, TrainingDivergedError
    from sb3_meso.meso import MeSO as defined

    assert MeSO is defined and {MeSOCrossQ.__name__, MeSOTQC.__name__} == {"MeSOCrossQ", "MeSOTQC"}
    assert issubclass(TrainingDivergedError, Exception) and "MeSO" in dir(sb3_meso)
    with pytest.raises(AttributeError, match="no attribute 'NoSuch'"):
        sb3_meso.NoSuch


@pytest.mark.timeout(300)
def test_train_with_a_bad_env_id_is_one_line_without_a_traceback(tmp_path):
    command = [sys.executable, "-m", "sb3_meso.cli", "train", "--algo", "sac", "--env", "Pendulm-v1"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert result.returncode != 0
    assert "Traceback" not in result.stdout + result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("sb3-meso train: --env: 'Pendulm-v1' is not a registered environment id") and "Pendulum" in line
    assert list(tmp_path.iterdir()) == [], "nothing written"


def test_train_with_a_mistyped_algorithm_suggests_the_right_one():
    from sb3_meso import train

    with pytest.raises(SystemExit) as error:
        train.main(["--algo", "mseo", "--env", "Pendulum-v1"])
    assert str(error.value).startswith("sb3-meso train: --algo: unknown algorithm 'mseo' (did you mean 'meso'?)")


@pytest.mark.parametrize(
    ("hyperparams", "message"),
    [
        (["bta:0.5"], "--hyperparams: meso does not take 'bta' (did you mean 'beta'?)"),
        (["beta:-1"], "--hyperparams: meso: `beta` must be a finite float >= 0, got -1"),
        (["beta:abc"], "--hyperparams: a value is not a Python literal the zoo can read (NameError"),
    ],
)
def test_train_answers_bad_hyperparameters_in_one_line_as_compare_does(tmp_path, hyperparams, message):
    from sb3_meso import train

    argv = ["--algo", "meso", "--env", "Pendulum-v1", "-f", str(tmp_path), "--hyperparams", *hyperparams]
    with pytest.raises(SystemExit) as error:
        train.main(argv)
    assert str(error.value).startswith(f"sb3-meso train: {message}")
    assert not any(tmp_path.iterdir()), "nothing was written"


@pytest.mark.parametrize("command", ["train", "enjoy"])
@pytest.mark.parametrize(
    ("env_kwargs", "message"),
    [
        (["gg:1"], "--env-kwargs: Pendulum-v1 does not take 'gg' (did you mean 'g'?)"),
        (["g:abc"], "--env-kwargs: a value is not a Python literal the zoo can read (NameError"),
    ],
)
def test_train_and_enjoy_answer_bad_env_kwargs_in_one_line(tmp_path, command, env_kwargs, message):
    module = importlib.import_module(f"sb3_meso.{command}")
    argv = ["--algo", "meso", "--env", "Pendulum-v1", "-f", str(tmp_path), "--env-kwargs", *env_kwargs]
    with pytest.raises(SystemExit) as error:
        module.main(argv)
    assert str(error.value).startswith(f"sb3-meso {command}: {message}")
    assert not any(tmp_path.iterdir()), "nothing was written"


def test_enjoy_after_a_failed_train_says_its_folder_holds_no_model_and_names_one_that_does(tmp_path, capsys):
    from sb3_meso import MeSO, enjoy, train

    algo_folder = tmp_path / "meso"
    (algo_folder / "Pendulum-v1_1").mkdir(parents=True)
    MeSO("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8])).save(algo_folder / "Pendulum-v1_1" / "Pendulum-v1.zip")
    # A value Pendulum takes as its gravity, and fails on at its first step: the training fails after the zoo made
    # its experiment folder
    fast = ["--num-threads", "1", "--seed", "0", "--verbose", "0", "-f", str(tmp_path)]
    with pytest.raises(TypeError, match="unsupported operand"):
        train.main(["--algo", "meso", "--env", "Pendulum-v1", "-n", "100", *fast, "--env-kwargs", "g:'abc'"])
    assert (algo_folder / "Pendulum-v1_2").is_dir() and not (algo_folder / "Pendulum-v1_2" / "Pendulum-v1.zip").exists()

    argv = ["--algo", "meso", "--env", "Pendulum-v1", "-f", str(tmp_path), "-n", "5", "--no-render"]
    with pytest.raises(SystemExit) as error:
        enjoy.main(argv)
    assert str(error.value) == (
        f"sb3-meso enjoy: {algo_folder / 'Pendulum-v1_2'} holds no model to load (no Pendulum-v1.zip: a training that "
        f"failed or has not finished leaves none); {algo_folder / 'Pendulum-v1_1'} has one: pass --exp-id 1"
    )
    capsys.readouterr()
    enjoy.main([*argv, "--exp-id", "1"])
    assert f"Loading {algo_folder / 'Pendulum-v1_1' / 'Pendulum-v1.zip'}" in capsys.readouterr().out


def test_enjoy_without_an_experiment_names_the_folder(tmp_path):
    from sb3_meso import enjoy

    with pytest.raises(SystemExit) as error:
        enjoy.main(["--algo", "meso", "--env", "Pendulum-v1", "-f", str(tmp_path / "logs")])
    assert str(error.value) == (
        f"sb3-meso enjoy: -f/--folder: {tmp_path / 'logs' / 'meso'} holds no experiment of meso on Pendulum-v1 (no "
        "Pendulum-v1_<N> folder with a model in it): train one first, or give the log folder that sb3-meso train wrote to"
    )


def test_compare_suggests_algorithms_and_keys():
    from sb3_meso.experiments.arguments import GridError, parse_algo_seeds, parse_hyperparams
    from sb3_meso.experiments.grid import validate_grid

    errors = validate_grid(["mseo", "sac"], ["Pendulum-v1"], {"mseo": {}, "sac": {"lerning_rate": 1e-3}})
    assert any(error.startswith("`algos`: unknown algorithm 'mseo' (did you mean 'meso'?)") for error in errors)
    assert "`hyperparams`: sac does not take 'lerning_rate' (did you mean 'learning_rate'?)" in errors
    # a valid override for an algorithm mistyped in --algos: the typo is named, the override is not called malformed
    errors = []
    parse_hyperparams(["meso:beta=-1"], ["mseo", "sac"], errors)
    assert errors == [
        "`hyperparams`: 'meso:beta=-1' is for meso, which is not in `algos` ['mseo', 'sac'] "
        "('mseo' there looks like a typo of 'meso')"
    ]
    errors = []
    parse_hyperparams(["meso:beta=-1"], ["sac"], errors)
    assert errors == ["`hyperparams`: 'meso:beta=-1' is for meso, which is not in `algos` ['sac']: add meso to `algos`"]
    with pytest.raises(
        GridError, match=r"'mseo:beta=1' is for 'mseo', not one of `algos` \['meso'\] \(did you mean 'meso'\?\)"
    ):
        parse_hyperparams(["mseo:beta=1"], ["meso"])
    with pytest.raises(GridError, match=r"`algo_seeds`: 'sca=1' is for 'sca'.*\(did you mean 'sac'\?\)"):
        parse_algo_seeds(["sca=1"], ["meso", "sac"], [0])


def test_library_errors_name_fields_and_compare_shows_its_options():
    from sb3_meso.experiments import compare
    from sb3_meso.experiments.arguments import GridError, as_options, parse_per_env

    with pytest.raises(GridError) as error:
        parse_per_env(["Walker2d-v5=10"], ["Pendulum-v1"], 0, "n_timesteps")
    assert str(error.value) == "`n_timesteps`: 'Walker2d-v5' is not one of `envs` ['Pendulum-v1']"
    options = compare._options()
    assert compare._shown(str(error.value)) == "--n-timesteps: 'Walker2d-v5' is not one of --envs ['Pendulum-v1']"
    # every setting the library's messages name is an option of compare's
    fields = ["algos", "envs", "seeds", "algo_seeds", "n_timesteps", "eval_freq", "n_eval_episodes", "hyperparams"]
    fields += ["variants", "allow_untrained", "results_dir", "n_workers", "n_threads", "backend"]
    assert {field: options[field] for field in fields} == {field: "--" + field.replace("_", "-") for field in fields} | {
        "variants": "--variant"
    }
    # a name that is not a setting (MeSO's `beta` in its own messages) is left as it is
    assert as_options("`hyperparams`: meso: `beta` must be >= 0", options) == "--hyperparams: meso: `beta` must be >= 0"
