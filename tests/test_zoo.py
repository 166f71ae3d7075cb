"""RL Zoo integration: ``python -m sb3_meso.train`` / ``sb3_meso.enjoy``, the shipped ``meso.yml``, tuning and the wheel."""

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import optuna
import pytest
import rl_zoo3
import yaml

from sb3_meso import MeSO, MeSOCrossQ, MeSOTQC
from sb3_meso.zoo import (
    PYBULLET_ENV_IDS,
    PYBULLET_EXTRA,
    ZooFilesLoader,
    default_conf_file,
    meso_hyperparams_path,
    register_meso_in_zoo,
    sample_meso_params,
    sample_meso_tqc_params,
)

REPO_ROOT = Path(__file__).resolve().parent.parent
HAS_PYBULLET = importlib.util.find_spec("pybullet_envs_gymnasium") is not None
# Table IV of the paper, written out here independently of sb3_meso.zoo
TABLE_IV = {
    "Humanoid-v5": 7,
    "Ant-v5": 7,
    "HalfCheetah-v5": 1,
    "Walker2d-v5": 1,
    "Hopper-v5": 1,
    "Swimmer-v5": 1,
    "HumanoidFlagrunBulletEnv-v0": 0,
    "HumanoidFlagrunHarderBulletEnv-v0": 0,
}
# One torch thread: the runs are tiny and thread oversubscription on small CI machines makes them much slower.
FAST = "--num-threads 1 --seed 0 --verbose 0"


