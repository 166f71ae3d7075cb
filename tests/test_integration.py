"""MeSO wherever SAC works: save/load, policies, buffers, VecEnvs, callbacks, and one learning check."""

import numpy as np
import pytest
import torch as th
from conftest import RecordingLogger, assert_trained, recorded_replay_batches
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import BitFlippingEnv, FakeImageEnv, SimpleMultiObsEnv
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure

from sb3_meso import MeSO

SMALL = dict(learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=[16, 16]), seed=0)


def scaled(progress_remaining: float) -> float:
    return 0.5 * progress_remaining


@pytest.mark.parametrize("use_sde", [False, True])
def test_save_load_round_trip(tmp_path, use_sde):
    model = MeSO(
        "MlpPolicy",
        "Pendulum-v1",
        beta=0.4,
        alpha_prime_weight=7.0,
        alpha_prime_schedule=scaled,
        ratio_clip=(0.7, 1.5),
        n_ratio_samples=3,
        use_sde=use_sde,
        **SMALL,
    )
    model.learn(200)
    obs = np.stack([model.observation_space.sample() for _ in range(20)])
    actions_before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "meso")
    model.save_replay_buffer(tmp_path / "buffer")

    loaded = MeSO.load(tmp_path / "meso", env=make_vec_env("Pendulum-v1", n_envs=1))
    assert (loaded.beta, loaded.alpha_prime_weight, loaded.ratio_clip, loaded.n_ratio_samples) == (0.4, 7.0, (0.7, 1.5), 3)
    assert loaded.alpha_prime_schedule(0.5) == 0.25
    assert loaded.alpha_prime_factor(0.5) == pytest.approx(7.0 * 0.25)
    actions_after, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(actions_before, actions_after)
    for key, tensor in model.policy.state_dict().items():
        assert th.equal(tensor, loaded.policy.state_dict()[key]), key

    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.replay_buffer.size() == model.replay_buffer.size() == 200
    np.testing.assert_array_equal(loaded.replay_buffer.observations, model.replay_buffer.observations)

    n_updates = loaded._n_updates
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.num_timesteps == 300
    assert loaded._n_updates == n_updates + 100


def test_multi_input_policy():
    assert_trained(MeSO("MultiInputPolicy", SimpleMultiObsEnv(random_start=False, discrete_actions=False), **SMALL), 120)


def test_cnn_policy():
    env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=1, discrete=False)
    assert_trained(MeSO("CnnPolicy", env, buffer_size=200, **{**SMALL, "policy_kwargs": dict(net_arch=[16])}), 80)


def test_vec_env_two_envs_fill_the_buffer_side_by_side():
    model = MeSO("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2, seed=0), **SMALL)
    model.learn(200)
    buffer = model.replay_buffer
    # 100 vector steps of 2 transitions each, stored side by side, from two differently seeded envs
    assert buffer.pos == 100 and buffer.observations.shape[1] == 2
    assert not np.array_equal(buffer.observations[:100, 0], buffer.observations[:100, 1])
    # One gradient step per vector step once past learning_starts: steps 52, 54, ..., 200
    assert model._n_updates == (200 - SMALL["learning_starts"]) // 2


def test_her_replay_buffer_trains_on_relabelled_goals(monkeypatch):
    env = BitFlippingEnv(n_bits=4, continuous=True, max_steps=8)
    model = MeSO(
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=2, goal_selection_strategy="future"),
        **SMALL,
    )
    batches = recorded_replay_batches(model, monkeypatch)
    assert_trained(model, 150)
    sampled_rewards = th.cat([batch.rewards for batch in batches])
    stored_rewards = model.replay_buffer.rewards[: model.replay_buffer.pos]
    # "future" relabelling (2 of 3 samples): the batches train() read hold far more reached goals (reward 0)
    # than the stored episodes do (measured: 27-31% against 3-7%, seeds 0-2)
    assert (sampled_rewards == 0).float().mean().item() > (stored_rewards == 0).mean() + 0.1


def test_n_step_replay_feeds_per_sample_discounts(monkeypatch):
    model = MeSO("MlpPolicy", "Pendulum-v1", n_steps=3, **SMALL)
    batches = recorded_replay_batches(model, monkeypatch)
    assert_trained(model, 150)
    seen = [batch.discounts for batch in batches]
    # The buffer hands MeSO gamma ** n per sample (the hand computation checks how the target uses it)
    assert seen and all(d is not None and d.shape == (SMALL["batch_size"], 1) for d in seen)
    assert all(th.all(d <= model.gamma + 1e-6) and th.all(d >= model.gamma**3 - 1e-6) for d in seen)


