"""MeSO on sb3-contrib's TQC and CrossQ: equivalence to the parents, losses against a hand computation, save/load."""

import copy

import gymnasium as gym
import pytest
import torch as th
from conftest import SAC_EQUIVALENT, RecordingLogger, assert_same_parameters, make_fixed_batch, squashed_log_prob
from sb3_contrib import TQC, CrossQ

from sb3_meso import MeSO, MeSOCrossQ, MeSOTQC
from sb3_meso.experiments.grid import validate_grid

TINY = {
    "tqc": dict(policy_kwargs=dict(net_arch=[32, 32], n_quantiles=5, n_critics=2)),
    "crossq": dict(policy_delay=3, policy_kwargs=dict(net_arch=dict(pi=[32, 32], qf=[64, 64]))),
}
PAIRS = {"tqc": (TQC, MeSOTQC), "crossq": (CrossQ, MeSOCrossQ)}


@pytest.mark.parametrize("use_sde", [False, True])
@pytest.mark.parametrize("family", ["tqc", "crossq"])
def test_parent_equivalence_bitwise(family, use_sde):
    """beta=0, w=1, constant schedule: the parent's parameters, batch-norm statistics and temperature, bit for bit."""
    parent_class, meso_class = PAIRS[family]
    kwargs = dict(learning_starts=100, batch_size=32, seed=3, use_sde=use_sde, **TINY[family])
    parent = parent_class("MlpPolicy", "Pendulum-v1", **kwargs).learn(400)
    meso = meso_class("MlpPolicy", "Pendulum-v1", **SAC_EQUIVALENT, **kwargs).learn(400)
    assert meso._n_updates == parent._n_updates == 300
    assert_same_parameters(meso, parent)
    parent_state = parent.policy.state_dict()
    assert all(th.equal(tensor, parent_state[key]) for key, tensor in meso.policy.state_dict().items())
    assert th.equal(meso.log_ent_coef, parent.log_ent_coef)
    # MeSO's settings change the update, or the equality above proves nothing
    other = meso_class("MlpPolicy", "Pendulum-v1", beta=0.7, alpha_prime_schedule="constant", **kwargs).learn(400)
    other_state = other.policy.state_dict()
    assert any(not th.equal(other_state[key], parent_state[key]) for key in parent_state if key.startswith("actor."))


def standard_normal_draws(seed: int, batch: int, n_ratio_samples: int, next_first: bool) -> tuple[th.Tensor, ...]:
    """One step's draws in the parent's order (CrossQ: a' before a_1), then a_2..a_K: ``(first, next_state, extra)``."""
    gen = th.Generator().manual_seed(seed)
    a, b = th.empty(batch, 1).normal_(generator=gen), th.empty(batch, 1).normal_(generator=gen)
    extra = th.empty(n_ratio_samples - 1, batch, 1).normal_(generator=gen)
    return (b, a, extra) if next_first else (a, b, extra)


def quantile_huber_loss_by_hand(current: th.Tensor, target: th.Tensor) -> th.Tensor:
    """TQC's loss written out: ``mean |tau_i - 1{u < 0}| huber(u)``, ``u = y_k - z_ji``, ``tau_i = (i + 1/2) / M``."""
    n_quantiles = current.shape[2]
    taus = (th.arange(n_quantiles, dtype=th.float32) + 0.5) / n_quantiles
    u = target[:, None, None, :] - current[:, :, :, None]  # (batch, critics, quantiles, targets)
    huber = th.where(u.abs() <= 1, 0.5 * u**2, u.abs() - 0.5)
    return ((taus[None, None, :, None] - (u < 0).float()).abs() * huber).mean()


def ratio_by_hand(log_pis: th.Tensor, qs: th.Tensor, alpha: float, clip: tuple[float, float]) -> tuple[th.Tensor, th.Tensor]:
    """Eq. (15) with the self-normalised log Z over K samples: ``w = exp(l_1) / mean_k exp(l_k)``, ``l = Q/alpha - log pi``."""
    logits = qs / alpha - log_pis
    raw = th.exp(logits[0]) / th.exp(logits).mean(0)
    return raw.clamp(*clip), raw