def run_module(module: str, flags: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    """Run ``python -m module <flags> <args>`` (``flags`` split on spaces, ``args`` as they are); fail with its output."""
    args = (*flags.split(), *args)
    result = subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"{module} {' '.join(args)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"
    return result


def load_zoo_yaml(path: Path) -> dict:
    """Read a zoo file (``config.yml`` and ``args.yml`` are OrderedDict dumps) as a plain dict."""
    with open(path) as file:
        return dict(yaml.load(file, Loader=ZooFilesLoader))


def load_meso_yml() -> dict:
    with open(meso_hyperparams_path()) as file:
        return yaml.safe_load(file)


CLASSES = {"meso": MeSO, "meso_tqc": MeSOTQC, "meso_crossq": MeSOCrossQ}


def train_and_enjoy(tmp_path: Path, env_id: str, n_timesteps: int, *extra: str, algo: str = "meso") -> Path:
    """Train ``algo`` on ``env_id`` with the zoo, check its log folder, load the model, run ``enjoy``; return the run dir."""
    log_folder = tmp_path / "logs"
    run_module(
        "sb3_meso.train", f"--algo {algo} --env {env_id} -n {n_timesteps} {FAST}", "-f", str(log_folder), *extra, cwd=tmp_path
    )
    run_dir = log_folder / algo / f"{env_id}_1"
    model_path = run_dir / f"{env_id}.zip"
    assert model_path.is_file()
    config = load_zoo_yaml(run_dir / env_id / "config.yml")
    args = load_zoo_yaml(run_dir / env_id / "args.yml")
    assert args["algo"] == algo
    assert Path(args["conf_file"]) == meso_hyperparams_path(algo)
    assert config["beta"] == 0.7

    model = CLASSES[algo].load(model_path, device="cpu")
    assert type(model) is CLASSES[algo]
    assert model.beta == config["beta"]
    assert model.alpha_prime_weight == config["alpha_prime_weight"]
    # It trained: the learner took gradient steps
    assert model._n_updates > 0

    result = run_module(
        "sb3_meso.enjoy",
        f"--algo {algo} --env {env_id} -n 20 --no-render --num-threads 1",
        "-f",
        str(log_folder),
        cwd=tmp_path,
    )
    assert f"Loading {model_path}" in result.stdout
    return run_dir


def test_register_meso_in_zoo_covers_every_lookup():
    register_meso_in_zoo()
    register_meso_in_zoo()  # idempotent
    from rl_zoo3 import exp_manager, hyperparams_opt, train, utils

    for module in (rl_zoo3, utils, train, exp_manager):
        for name, cls in CLASSES.items():
            assert module.ALGOS[name] is cls
    assert hyperparams_opt.HYPERPARAMS_SAMPLER["meso"] is sample_meso_params
    assert exp_manager.HYPERPARAMS_SAMPLER["meso"] is sample_meso_params
    assert exp_manager.HYPERPARAMS_SAMPLER["meso_tqc"] is sample_meso_tqc_params
    for name in CLASSES:
        assert exp_manager.HYPERPARAMS_CONVERTER[name] is hyperparams_opt.convert_offpolicy_params
    # The zoo's own algorithms are untouched
    assert utils.ALGOS["sac"].__name__ == "SAC"
    assert hyperparams_opt.HYPERPARAMS_SAMPLER["sac"] is hyperparams_opt.sample_sac_params


def test_sampler_is_sac_sampler_plus_meso_params():
    from rl_zoo3.hyperparams_opt import sample_sac_params

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    trial = study.ask()
    params = sample_meso_params(trial, n_actions=1, n_envs=1, additional_args={"using_her_replay_buffer": False})
    meso_keys = ("beta", "alpha_prime_weight", "n_ratio_samples", "forward_kl_gradient")
    assert set(meso_keys) <= set(trial.params)
    assert params["forward_kl_gradient"] in ("score", "pathwise")
    sac_trial = optuna.trial.FixedTrial(dict(trial.params))
    sac_params = sample_sac_params(sac_trial, 1, 1, {"using_her_replay_buffer": False})
    assert {k: v for k, v in params.items() if k not in meso_keys} == sac_params
    # The sampled values build a model
    MeSO("MlpPolicy", "Pendulum-v1", **params, learning_starts=10**6, device="cpu")


def test_tqc_sampler_is_tqc_sampler_plus_meso_params():
    from rl_zoo3.hyperparams_opt import sample_tqc_params

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1))
    trial = study.ask()
    params = sample_meso_tqc_params(trial, n_actions=1, n_envs=1, additional_args={"using_her_replay_buffer": False})
    meso_keys = ("beta", "alpha_prime_weight", "n_ratio_samples", "forward_kl_gradient")
    tqc_params = sample_tqc_params(optuna.trial.FixedTrial(dict(trial.params)), 1, 1, {"using_her_replay_buffer": False})
    assert {k: v for k, v in params.items() if k not in meso_keys} == tqc_params
    assert set(meso_keys) <= set(params)


def test_default_conf_file():
    assert default_conf_file("meso") == str(meso_hyperparams_path())
    for algo in CLASSES:
        assert default_conf_file(algo) == str(meso_hyperparams_path(algo)) and meso_hyperparams_path(algo).is_file()
        assert meso_hyperparams_path(algo).name == f"{algo}.yml"
    for algo in ("sac", "td3", "ppo", "tqc", "crossq"):
        assert default_conf_file(algo) is None
    with pytest.raises(ValueError, match="not one of MeSO's algorithms"):
        meso_hyperparams_path("tqc")


@pytest.mark.parametrize("algo", ["meso_tqc", "meso_crossq"])
def test_family_yml_is_the_parents_zoo_file_plus_meso(algo: str):
    """Every entry is the zoo's entry for the parent (v5 ids: its v4 entry), plus MeSO's parameters and Table IV's w."""
    parent = algo.removeprefix("meso_")
    with open(Path(rl_zoo3.__file__).parent / "hyperparams" / f"{parent}.yml") as file:
        zoo = yaml.safe_load(file)
    with open(meso_hyperparams_path(algo)) as file:
        ours = yaml.safe_load(file)
    meso_keys = {"beta", "alpha_prime_weight", "alpha_prime_schedule", "n_ratio_samples"}
    for env_id, entry in ours.items():
        assert entry["beta"] == 0.7, env_id
        zoo_id = env_id.replace("-v5", "-v4")
        assert {k: v for k, v in entry.items() if k not in meso_keys} == zoo[zoo_id], env_id
        if env_id in TABLE_IV:
            assert entry["alpha_prime_weight"] == TABLE_IV[env_id], env_id
    assert {"Pendulum-v1", "Hopper-v5", "HalfCheetah-v5", "Humanoid-v5"} <= set(ours)


