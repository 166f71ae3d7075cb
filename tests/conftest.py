import json
import math
import os
import shutil
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch as th
from filelock import FileLock
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_meso.callbacks import ACTION_DIFFS_FILE, EVALUATION_FIELDS, EVALUATIONS_FILE
from sb3_meso.experiments import compare
from sb3_meso.experiments.backends import GridSummary
from sb3_meso.experiments.report.runs import Run
from sb3_meso.experiments.spec import RunSpec
from sb3_meso.experiments.store import RUN_FILE

# The faults the compare tests inject (tests/hooks/compare_faults.py): in this process, and, through PYTHONPATH's
# sitecustomize, in every process it starts (compare's workers)
HOOKS = Path(__file__).parent / "hooks"
sys.path.insert(0, str(HOOKS))
os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(HOOKS), os.environ.get("PYTHONPATH")]))
from compare_faults import FAIL_ENV_VAR, install  # noqa: E402

install()

# Small networks on 2 cores: one torch thread per test process is fastest and keeps pytest-xdist workers apart.
th.set_num_threads(1)

# Each test's MeSO would otherwise compile its update (10-20 s on 2 cores): tests run the eager step unless they
# ask for the compiled one with compile_update=True. Set before any worker process starts, so the compare and
# zoo tests' subprocesses inherit it.
os.environ.setdefault("SB3_MESO_COMPILE_UPDATE", "0")


# MeSO's parameters that make its objective SAC's (and TQC's, CrossQ's): the bitwise-equivalence tests use them.
SAC_EQUIVALENT = dict(beta=0.0, alpha_prime_weight=1.0, alpha_prime_schedule="constant")


def gaussian_log_density(x: th.Tensor, mean: th.Tensor, std: th.Tensor) -> th.Tensor:
    """``log N(x; mean, std)`` summed over the last dimension, written out by hand."""
    return (-0.5 * ((x - mean) / std) ** 2 - th.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)


def squashed_log_prob(gaussian_actions, mean, std):
    """``log pi(tanh(u)|s)`` of the tanh-squashed Gaussian, by hand (with SB3's 1e-6 in the Jacobian term)."""
    return gaussian_log_density(gaussian_actions, mean, std) - th.log(1 - th.tanh(gaussian_actions) ** 2 + 1e-6).sum(-1)


class RecordingLogger(Logger):
    """Keeps every value recorded under ``train/``, one entry per train() call."""

    def __init__(self) -> None:
        super().__init__(folder=None, output_formats=[])
        self.history: dict[str, list[float]] = {}

    def record(self, key, value, exclude=None) -> None:
        if key.startswith("train/"):
            self.history.setdefault(key[len("train/") :], []).append(value)
        super().record(key, value, exclude)


def assert_same_parameters(model_a, model_b) -> None:
    params_a, params_b = model_a.get_parameters(), model_b.get_parameters()
    assert params_a.keys() == params_b.keys()
    for name in params_a:
        for key, tensor in params_a[name].items():
            other = params_b[name][key]
            if isinstance(tensor, th.Tensor):
                assert th.equal(tensor, other), f"{name}.{key} differs"


def make_fixed_batch(obs_dim: int, action_dim: int, batch: int) -> ReplayBufferSamples:
    gen = th.Generator().manual_seed(7)
    return ReplayBufferSamples(
        observations=th.randn(batch, obs_dim, generator=gen),
        actions=th.rand(batch, action_dim, generator=gen) * 2 - 1,
        next_observations=th.randn(batch, obs_dim, generator=gen),
        dones=(th.rand(batch, 1, generator=gen) < 0.25).float(),
        rewards=th.randn(batch, 1, generator=gen),
    )


def recorded_replay_batches(model, monkeypatch: pytest.MonkeyPatch) -> list:
    """Every batch that ``model``'s replay buffer hands out from now on (the buffer still samples as before)."""
    batches = []
    sample = model.replay_buffer.sample

    def recording_sample(*args, **kwargs):
        batches.append(sample(*args, **kwargs))
        return batches[-1]

    monkeypatch.setattr(model.replay_buffer, "sample", recording_sample)
    return batches


def assert_trained(model, learn_steps: int) -> None:
    """``learn`` ran MeSO's update: parameters moved from their initial values, stayed finite, and it logged."""
    initial = {key: tensor.clone() for key, tensor in model.policy.state_dict().items()}
    model.learn(learn_steps)
    assert model._n_updates > 0
    moved = [key for key, tensor in model.policy.state_dict().items() if not th.equal(tensor, initial[key])]
    assert any(key.startswith("actor.") for key in moved) and any(key.startswith("critic.") for key in moved)
    assert all(th.isfinite(tensor).all() for tensor in model.policy.state_dict().values())


# --- the tiny compare grid, run once per test session ---------------------------------------------------

