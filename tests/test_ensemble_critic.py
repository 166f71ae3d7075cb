"""The ensemble critic computes the same update as SB3's critic layout, and works wherever it does."""

import numpy as np
import pytest
import torch as th
from conftest import assert_trained
from stable_baselines3.common.envs import SimpleMultiObsEnv
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_meso import MeSO
from sb3_meso.meso.policies import EnsembleContinuousCritic


def copy_into_ensemble(ensemble: EnsembleContinuousCritic, critic: ContinuousCritic) -> None:
    """Copy the weights of an SB3 ``ContinuousCritic`` into an ensemble of the same architecture."""
    ensemble.features_extractor.load_state_dict(critic.features_extractor.state_dict())
    sb3_layers = [[m for m in q_net if isinstance(m, th.nn.Linear)] for q_net in critic.q_networks]
    ensemble_layers = [m for m in ensemble.q_networks if hasattr(m, "bias")]
    with th.no_grad():
        for depth, layer in enumerate(ensemble_layers):
            layer.weight.copy_(th.stack([q_net[depth].weight.T for q_net in sb3_layers]))
            layer.bias.copy_(th.stack([q_net[depth].bias.unsqueeze(0) for q_net in sb3_layers]))


def make_pair(**kwargs):
    common = dict(learning_starts=10, batch_size=32, seed=0, **kwargs)
    policy_kwargs = common.pop("policy_kwargs", {})
    sb3_layout = MeSO("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(ensemble_critic=False, **policy_kwargs), **common)
    ensemble = MeSO("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, **common)
    ensemble.actor.load_state_dict(sb3_layout.actor.state_dict())
    copy_into_ensemble(ensemble.critic, sb3_layout.critic)
    copy_into_ensemble(ensemble.critic_target, sb3_layout.critic_target)
    with th.no_grad():
        ensemble.log_ent_coef.copy_(sb3_layout.log_ent_coef)
    return sb3_layout, ensemble


def ensemble_as_sb3_state(critic: EnsembleContinuousCritic, reference: ContinuousCritic) -> dict[str, th.Tensor]:
    state = {}
    layers = [m for m in critic.q_networks if hasattr(m, "bias")]
    for j, q_net in enumerate(reference.q_networks):
        linear_names = [name for name, module in q_net.named_children() if isinstance(module, th.nn.Linear)]
        for depth, name in enumerate(linear_names):
            state[f"qf{j}.{name}.weight"] = layers[depth].weight[j].T
            state[f"qf{j}.{name}.bias"] = layers[depth].bias[j, 0]
    return state


def fixed_batch(batch_size=32):
    gen = th.Generator().manual_seed(3)
    return ReplayBufferSamples(
        observations=th.randn(batch_size, 3, generator=gen),
        actions=th.rand(batch_size, 1, generator=gen) * 2 - 1,
        next_observations=th.randn(batch_size, 3, generator=gen),
        dones=(th.rand(batch_size, 1, generator=gen) < 0.2).float(),
        rewards=th.randn(batch_size, 1, generator=gen),
    )


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(),
        dict(use_sde=True),
        dict(beta=0.0, n_ratio_samples=1),
        dict(n_ratio_samples=4),
        dict(policy_kwargs=dict(share_features_extractor=True)),
    ],
)
def test_ensemble_computes_the_same_update(monkeypatch, kwargs):
    sb3_layout, ensemble = make_pair(**kwargs)
    assert isinstance(sb3_layout.critic, ContinuousCritic) and isinstance(ensemble.critic, EnsembleContinuousCritic)
    batch = fixed_batch()
    for model in (sb3_layout, ensemble):
        monkeypatch.setattr(model.replay_buffer, "sample", lambda *args, **kw: batch)
        model._current_progress_remaining = 0.6
        model.set_logger(Logger(folder=None, output_formats=[]))
        th.manual_seed(42)
        model.train(gradient_steps=3, batch_size=32)

    for name, tensor in sb3_layout.actor.state_dict().items():
        assert th.allclose(tensor, ensemble.actor.state_dict()[name], rtol=1e-5, atol=1e-6), name
    for critic_name in ("critic", "critic_target"):
        reference = getattr(sb3_layout, critic_name)
        converted = ensemble_as_sb3_state(getattr(ensemble, critic_name), reference)
        for name, tensor in reference.state_dict().items():
            if name.startswith("qf"):
                assert th.allclose(tensor, converted[name], rtol=1e-5, atol=1e-6), f"{critic_name}.{name}"
    assert th.allclose(sb3_layout.log_ent_coef, ensemble.log_ent_coef, rtol=1e-6)
    # The update happened (the comparison is not between two untouched copies).
    assert not th.equal(ensemble.critic.q_networks[0].weight, ensemble.critic_target.q_networks[0].weight)


def test_ensemble_forward_matches_sb3_critic():
    sb3_layout, ensemble = make_pair()
    obs, actions = th.randn(64, 3), th.rand(64, 1) * 2 - 1
    expected = th.cat(sb3_layout.critic(obs, actions), dim=1)
    assert th.allclose(ensemble.critic.q_values(obs, actions), expected, atol=1e-6)
    assert all(
        th.allclose(q, e, atol=1e-6) for q, e in zip(ensemble.critic(obs, actions), expected.split(1, dim=1), strict=True)
    )


def test_default_is_the_ensemble_with_fused_adam():
    model = MeSO("MlpPolicy", "Pendulum-v1")
    assert isinstance(model.critic, EnsembleContinuousCritic)
    assert model.critic.optimizer.defaults["fused"] is True
    sb3_layout = MeSO("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(ensemble_critic=False))
    assert isinstance(sb3_layout.critic, ContinuousCritic)
    assert not sb3_layout.critic.optimizer.defaults.get("fused")
    assert sb3_layout.critic.optimizer.defaults["foreach"] is True


def test_ensemble_init_matches_linear_statistics():
    critic = MeSO("MlpPolicy", "Pendulum-v1").critic
    first = critic.q_networks[0]
    bound = 1 / np.sqrt(first.weight.shape[1])
    assert first.weight.abs().max() <= bound + 1e-7 and first.bias.abs().max() <= bound + 1e-7
    assert not th.equal(first.weight[0], first.weight[1]), "critics must be initialised independently"


@pytest.mark.parametrize("ensemble_critic", [True, False])
def test_each_layout_loads_as_itself(tmp_path, ensemble_critic):
    model = MeSO(
        "MlpPolicy", "Pendulum-v1", learning_starts=20, batch_size=16, policy_kwargs=dict(ensemble_critic=ensemble_critic)
    )
    model.learn(60)
    model.save(tmp_path / "model")
    loaded = MeSO.load(tmp_path / "model")
    assert type(loaded.critic) is type(model.critic)
    assert type(loaded.critic_target) is type(model.critic_target)
    for name, tensor in model.policy.state_dict().items():
        assert th.equal(tensor, loaded.policy.state_dict()[name]), name
    loaded.set_env(model.get_env())
    loaded.learn(40, reset_num_timesteps=False)


def test_sb3_layout_with_dict_observations():
    env = SimpleMultiObsEnv(random_start=False, discrete_actions=False)
    policy_kwargs = dict(ensemble_critic=False, net_arch=[16])
    assert_trained(MeSO("MultiInputPolicy", env, learning_starts=20, batch_size=16, policy_kwargs=policy_kwargs), 60)
