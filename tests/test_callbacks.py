"""PaperMetricsCallback: every metric equals a hand computation on a scripted env."""

import math

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch as th
from conftest import squashed_log_prob
from gymnasium import spaces
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.logger import configure

from sb3_meso import MeSO, MeSOCrossQ, MeSOTQC
from sb3_meso.callbacks import (
    ACTION_DIFFS_FILE,
    EVALUATION_FIELDS,
    EVALUATIONS_FILE,
    PaperMetricsCallback,
    action_differences,
    action_smoothness,
    entropy_terms,
    mean_q_min,
    policy_std,
)

# The scripted policy's actions: a_t depends only on the step t (the observation), so every episode is the same.
SCRIPT = np.array([[0.5, -1.0], [0.0, 1.0], [1.0, 1.0], [-1.0, 0.0]], dtype=np.float32)
EPISODE_LENGTH = len(SCRIPT)


class ScriptedEnv(gym.Env):
    """4-step episodes; observation = one-hot step; reward = 1 per step; ``info["reward_ctrl"] = -sum(a**2)``."""

    def __init__(self):
        self.observation_space = spaces.Box(0.0, 1.0, (EPISODE_LENGTH,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.t = 0

    def _obs(self):
        obs = np.zeros(EPISODE_LENGTH, dtype=np.float32)
        obs[min(self.t, EPISODE_LENGTH - 1)] = 1.0
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        info = {"reward_ctrl": -float(np.sum(np.square(action)))}
        return self._obs(), 1.0 + 0.5 * self.t, False, self.t >= EPISODE_LENGTH, info


class ScriptedModel(SAC):
    """A SAC whose deterministic action is read from SCRIPT by the one-hot step in the observation."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        step = int(np.argmax(observation[0]))
        return SCRIPT[step][None].copy(), state


# Hand computation for one episode of SCRIPT:
# |a_1 - a_0| = [0.5, 2.0], |a_2 - a_1| = [1.0, 0.0], |a_3 - a_2| = [2.0, 1.0]
# smoothness = mean of the 6 numbers = (0.5 + 2 + 1 + 0 + 2 + 1) / 6 = 6.5 / 6
HAND_DIFFS = np.array([[0.5, 2.0], [1.0, 0.0], [2.0, 1.0]])
HAND_SMOOTHNESS = 6.5 / 6
# reward_ctrl: -(0.25 + 1) - (0 + 1) - (1 + 1) - (1 + 0) = -5.25
HAND_CTRL = -5.25
# return: rewards 1.5 + 2.0 + 2.5 + 3.0 = 9.0
HAND_RETURN = 9.0


def test_action_smoothness_hand_computed():
    np.testing.assert_allclose(action_differences(SCRIPT), HAND_DIFFS)
    assert action_smoothness(SCRIPT) == pytest.approx(HAND_SMOOTHNESS)
    assert action_smoothness(np.array([[0.3, 0.1]])) != action_smoothness(np.array([[0.3, 0.1]]))  # NaN for T < 2
    # 1-D actions (one action dimension)
    assert action_smoothness(np.array([0.0, 2.0, 1.0])) == pytest.approx(1.5)


def test_callback_metrics_equal_hand_computation(tmp_path):
    model = ScriptedModel("MlpPolicy", ScriptedEnv(), learning_starts=1000, seed=0, device="cpu")
    model.set_logger(configure(str(tmp_path / "sb3_log"), ["csv"]))
    callback = PaperMetricsCallback(ScriptedEnv(), eval_freq=6, n_eval_episodes=3, results_dir=tmp_path, batch_size=5)
    model.learn(13, callback=callback)
    # evaluations at 0 (start), 6, 12 (interval) and 13 (end of training)
    assert [r["timesteps"] for r in callback.records] == [0, 6, 12, 13]
    for record in callback.records:
        assert record["n_episodes"] == 3
        assert record["mean_return"] == pytest.approx(HAND_RETURN)
        assert record["std_return"] == pytest.approx(0.0)
        assert record["mean_ep_length"] == EPISODE_LENGTH
        assert record["action_smoothness"] == pytest.approx(HAND_SMOOTHNESS)
        assert record["ctrl_reward"] == pytest.approx(HAND_CTRL)
    # nothing in the replay buffer at timestep 0: no batch measures
    assert math.isnan(callback.records[0]["policy_std"]) and math.isnan(callback.records[0]["q_min_mean"])

    # Batch measures against a direct computation on the stored transitions (replay buffer holds 13 transitions;
    # std and Qmin are averaged over a batch, so recompute them over the same kind of batch: the whole buffer).
    buffer = model.replay_buffer
    obs = th.as_tensor(buffer.observations[: buffer.pos, 0])
    actions = th.as_tensor(buffer.actions[: buffer.pos, 0])
    with th.no_grad():
        _, log_std, _ = model.actor.get_action_dist_params(obs)
        q1, q2 = model.critic(obs, actions)
    assert policy_std(model, obs) == pytest.approx(float(log_std.exp().mean()), rel=1e-6)
    assert mean_q_min(model, obs, actions) == pytest.approx(float(th.minimum(q1, q2).mean()), rel=1e-6)
    # the callback's own batch is drawn from those same 13 transitions: its values lie within the per-state range
    per_state_std = log_std.exp().mean(dim=1)
    assert per_state_std.min() - 1e-6 <= callback.records[-1]["policy_std"] <= per_state_std.max() + 1e-6

    # results file: one row per evaluation, same values
    table = pd.read_csv(tmp_path / EVALUATIONS_FILE)
    assert tuple(table.columns) == EVALUATION_FIELDS
    assert table["timesteps"].tolist() == [0, 6, 12, 13]
    np.testing.assert_allclose(table["action_smoothness"], HAND_SMOOTHNESS)
    np.testing.assert_allclose(table["ctrl_reward"], HAND_CTRL)
    np.testing.assert_allclose(table["mean_return"], HAND_RETURN)
    assert table["policy_std"].isna().tolist() == [True, False, False, False]
    diffs = pd.read_csv(tmp_path / ACTION_DIFFS_FILE)
    assert diffs["timesteps"].unique().tolist() == [13]
    assert diffs["step"].tolist() == [1, 2, 3]
    np.testing.assert_allclose(diffs[["d_0", "d_1"]].to_numpy(), HAND_DIFFS)

    # the same values went through SB3's logger (what TensorBoard would show)
    logged = pd.read_csv(tmp_path / "sb3_log" / "progress.csv")
    logged = logged.dropna(subset=["paper/mean_return"])
    assert logged["time/total_timesteps"].tolist() == [0, 6, 12, 13]
    np.testing.assert_allclose(logged["paper/action_smoothness"], HAND_SMOOTHNESS)
    np.testing.assert_allclose(logged["paper/ctrl_reward"], HAND_CTRL)
    np.testing.assert_allclose(logged["paper/policy_std"].iloc[1:], table["policy_std"].iloc[1:], rtol=1e-6)


class NoCtrlEnv(ScriptedEnv):
    def step(self, action):
        obs, reward, terminated, truncated, _ = super().step(action)
        return obs, reward, terminated, truncated, {}


def test_no_reward_ctrl_gives_nan(tmp_path):
    model = ScriptedModel("MlpPolicy", NoCtrlEnv(), learning_starts=1000, seed=0, device="cpu")
    callback = PaperMetricsCallback(NoCtrlEnv(), eval_freq=0, n_eval_episodes=1, results_dir=tmp_path)
    model.learn(4, callback=callback)
    assert [r["timesteps"] for r in callback.records] == [0, 4]
    assert math.isnan(callback.records[-1]["ctrl_reward"])
    assert pd.read_csv(tmp_path / EVALUATIONS_FILE)["ctrl_reward"].isna().all()


@pytest.mark.parametrize("algo", [SAC, MeSO])
def test_callback_does_not_change_training(algo):
    """
    Replay samples for the metrics leave NumPy's RNG alone, and the log-probabilities' action draws give torch's
    generators back: training with the callback = training without it.
    """

    def train(with_callback):
        model = algo("MlpPolicy", "Pendulum-v1", learning_starts=20, batch_size=16, seed=3, device="cpu")
        eval_env = gym.make("Pendulum-v1", max_episode_steps=20)
        callback = PaperMetricsCallback(eval_env, eval_freq=15, n_eval_episodes=1) if with_callback else None
        model.learn(40, callback=callback)
        return th.nn.utils.parameters_to_vector(model.policy.parameters()).detach()

    assert th.equal(train(True), train(False))


def test_entropy_terms_by_hand():
    model = MeSO("MlpPolicy", "Pendulum-v1", alpha_prime_weight=7.0, ent_coef="auto_0.5", seed=0, device="cpu")
    model._current_progress_remaining = 0.25
    observations = th.randn(64, 3, generator=th.Generator().manual_seed(0))
    alpha, alpha_prime, log_prob = entropy_terms(model, observations)
    assert alpha == pytest.approx(0.5) and alpha_prime == pytest.approx(0.5 * 7.0 * 0.25)
    # The mean log-probability of the policy's own draws, from the same generator state, by hand
    state = th.random.get_rng_state()
    with th.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(observations)
        noise = th.randn_like(mean)
        gaussian = mean + log_std.exp() * noise
    th.random.set_rng_state(state)
    by_hand = squashed_log_prob(gaussian, mean, log_std.exp()).mean().item()
    assert log_prob == pytest.approx(by_hand, rel=1e-5)
    # SAC's critic target uses alpha itself; TD3 has no entropy terms
    sac = SAC("MlpPolicy", "Pendulum-v1", ent_coef=0.2, seed=0, device="cpu")
    assert entropy_terms(sac, observations)[:2] == pytest.approx((0.2, 0.2))
    assert all(math.isnan(v) for v in entropy_terms(TD3("MlpPolicy", "Pendulum-v1", device="cpu"), observations))


@pytest.mark.parametrize(
    ("algo", "has_std", "has_q"),
    [
        (MeSO, True, True),
        (SAC, True, True),
        (TD3, False, True),
        (PPO, True, False),
        (MeSOTQC, True, True),
        (MeSOCrossQ, True, True),
    ],
)
def test_metrics_per_algorithm(algo, has_std, has_q, tmp_path):
    kwargs = {"n_steps": 32, "batch_size": 16} if algo is PPO else {"learning_starts": 10, "batch_size": 16}
    model = algo("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", **kwargs)
    eval_env = gym.make("Pendulum-v1", max_episode_steps=50)
    callback = PaperMetricsCallback(eval_env, eval_freq=32, n_eval_episodes=1, results_dir=tmp_path)
    model.learn(64, callback=callback)
    last = callback.records[-1]
    assert math.isnan(last["policy_std"]) != has_std
    assert math.isnan(last["q_min_mean"]) != has_q
    # the entropy terms: for the max-entropy actor-critics (every one here with a critic, but TD3)
    assert all(math.isnan(last[key]) != (has_q and algo is not TD3) for key in ("alpha", "alpha_prime", "log_prob_mean"))
    assert last["mean_ep_length"] == 50
    assert 0.0 <= last["action_smoothness"] <= 4.0  # Pendulum actions lie in [-2, 2]


def test_quantile_critic_q_is_the_min_over_critics_of_their_quantile_means():
    model = MeSOTQC("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", policy_kwargs=dict(n_quantiles=5, n_critics=3))
    gen = th.Generator().manual_seed(0)
    observations, actions = th.randn(8, 3, generator=gen), th.rand(8, 1, generator=gen) * 2 - 1
    with th.no_grad():
        quantiles = model.critic(observations, actions)  # (8, 3, 5)
    per_state = [min(quantiles[i, j].sum().item() / 5 for j in range(3)) for i in range(8)]
    by_hand = sum(per_state) / 8
    assert mean_q_min(model, observations, actions) == pytest.approx(by_hand, rel=1e-6)


def test_measures_leave_batch_norm_statistics_alone(tmp_path):
    """CrossQ's batch renormalisation: the callback's replay batch neither updates the running statistics nor the mode."""
    model = MeSOCrossQ("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", learning_starts=10, batch_size=16)
    model.learn(40)
    model.policy.set_training_mode(True)
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    callback = PaperMetricsCallback(gym.make("Pendulum-v1", max_episode_steps=5), n_eval_episodes=1, results_dir=tmp_path)
    callback.init_callback(model)
    callback._batch_measures([])
    assert all(th.equal(before[k], v) for k, v in model.policy.state_dict().items())
    assert model.policy.training and model.critic.training