@pytest.mark.parametrize("forward_kl_gradient", ["score", "pathwise"])
@pytest.mark.parametrize("family", ["tqc", "crossq"])
def test_losses_match_hand_computation(monkeypatch, family, forward_kl_gradient):
    beta, weight, alpha, gamma, n_samples, clip = 0.7, 3.0, 0.3, 0.97, 4, (0.9, 1.1)
    family_kwargs = (
        dict(top_quantiles_to_drop_per_net=2, policy_kwargs=dict(net_arch=[8, 8], n_quantiles=5, n_critics=2))
        if family == "tqc"
        else dict(policy_delay=1, policy_kwargs=dict(net_arch=dict(pi=[8, 8], qf=[16, 16])))
    )
    model = PAIRS[family][1](
        "MlpPolicy",
        "Pendulum-v1",
        beta=beta,
        alpha_prime_weight=weight,
        alpha_prime_schedule="linear",
        n_ratio_samples=n_samples,
        ent_coef=alpha,
        gamma=gamma,
        learning_rate=1e-3,
        ratio_clip=clip,
        forward_kl_gradient=forward_kl_gradient,
        seed=0,
        **family_kwargs,
    )
    logger = RecordingLogger()
    model.set_logger(logger)
    model._current_progress_remaining = 0.4
    batch = make_fixed_batch(3, 1, 16)
    monkeypatch.setattr(model.replay_buffer, "sample", lambda *args, **kwargs: batch)
    actor_before, critic_before = copy.deepcopy(model.actor), copy.deepcopy(model.critic)
    target_before = copy.deepcopy(model.critic_target) if family == "tqc" else None
    th.manual_seed(11)
    model.train(gradient_steps=1, batch_size=16)
    noise_first, noise_next, noise_extra = standard_normal_draws(11, 16, n_samples, next_first=family == "crossq")
    critic_after = copy.deepcopy(model.critic)

    def gaussian(actor, observations, bn_training):
        if family == "crossq":
            actor.set_bn_training_mode(bn_training)
        mean, log_std, _ = actor.get_action_dist_params(observations)
        return mean, log_std.exp()

    def q_estimate(critic, observations, actions):
        if family == "tqc":  # TQC's actor reads the mean of every quantile of every critic
            return critic(observations, actions).mean(dim=(1, 2))
        critic.set_bn_training_mode(False)
        return th.cat(critic(observations, actions), dim=1).min(dim=1).values

    # Critic target (Eq. 17) with alpha' = alpha * w * p, and the parent's critic loss
    alpha_prime = alpha * weight * 0.4
    with th.no_grad():
        next_mean, next_std = gaussian(copy.deepcopy(actor_before), batch.next_observations, bn_training=False)
        g_next = next_mean + noise_next * next_std
        next_log_prob = squashed_log_prob(g_next, next_mean, next_std).reshape(-1, 1)
        not_done = (1 - batch.dones) * gamma
        if family == "tqc":
            pooled = th.sort(target_before(batch.next_observations, th.tanh(g_next)).reshape(16, -1)).values
            y = batch.rewards + not_done * (pooled[:, : 10 - 2 * 2] - alpha_prime * next_log_prob)
            critic_loss = quantile_huber_loss_by_hand(critic_before(batch.observations, batch.actions), y)
        else:  # CrossQ: one pass over (s, a) and (s', a') in batch-norm training mode
            joint = copy.deepcopy(critic_before)
            joint.set_bn_training_mode(True)
            observations = th.cat([batch.observations, batch.next_observations])
            q_all = th.cat(joint(observations, th.cat([batch.actions, th.tanh(g_next)])), dim=1)
            y = batch.rewards + not_done * (q_all[16:].min(dim=1, keepdim=True).values - alpha_prime * next_log_prob)
            critic_loss = 0.5 * sum(((q_all[:16, j : j + 1] - y) ** 2).mean() for j in range(2))

        # Ratio (Eq. 15) from the critic after its update; the actor's pass in the parent's batch-norm mode
        mean, std = gaussian(copy.deepcopy(actor_before), batch.observations, bn_training=True)
        samples = th.cat([(mean + noise_first * std).unsqueeze(0), mean + noise_extra * std])  # (K, B, 1)
        log_pis = squashed_log_prob(samples, mean, std)
        qs = th.stack([q_estimate(critic_after, batch.observations, th.tanh(s)) for s in samples])
        ratio, raw_ratio = ratio_by_hand(log_pis, qs, alpha, clip)
        actor_loss = (alpha * log_pis[0] - qs[0] - beta * alpha * ratio * log_pis[0]).mean()

    history = logger.history
    assert history["alpha_prime"][0] == pytest.approx(alpha_prime, rel=1e-6)
    assert history["critic_loss"][0] == pytest.approx(critic_loss.item(), rel=1e-5)
    assert history["ratio_mean"][0] == pytest.approx(ratio.mean().item(), rel=1e-5)
    assert history["ratio_clip_fraction"][0] == pytest.approx(
        ((raw_ratio < clip[0]) | (raw_ratio > clip[1])).float().mean().item()
    )
    assert history["actor_loss"][0] == pytest.approx(actor_loss.item(), rel=1e-5, abs=1e-6)
    assert history["q_mean"][0] == pytest.approx(qs[0].mean().item(), rel=1e-5)

    # The actor's gradient (Eq. 16): the forward-KL term at the fixed sample ("score") or through it ("pathwise")
    leaves = copy.deepcopy(actor_before)
    mean_g, std_g = gaussian(leaves, batch.observations, bn_training=True)
    g1 = mean_g + std_g * noise_first
    log_pi = squashed_log_prob(g1, mean_g, std_g)
    log_pi_forward_kl = squashed_log_prob(g1.detach(), mean_g, std_g) if forward_kl_gradient == "score" else log_pi
    frozen_critic = copy.deepcopy(critic_after).requires_grad_(False)
    q = q_estimate(frozen_critic, batch.observations, th.tanh(g1))
    (alpha * log_pi - q - beta * alpha * ratio * log_pi_forward_kl).mean().backward()
    hand_grads = dict(leaves.named_parameters())
    for name, param in model.actor.named_parameters():
        assert th.allclose(param.grad, hand_grads[name].grad, rtol=1e-4, atol=1e-6), name