ALGOS = ("meso", "ppo")
ENV = "Pendulum-v1"
SEEDS = (0, 1)
N_TIMESTEPS = 300
EVAL_FREQ = 150
# PPO's zoo settings for Pendulum collect 4 x 1024 steps per update; shorten its rollouts for a tiny grid.
TINY_ARGS = [
    "--algos",
    *ALGOS,
    "--envs",
    ENV,
    "--seeds",
    *map(str, SEEDS),
    "--n-timesteps",
    str(N_TIMESTEPS),
    "--eval-freq",
    str(EVAL_FREQ),
    "--n-eval-episodes",
    "1",
    "--hyperparams",
    "ppo:n_steps=75",
    "--n-workers",
    "2",
]
RUN_DIRS = [Path(ENV) / algo / f"seed_{seed}" for algo in ALGOS for seed in SEEDS]
FAILING = "meso/Pendulum-v1/1"


def _run_tiny_grid(results: Path) -> dict[str, object]:
    """First with one injected crash, then again: ``{"exit_code": ..., "first_info": {run dir: run.json}}``."""
    mp = pytest.MonkeyPatch()
    mp.setenv(FAIL_ENV_VAR, FAILING)
    with pytest.raises(SystemExit) as exc_info:
        compare.main([*TINY_ARGS, "--results-dir", str(results)])
    first_info = {str(d): json.loads((results / d / RUN_FILE).read_text()) for d in RUN_DIRS}
    mp.undo()
    compare.main([*TINY_ARGS, "--results-dir", str(results)])
    return {"exit_code": exc_info.value.code, "first_info": first_info}


def tiny_grid(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """
    Run the tiny grid once per test session (shared with test_report.py, and between pytest-xdist workers).

    :return: ``{"dir": results dir, "exit_code": of the first invocation, "first_info": its run.json files}``
    """
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the session's folder, shared by the workers
    root = base / "sb3_meso_tiny_grid"
    with FileLock(str(root) + ".lock"):
        done = root / "done.json"
        if not done.is_file():
            if root.exists():
                shutil.rmtree(root)
            root.mkdir(parents=True)
            done.write_text(json.dumps(_run_tiny_grid(root / "results")))
        info = json.loads(done.read_text())
    info["first_info"] = {Path(k): v for k, v in info["first_info"].items()}
    return {**info, "dir": root / "results"}


def write_run_folder(root: Path, info: dict, rows: list[dict], action_diffs: dict | None = None) -> Path:
    """
    A run folder of the results layout as a finished run leaves it: ``run.json`` (``info``), and, if given, one
    evaluation every 100 steps (``rows``: each row's measures; step, wall time, episodes and their lengths are
    filled in) and ``action_diffs.csv``.
    """
    run = root / info["env_id"] / info["algo"] / f"seed_{info['seed']}"
    run.mkdir(parents=True)
    (run / RUN_FILE).write_text(json.dumps(info))
    if rows:
        rows = [
            {"timesteps": 100 * i, "wall_time_s": 1.0 + i, "n_episodes": 2, "std_return": 0.0, "mean_ep_length": 10, **row}
            for i, row in enumerate(rows)
        ]
        pd.DataFrame(rows, columns=list(EVALUATION_FIELDS)).to_csv(run / EVALUATIONS_FILE, index=False)
    if action_diffs is not None:
        pd.DataFrame(action_diffs).to_csv(run / ACTION_DIFFS_FILE, index=False)
    return run


def compare_exit_code(argv: list[str]) -> int:
    """:return: the exit status of ``sb3-meso compare`` run on ``argv`` in this process."""
    try:
        compare.main(argv)
    except SystemExit as exit_info:
        return exit_info.code if isinstance(exit_info.code, int) else 1
    return 0


@pytest.fixture
def no_runs(monkeypatch):
    """``compare``'s backend replaced: the runs it would start, none started."""
    started = []

    def run_grid(specs, *args, **kwargs):
        started.extend(specs)
        return GridSummary(completed=list(specs))

    monkeypatch.setattr(compare, "run_grid", run_grid)
    return started


def hand_made_run(evaluations: pd.DataFrame, **fields) -> Run:
    """
    A :class:`~sb3_meso.experiments.report.runs.Run` built by hand around ``evaluations``: read at its last evaluation, of
    ``meso`` on ``T`` seed 0 unless ``fields`` say otherwise.
    """
    last = int(evaluations["timesteps"].iloc[-1])
    defaults = dict(env_id="T", algo="meso", zoo_algo="meso", seed=0, path=Path("T/meso/seed_0"), action_diffs=None)
    return Run(**{**defaults, "stage": last, "reached": last, "n_timesteps": last, **fields}, evaluations=evaluations)


# A grid run that trains in seconds: SAC on Pendulum-v1 for 200 steps, evaluated every 100 on one episode
TINY_SPEC = RunSpec(
    "sac",
    "Pendulum-v1",
    seed=0,
    n_timesteps=200,
    eval_freq=100,
    n_eval_episodes=1,
    hyperparams=(("learning_starts", 100),),
    save_model=False,
    device="cpu",
)