def test_meso_yml_entries():
    hyperparams = load_meso_yml()
    expected_envs = {
        *TABLE_IV,
        *(f"{name}-v4" for name in ("Humanoid", "Ant", "HalfCheetah", "Walker2d", "Hopper", "Swimmer")),
        "Pendulum-v1",
        "MountainCarContinuous-v0",
        "LunarLanderContinuous-v3",
        "BipedalWalker-v3",
        "InvertedPendulum-v5",
        "InvertedDoublePendulum-v5",
        "Reacher-v5",
    }
    assert expected_envs <= set(hyperparams)
    for env_id, weight in TABLE_IV.items():
        entry = hyperparams[env_id]
        assert entry["alpha_prime_weight"] == weight, env_id
        assert entry["n_timesteps"] == 1e6
        assert entry["learning_starts"] == 10_000
        # Table III, equal to SB3 SAC's defaults
        assert entry["learning_rate"] == 3e-4
        assert entry["buffer_size"] == 1_000_000
        assert entry["batch_size"] == 256
        assert entry["tau"] == 0.005
        assert entry["gamma"] == 0.99
        assert entry["train_freq"] == entry["gradient_steps"] == 1
    for env_id, entry in hyperparams.items():
        assert entry["beta"] == 0.7, env_id
        assert entry["policy"] == "MlpPolicy", env_id
        assert "n_timesteps" in entry, env_id


def test_zoo_entries_for_other_envs_match_sac_yml():
    """The non-paper tasks carry the zoo's sac.yml settings, plus MeSO's."""
    with open(Path(rl_zoo3.__file__).parent / "hyperparams" / "sac.yml") as file:
        sac = yaml.safe_load(file)
    meso = load_meso_yml()
    meso_keys = {"beta", "alpha_prime_weight", "alpha_prime_schedule", "n_ratio_samples"}
    for env_id in ("Pendulum-v1", "MountainCarContinuous-v0", "LunarLanderContinuous-v3", "BipedalWalker-v3"):
        assert {k: v for k, v in meso[env_id].items() if k not in meso_keys} == sac[env_id], env_id
    for env_id in ("InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Reacher-v5"):
        assert env_id not in sac
        assert {k: v for k, v in meso[env_id].items() if k not in meso_keys} == sac["default"], env_id