def test_crossq_policy_delay_holds_the_actor_and_temperature():
    """policy_delay=2: of two consecutive gradient steps, exactly the one CrossQ's count picks moves the actor and alpha."""
    tiny = dict(TINY["crossq"], policy_delay=2)
    model = MeSOCrossQ("MlpPolicy", "Pendulum-v1", learning_starts=50, batch_size=16, seed=0, **tiny)
    model.learn(61)
    for _ in range(2):
        logger = RecordingLogger()
        model.set_logger(logger)
        with_actor = (model._n_updates + 1) % 2 == 0
        actor, log_ent_coef = copy.deepcopy(model.actor.state_dict()), model.log_ent_coef.detach().clone()
        model.train(gradient_steps=1, batch_size=16)
        actor_moved = any(not th.equal(v, model.actor.state_dict()[k]) for k, v in actor.items() if k.endswith("weight"))
        assert actor_moved == with_actor
        assert (not th.equal(model.log_ent_coef.detach(), log_ent_coef)) == with_actor
        assert ("actor_loss" in logger.history) == with_actor


@pytest.mark.parametrize("family", ["tqc", "crossq"])
def test_save_load_round_trip(family, tmp_path):
    meso_class = PAIRS[family][1]
    model = meso_class(
        "MlpPolicy", "Pendulum-v1", beta=0.5, ratio_clip=(0.7, 1.4), forward_kl_gradient="pathwise",
        learning_starts=50, batch_size=16, seed=1, **TINY[family],
    )  # fmt: skip
    model.learn(120)
    model.save(tmp_path / "model.zip")
    loaded = meso_class.load(tmp_path / "model.zip", env=gym.make("Pendulum-v1"))
    assert type(loaded) is meso_class
    assert_same_parameters(model, loaded)
    assert (loaded.beta, loaded.ratio_clip, loaded.forward_kl_gradient) == (0.5, (0.7, 1.4), "pathwise")
    observations = th.randn(4, 3).numpy()
    assert (model.predict(observations, deterministic=True)[0] == loaded.predict(observations, deterministic=True)[0]).all()
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded._n_updates > model._n_updates


@pytest.mark.parametrize("family", ["tqc", "crossq"])
def test_parent_zip_is_refused_with_its_loader_named(family, tmp_path):
    parent_class, meso_class = PAIRS[family]
    parent_class("MlpPolicy", "Pendulum-v1", **TINY[family]).save(tmp_path / "parent.zip")
    with pytest.raises(ValueError, match=f"not saved by {meso_class.__name__}.*sb3_contrib.{parent_class.__name__}.load"):
        meso_class.load(tmp_path / "parent.zip")


def test_another_meso_class_zip_is_refused(tmp_path):
    """A zip of MeSO on one parent does not load into MeSO on another (it would fail later, inside learn)."""
    classes = {"MeSO": MeSO, "MeSOTQC": MeSOTQC, "MeSOCrossQ": MeSOCrossQ}
    for name, cls in classes.items():
        cls("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8, 8])).save(tmp_path / f"{name}.zip")
    for saved_name in classes:
        for loader_name, loader in classes.items():
            if loader_name == saved_name:
                assert type(loader.load(tmp_path / f"{saved_name}.zip")) is loader
            else:
                with pytest.raises(ValueError, match=f"not by {loader_name} .*load it with sb3_meso.{saved_name}.load"):
                    loader.load(tmp_path / f"{saved_name}.zip")


@pytest.mark.parametrize("family", ["tqc", "crossq"])
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [(dict(beta=-0.1), "beta"), (dict(ratio_clip=(1.1, 1.2)), "ratio_clip"), (dict(forward_kl_gradient="x"), "forward_kl")],
)
def test_bad_input_raises_before_env_is_built(family, kwargs, message):
    # An unknown env id would raise gymnasium's error: MeSO's check must come first
    with pytest.raises(ValueError, match=message):
        PAIRS[family][1]("MlpPolicy", "NoSuchEnv-v0", **kwargs)


def test_compare_accepts_the_family():
    hyperparams = {"meso_tqc": {"top_quantiles_to_drop_per_net": 3, "beta": 0.5}, "meso_crossq": {"policy_delay": 2}}
    assert validate_grid(["meso_tqc", "tqc", "meso_crossq", "crossq"], ["Pendulum-v1"], hyperparams) == []
    errors = validate_grid(["meso_crossq"], ["Pendulum-v1"], {"meso_crossq": {"compile_update": True, "beta": -1}})
    assert any("does not take 'compile_update'" in error for error in errors)
    assert any("`beta` must be a finite float >= 0" in error for error in errors)