def recorded_train_calls(model, monkeypatch) -> list[tuple[int, int]]:
    """``(num_timesteps, gradient_steps)`` of each ``train`` call that ``learn`` makes."""
    calls = []
    train = model.train

    def recording_train(gradient_steps, batch_size=64):
        calls.append((model.num_timesteps, gradient_steps))
        train(gradient_steps, batch_size)

    monkeypatch.setattr(model, "train", recording_train)
    return calls


def test_gradient_steps_minus_one_trains_as_many_steps_as_collected(monkeypatch):
    model = MeSO("MlpPolicy", "Pendulum-v1", gradient_steps=-1, train_freq=4, **SMALL)
    calls = recorded_train_calls(model, monkeypatch)
    model.learn(448)
    # A rollout of 4 steps, then 4 gradient steps, from the first rollout that ends past learning_starts (52)
    assert calls == [(step, 4) for step in range(52, 449, 4)]
    assert model._n_updates == 4 * len(calls)


def test_train_freq_in_episodes_trains_at_episode_ends(monkeypatch):
    model = MeSO("MlpPolicy", "Pendulum-v1", train_freq=(1, "episode"), **SMALL)
    calls = recorded_train_calls(model, monkeypatch)
    model.learn(400)
    # Pendulum-v1's episodes end at 200 steps; one gradient step after each
    assert calls == [(200, 1), (400, 1)]


@pytest.mark.parametrize("ent_coef", [0.1, "auto_0.1"])
def test_fixed_and_learned_temperature(ent_coef):
    model = MeSO("MlpPolicy", "Pendulum-v1", ent_coef=ent_coef, **SMALL)
    model.set_logger(RecordingLogger())
    model.learn(150)
    logged = model.logger.history
    if ent_coef == 0.1:
        assert logged["ent_coef"] == pytest.approx([0.1] * len(logged["ent_coef"]))
        assert "ent_coef_loss" not in logged
    else:
        # Learned from 0.1: the first step uses the initial value, later ones have moved
        assert logged["ent_coef"][0] == pytest.approx(0.1)
        assert logged["ent_coef"][-1] != pytest.approx(0.1)
        assert len(logged["ent_coef_loss"]) == len(logged["ent_coef"])


def test_callbacks_progress_bar_and_loggers(tmp_path):
    eval_env = make_vec_env("Pendulum-v1", n_envs=1, seed=1)
    callbacks = [
        EvalCallback(eval_env, eval_freq=100, n_eval_episodes=1, log_path=str(tmp_path / "eval")),
        CheckpointCallback(save_freq=100, save_path=str(tmp_path / "ckpt"), name_prefix="meso"),
    ]
    model = MeSO("MlpPolicy", "Pendulum-v1", **SMALL)
    model.set_logger(configure(str(tmp_path / "log"), ["csv", "tensorboard"]))
    model.learn(220, callback=callbacks, progress_bar=True, log_interval=1)
    assert (tmp_path / "eval" / "evaluations.npz").exists()
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["meso_100_steps.zip", "meso_200_steps.zip"]
    header = (tmp_path / "log" / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("alpha_prime", "ratio_mean", "ratio_clip_fraction", "q_mean", "policy_std", "ent_coef", "actor_loss"):
        assert f"train/{key}" in header
    assert list((tmp_path / "log").glob("events.out.tfevents*"))


def test_learns_pendulum():
    """
    One seeded learning check: MeSO takes Pendulum-v1 from a random policy's return to a swing-up. 64x64 networks
    instead of the default 256x256 make it 3x faster; they swing up as well (about -145 after 6000 steps on seeds
    0, 1 and 2; the README's first command trains the default networks).
    """
    model = MeSO(
        "MlpPolicy", "Pendulum-v1", learning_rate=1e-3, learning_starts=500, seed=0, policy_kwargs=dict(net_arch=[64, 64])
    )
    eval_env = make_vec_env("Pendulum-v1", n_envs=1, seed=123)
    before, _ = evaluate_policy(model, eval_env, n_eval_episodes=5, deterministic=True)
    th.set_num_threads(1)
    model.learn(6000)
    after, _ = evaluate_policy(model, eval_env, n_eval_episodes=5, deterministic=True)
    assert before < -900
    assert after > -400, f"return after 6000 steps: {after:.0f} (before: {before:.0f})"
