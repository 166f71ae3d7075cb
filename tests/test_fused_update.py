"""The fused (closed-form gradient) update computes the autograd step's update, and runs where it applies."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.envs import SimpleMultiObsEnv
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from test_meso import RecordingLogger, make_fixed_batch

from sb3_meso import MeSO
from sb3_meso.meso.fused import fused_update_unsupported


def fixed_batch(env_id: str, batch_size: int, n_step: bool) -> ReplayBufferSamples:
    env = gym.make(env_id)
    batch = make_fixed_batch(env.observation_space.shape[0], env.action_space.shape[0], batch_size)
    if not n_step:
        return batch
    # n-step replay: a per-sample discount gamma ** n
    return batch._replace(discounts=0.99 ** th.randint(1, 4, (batch_size, 1), generator=th.Generator().manual_seed(5)))


def train_both(monkeypatch, env_id="Pendulum-v1", n_step=False, gradient_steps=3, **kwargs):
    """Two models with the same initial weights, one per update; the same seeded draws and minibatch."""
    batch = fixed_batch(env_id, 32, n_step)
    models = {}
    for fused in (True, False):
        model = MeSO("MlpPolicy", env_id, learning_starts=10, batch_size=32, seed=0, fused_update=fused, **kwargs)
        assert model.uses_fused_update is fused
        monkeypatch.setattr(model.replay_buffer, "sample", lambda *args, **kw: batch)
        model._current_progress_remaining = 0.6
        model.set_logger(RecordingLogger())
        th.manual_seed(42)
        model.train(gradient_steps=gradient_steps, batch_size=32)
        models[fused] = model
    return models[True], models[False]


def assert_same_update(fused: MeSO, autograd: MeSO) -> None:
    for module in ("actor", "critic", "critic_target"):
        fused_params = dict(getattr(fused, module).named_parameters())
        for name, param in getattr(autograd, module).named_parameters():
            assert th.allclose(fused_params[name], param, rtol=1e-5, atol=1e-6), f"{module}.{name}"
            if module != "critic_target":
                # The gradients of the last step, not only the (Adam-normalised) parameters, relative to their scale
                error = (fused_params[name].grad - param.grad).abs().max()
                assert error <= 1e-4 * param.grad.abs().max() + 1e-9, f"{module}.{name}.grad"
    if autograd.log_ent_coef is not None:
        assert th.allclose(fused.log_ent_coef, autograd.log_ent_coef, rtol=1e-6)
    assert fused.logger.history.keys() == autograd.logger.history.keys()
    for key, values in autograd.logger.history.items():
        assert fused.logger.history[key] == pytest.approx(values, rel=1e-5, abs=1e-7), key
    # The models were updated: the comparison is not between two untouched copies.
    assert not th.equal(autograd.critic.q_networks[0].weight, autograd.critic_target.q_networks[0].weight)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(),
        dict(n_ratio_samples=4, ratio_clip=(0.95, 1.05)),
        dict(beta=0.0, n_ratio_samples=1),
        dict(beta=0.5, n_ratio_samples=1),
        dict(ent_coef=0.2, alpha_prime_schedule="constant", alpha_prime_weight=2.0),
        dict(policy_kwargs=dict(n_critics=3, net_arch=dict(pi=[32, 16], qf=[24]))),
        dict(policy_kwargs=dict(net_arch=[], share_features_extractor=True)),
        dict(target_update_interval=2, tau=0.1),
    ],
)
def test_fused_update_equals_autograd_step(monkeypatch, kwargs):
    assert_same_update(*train_both(monkeypatch, **kwargs))


def test_fused_update_equals_autograd_step_multi_dim_actions_and_n_step(monkeypatch):
    assert_same_update(*train_both(monkeypatch, env_id="Reacher-v5", n_step=True, policy_kwargs=dict(net_arch=[64, 64])))


def test_fused_update_clamped_log_std_takes_no_gradient(monkeypatch):
    """Where log_std is clamped (here all of it, by a large bias), the autograd step gives it no gradient."""
    fused, autograd = train_both(monkeypatch, gradient_steps=1, learning_rate=0.0)
    for model in (fused, autograd):
        with th.no_grad():
            model.actor.log_std.bias.fill_(5.0)
        th.manual_seed(1)
        model.train(gradient_steps=1, batch_size=32)
        assert th.count_nonzero(model.actor.log_std.bias.grad) == 0
    assert_same_update(fused, autograd)


def test_default_model_uses_fused_update():
    assert MeSO("MlpPolicy", "Pendulum-v1").uses_fused_update
    assert not MeSO("MlpPolicy", "Pendulum-v1", fused_update=False).uses_fused_update


@pytest.mark.parametrize(
    ("make_model", "reason"),
    [
        (lambda: MeSO("MlpPolicy", "Pendulum-v1", use_sde=True), "gSDE"),
        (lambda: MeSO("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(ensemble_critic=False)), "critic layout"),
        (lambda: MeSO("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(activation_fn=th.nn.Tanh)), "not a ReLU MLP"),
        (
            lambda: MeSO("MultiInputPolicy", SimpleMultiObsEnv(random_start=False, discrete_actions=False), buffer_size=100),
            "FlattenExtractor",
        ),
    ],
)
def test_unsupported_policies_fall_back_to_autograd(make_model, reason):
    model = make_model()
    assert reason in fused_update_unsupported(model)
    assert not model.uses_fused_update
    model.learn(120)  # the autograd step trains it


def test_bad_fused_update_value():
    with pytest.raises(ValueError, match="fused_update"):
        MeSO("MlpPolicy", "Pendulum-v1", fused_update="yes")


@pytest.mark.parametrize("fused_update", [True, False])
def test_save_load_keeps_the_update(tmp_path, fused_update):
    model = MeSO("MlpPolicy", "Pendulum-v1", learning_starts=20, batch_size=16, fused_update=fused_update, seed=1)
    model.learn(60)
    model.save(tmp_path / "model")
    loaded = MeSO.load(tmp_path / "model", env=model.get_env())
    assert loaded.uses_fused_update is fused_update
    obs = np.zeros((1, 3), dtype=np.float32)
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.learn(40, reset_num_timesteps=False)
    assert all(th.isfinite(p).all() for p in loaded.policy.parameters())


def test_zero_grad_between_steps_is_harmless(monkeypatch):
    """The fused step writes whole gradients, so gradients set to None (optimizer.zero_grad) are recreated."""
    fused, autograd = train_both(monkeypatch, gradient_steps=1)
    for model in (fused, autograd):
        for optimizer in (model.actor.optimizer, model.critic.optimizer):
            optimizer.zero_grad(set_to_none=True)
        th.manual_seed(2)
        model.train(gradient_steps=2, batch_size=32)
    assert_same_update(fused, autograd)
