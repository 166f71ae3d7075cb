"""Training that goes wrong says so: non-finite updates stop training with their cause, and schedules stay in range."""

import json
import subprocess
import sys

import pytest
import torch as th
from conftest import RecordingLogger
from nan_env import NaNRewardOnce
from stable_baselines3.common.env_util import make_vec_env

from sb3_meso import MeSO, TrainingDivergedError
from sb3_meso.experiments import compare
from sb3_meso.experiments.store import RUN_FILE

SMALL = dict(learning_starts=100, batch_size=32, policy_kwargs=dict(net_arch=[16, 16]), seed=0)


def test_compiling_keeps_the_distribution_argument_checks():
    """torch.compile turns torch.distributions' checks off process-wide; building a compiled MeSO must not."""
    code = (
        "import torch\n"
        "from sb3_meso import MeSO\n"
        "MeSO('MlpPolicy', 'Pendulum-v1', compile_update=True)\n"
        "print(torch.distributions.Distribution._validate_args)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "True"


@pytest.mark.parametrize("compile_update", [True, False])
def test_a_nan_reward_stops_training_and_names_the_reward(compile_update):
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0, wrapper_class=NaNRewardOnce)
    model = MeSO("MlpPolicy", env, compile_update=compile_update, **SMALL)
    with pytest.raises(TrainingDivergedError, match=r"gradient step \d+ \(environment step \d+\)") as error:
        model.learn(600)
    message = str(error.value)
    assert "train/critic_loss" in message and "1 non-finite reward(s)" in message
    # It stopped at the first non-finite step: the networks it leaves are those of that step, named in the message
    assert model.num_timesteps < 600


def test_a_huge_learning_rate_stops_training_as_divergence():
    model = MeSO("MlpPolicy", "Pendulum-v1", learning_rate=1e12, **SMALL)
    with pytest.raises(TrainingDivergedError, match="rewards and observations are all finite, so the networks diverged"):
        model.learn(2000)


def test_compare_records_a_diverged_run_as_failed(tmp_path):
    results = tmp_path / "results"
    args = ["--algos", "meso", "--envs", "Pendulum-v1", "--seeds", "0", "--n-timesteps", "600", "--eval-freq", "300"]
    args += ["--n-eval-episodes", "1", "--n-workers", "1", "--results-dir", str(results)]
    args += ["--hyperparams", "meso:learning_starts=100", "meso:env_wrapper=nan_env.NaNRewardOnce"]
    with pytest.raises(SystemExit) as exit_info:
        compare.main(args)
    assert exit_info.value.code == 1
    info = json.loads((results / "Pendulum-v1" / "meso" / "seed_0" / RUN_FILE).read_text())
    assert info["status"] == "error" and "TrainingDivergedError" in info["error"]


@pytest.mark.parametrize(
    "make_model, steps",
    [
        # two envs: learn(301) ends at step 302, progress -1/300
        (lambda: MeSO("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2, seed=0), **SMALL), 301),
        # whole episodes: learn(250) ends at step 400, progress -0.6
        (lambda: MeSO("MlpPolicy", "Pendulum-v1", train_freq=(1, "episode"), **SMALL), 250),
    ],
    ids=["two_envs", "episodes"],
)
def test_alpha_prime_stays_non_negative_when_learn_overshoots(make_model, steps):
    model = make_model()
    model.set_logger(RecordingLogger())
    model.learn(steps)
    assert model.num_timesteps > steps and model._current_progress_remaining < 0
    assert min(model.logger.history["alpha_prime"]) >= 0
    assert model.alpha_prime_factor() == 0.0


def test_a_callable_schedule_gets_only_progress_in_range():
    received = []

    def identity(progress_remaining):
        received.append(progress_remaining)
        if progress_remaining < 0:
            raise ValueError("negative progress")
        return progress_remaining

    model = MeSO("MlpPolicy", "Pendulum-v1", train_freq=(1, "episode"), alpha_prime_schedule=identity, **SMALL)
    model.learn(250)
    assert model.num_timesteps == 400 and min(received) == 0.0


@pytest.mark.parametrize("value", ["0.5", True, None, [0.5]])
def test_a_schedule_must_return_a_number(value):
    with pytest.raises(ValueError, match="it must return a finite number >= 0"):
        MeSO("MlpPolicy", "Pendulum-v1", alpha_prime_schedule=lambda p: value)


def test_a_schedule_may_return_a_scalar_tensor():
    model = MeSO("MlpPolicy", "Pendulum-v1", alpha_prime_schedule=lambda p: th.tensor(0.5 * p))
    assert model.alpha_prime_factor(1.0) == pytest.approx(0.5)


@pytest.mark.parametrize("ratio_clip", ["12", "0.8 1.2", {0.8: 1, 1.2: 2}, ("0.8", "1.2"), (True, 2.0), (0.8,)])
def test_ratio_clip_must_be_two_numbers(ratio_clip):
    with pytest.raises(ValueError, match="`ratio_clip` must be a pair"):
        MeSO("MlpPolicy", "Pendulum-v1", ratio_clip=ratio_clip)


def test_a_truncated_zip_is_named_as_such(tmp_path):
    model = MeSO("MlpPolicy", "Pendulum-v1", **SMALL)
    model.save(tmp_path / "model")
    data = (tmp_path / "model.zip").read_bytes()
    (tmp_path / "model.zip").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a complete model zip"):
        MeSO.load(tmp_path / "model")