@pytest.mark.parametrize("env_id", sorted(set(load_meso_yml()) - {"default"}))
def test_meso_yml_env_builds(env_id: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory
    register_meso_in_zoo()
    if env_id in PYBULLET_ENV_IDS and not HAS_PYBULLET:
        pytest.skip(f"{env_id} needs the optional extra {PYBULLET_EXTRA}")
    try:
        env = gym.make(env_id)
    except gym.error.DependencyNotInstalled as error:
        # Box2D tasks (LunarLanderContinuous, BipedalWalker): gymnasium raises this when its extra is missing
        if env_id.startswith(("LunarLander", "BipedalWalker")):
            pytest.skip(f"{env_id} needs the optional extra gymnasium[box2d]: {error}")
        raise
    try:
        env.reset(seed=0)
        assert isinstance(env.action_space, gym.spaces.Box)
    finally:
        env.close()


def test_missing_pybullet_message_without_the_package(tmp_path: Path):
    """Hide pybullet_envs_gymnasium (installed or not): the Flagrun ids then fail with a message naming the extra."""
    code = (
        "import sys; sys.modules['pybullet_envs_gymnasium'] = None\n"
        "import gymnasium as gym\n"
        "from sb3_meso.zoo import register_meso_in_zoo\n"
        "register_meso_in_zoo()\n"
        "try:\n"
        "    gym.make('HumanoidFlagrunBulletEnv-v0')\n"
        "except ImportError as error:\n"
        "    print('MESSAGE:', error)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "sb3-meso[pybullet]" in result.stdout


def test_train_enjoy_pendulum(tmp_path: Path):
    run_dir = train_and_enjoy(tmp_path, "Pendulum-v1", 600)
    assert (run_dir / "Pendulum-v1" / "config.yml").is_file()
    assert (run_dir / "Pendulum-v1" / "args.yml").is_file()


@pytest.mark.parametrize("algo", ["meso_tqc", "meso_crossq"])
def test_train_enjoy_family(algo: str, tmp_path: Path):
    train_and_enjoy(tmp_path, "Pendulum-v1", 400, "--hyperparams", "learning_starts:200", algo=algo)


def test_train_enjoy_mujoco_from_file(tmp_path: Path):
    # The file's learning_starts (10000) is beyond this tiny budget: override it so the run trains
    run_dir = train_and_enjoy(tmp_path, "Hopper-v5", 300, "--hyperparams", "learning_starts:200")
    config = load_zoo_yaml(run_dir / "Hopper-v5" / "config.yml")
    assert config.pop("learning_starts") == 200
    assert config == {k: v for k, v in load_meso_yml()["Hopper-v5"].items() if k != "learning_starts"}


@pytest.mark.skipif(not HAS_PYBULLET, reason=f"needs pybullet-envs-gymnasium (pip install '{PYBULLET_EXTRA}')")
def test_train_enjoy_flagrun(tmp_path: Path):
    run_dir = train_and_enjoy(tmp_path, "HumanoidFlagrunBulletEnv-v0", 300, "--hyperparams", "learning_starts:200")
    assert load_zoo_yaml(run_dir / "HumanoidFlagrunBulletEnv-v0" / "config.yml")["alpha_prime_weight"] == 0.0


def test_sac_uses_the_zoos_own_file(tmp_path: Path):
    log_folder = tmp_path / "logs"
    run_module("sb3_meso.train", f"--algo sac --env Pendulum-v1 -n 100 {FAST}", "-f", str(log_folder), cwd=tmp_path)
    run_dir = log_folder / "sac" / "Pendulum-v1_1"
    assert (run_dir / "Pendulum-v1.zip").is_file()
    args = load_zoo_yaml(run_dir / "Pendulum-v1" / "args.yml")
    assert args["conf_file"] is None  # the zoo picked its own file
    with open(Path(rl_zoo3.__file__).parent / "hyperparams" / "sac.yml") as file:
        zoo_entry = yaml.safe_load(file)["Pendulum-v1"]
    assert load_zoo_yaml(run_dir / "Pendulum-v1" / "config.yml") == zoo_entry


def test_user_conf_file_wins(tmp_path: Path):
    conf_file = tmp_path / "custom.yml"
    conf_file.write_text("Pendulum-v1:\n  n_timesteps: 100\n  policy: 'MlpPolicy'\n  beta: 0.25\n  learning_starts: 1000\n")
    log_folder = tmp_path / "logs"
    run_module(
        "sb3_meso.train", f"--algo meso --env Pendulum-v1 {FAST}", "-conf", str(conf_file), "-f", str(log_folder), cwd=tmp_path
    )
    run_dir = log_folder / "meso" / "Pendulum-v1_1"
    assert load_zoo_yaml(run_dir / "Pendulum-v1" / "args.yml")["conf_file"] == str(conf_file)
    assert load_zoo_yaml(run_dir / "Pendulum-v1" / "config.yml")["beta"] == 0.25
    assert MeSO.load(run_dir / "Pendulum-v1.zip", device="cpu").beta == 0.25


def test_optimize_with_sqlite_storage(tmp_path: Path):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    # learning_starts close to the budget: a handful of gradient steps per trial, whatever the sampled batch/net size
    run_module(
        "sb3_meso.train",
        "--algo meso --env Pendulum-v1 -n 200 --optimize --n-trials 2 --n-evaluations 1 --eval-episodes 1 --pruner none"
        f" --n-startup-trials 1 --study-name meso-test --no-optim-plots --hyperparams learning_starts:190 {FAST}",
        *["--storage", storage, "-f", str(tmp_path / "logs")],
        cwd=tmp_path,
    )
    study = optuna.load_study(study_name="meso-test", storage=storage)
    complete = [trial for trial in study.trials if trial.state == optuna.trial.TrialState.COMPLETE]
    assert len(complete) == 2
    for trial in complete:
        assert 0.0 <= trial.params["beta"] <= 1.0
        assert "alpha_prime_weight" in trial.params
        assert "n_ratio_samples" in trial.params
        assert "learning_rate" in trial.params  # from the zoo's SAC sampler

    # Train with a stored trial's hyperparameters (the zoo converts them with the converter registered for meso).
    # Note: the zoo ignores --trial-id 0 (it tests the id for truth), so use trial 1.
    run_module(
        "sb3_meso.train",
        f"--algo meso --env Pendulum-v1 -n 100 --study-name meso-test --trial-id 1 {FAST}",
        *["--storage", storage, "-f", str(tmp_path / "trained")],
        cwd=tmp_path,
    )
    config = load_zoo_yaml(tmp_path / "trained" / "meso" / "Pendulum-v1_1" / "Pendulum-v1" / "config.yml")
    trial_params = study.trials[1].params
    assert config["beta"] == trial_params["beta"]
    assert config["n_ratio_samples"] == trial_params["n_ratio_samples"]
    assert config["gamma"] == 1 - trial_params["one_minus_gamma"]


def test_wheel_ships_meso_yml(tmp_path: Path):
    wheel_dir, target, outside, source = tmp_path / "wheel", tmp_path / "site", tmp_path / "elsewhere", tmp_path / "src"
    outside.mkdir()
    # Build from a copy of the checkout: an in-tree build would write build/ into the shared working tree
    ignored = shutil.ignore_patterns(".git", "build", "dist", "*.egg-info", "__pycache__", ".*_cache", "logs", "runs", ".venv")
    shutil.copytree(REPO_ROOT, source, symlinks=True, ignore=ignored)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input", "-q"]
    build = subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", str(source), "-w", str(wheel_dir)],
        cwd=outside, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr[-5000:]
    (wheel,) = wheel_dir.glob("sb3_meso-*.whl")
    install = subprocess.run(
        [*pip, "install", "--no-deps", "--no-index", "--target", str(target), str(wheel)],
        cwd=outside, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert install.returncode == 0, install.stderr[-5000:]

    code = (
        "import sb3_meso, yaml\n"
        "from sb3_meso.zoo import meso_hyperparams_path\n"
        "print(sb3_meso.__file__)\n"
        "path = meso_hyperparams_path()\n"
        "print(path)\n"
        "assert path.is_file(), path\n"
        "assert yaml.safe_load(path.read_text())['Humanoid-v5']['alpha_prime_weight'] == 7.0\n"
        "for algo in ('meso_tqc', 'meso_crossq'):\n"
        "    assert yaml.safe_load(meso_hyperparams_path(algo).read_text())['Hopper-v5']['beta'] == 0.7\n"
    )
    env = {**os.environ, "PYTHONPATH": str(target)}
    result = subprocess.run([sys.executable, "-c", code], cwd=outside, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-5000:]
    package_file, yml_path = (Path(line) for line in result.stdout.split())
    assert package_file.resolve().is_relative_to(target.resolve())
    assert yml_path.resolve().is_relative_to(target.resolve())
    assert yml_path.read_text() == meso_hyperparams_path().read_text()


def test_enjoy_runs_no_code_from_a_log_folder(tmp_path: Path):
    """A ``config.yml`` with a Python tag that the zoo's UnsafeLoader would execute is refused, and nothing runs."""
    run_dir = tmp_path / "logs" / "meso" / "Pendulum-v1_1"
    (run_dir / "Pendulum-v1").mkdir(parents=True)
    MeSO("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8])).save(run_dir / "Pendulum-v1.zip")
    marker = tmp_path / "pwned"
    (run_dir / "Pendulum-v1" / "config.yml").write_text(f"!!python/object/apply:os.system ['touch {marker}']\n")
    command = [sys.executable, "-m", "sb3_meso.enjoy", "--algo", "meso", "--env", "Pendulum-v1", "-f", str(tmp_path / "logs")]
    result = subprocess.run(
        [*command, "-n", "5", "--no-render"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert not marker.exists()
    assert result.returncode != 0 and "python/object/apply:os.system" in result.stderr
    # and yaml's own loader is the zoo's again afterwards, in-process
    from sb3_meso.zoo import zoo_files_loaded_safely

    with zoo_files_loaded_safely():
        assert yaml.UnsafeLoader is ZooFilesLoader
    assert yaml.UnsafeLoader is not ZooFilesLoader


@pytest.mark.parametrize(
    "normalize, accepted",
    [
        ("dict(norm_obs=True, norm_reward=False)", True),
        ("{'norm_obs': True}", True),
        ("__import__('os').system('true')", False),
        ("dict(norm_obs=print('x'))", False),
        ("dict(**x)", False),
    ],
)
def test_the_safe_loader_refuses_a_normalize_string_that_is_code(normalize, accepted):
    text = yaml.dump({"normalize": normalize})
    if accepted:
        assert yaml.load(text, Loader=ZooFilesLoader)["normalize"] == normalize
    else:
        with pytest.raises(yaml.constructor.ConstructorError, match="not a dict of literals"):
            yaml.load(text, Loader=ZooFilesLoader)


def test_the_safe_loader_reads_what_the_zoo_writes():
    from collections import OrderedDict

    written = yaml.dump(OrderedDict([("env_kwargs", {"a": 1}), ("pair", (1, 2)), ("policy", "MlpPolicy")]))
    assert yaml.load(written, Loader=ZooFilesLoader) == OrderedDict(
        [("env_kwargs", {"a": 1}), ("pair", (1, 2)), ("policy", "MlpPolicy")]
    )


def test_the_zoo_s_plot_scripts_run_on_a_plain_install(tmp_path):
    """plot_train and all_plots import (arch, rliable and pandas together) and draw a tiny log folder."""
    run = tmp_path / "logs" / "meso" / "Pendulum-v1_1"
    run.mkdir(parents=True)
    for i in range(2):
        rows = "".join(f"{-1500 + 40 * k},200,{1.0 + k}\n" for k in range(30))
        (run / f"{i}.monitor.csv").write_text('#{"t_start": 1700000000.0, "env_id": "Pendulum-v1"}\nr,l,t\n' + rows)
    env = {**os.environ, "MPLBACKEND": "Agg"}
    for args in (
        ["rl_zoo3.plots.plot_train", "-a", "meso", "-e", "Pendulum-v1", "-f", "logs"],
        ["rl_zoo3.plots.all_plots", "-a", "meso", "-e", "Pendulum-v1", "-f", "logs", "--no-display", "-o", "out"],
    ):
        result = subprocess.run([sys.executable, "-m", *args], cwd=tmp_path, env=env, capture_output=True, text=True)
        assert result.returncode == 0, result.stderr
    assert (tmp_path / "out.pkl").is_file()
