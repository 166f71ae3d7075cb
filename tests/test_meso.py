"""Core MeSO behaviour: SAC equivalence, losses against a hand computation, the ratio, alpha', bad input."""

import ast
import inspect
import io
import json
import math
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import SAC_EQUIVALENT, RecordingLogger, assert_same_parameters, make_fixed_batch, squashed_log_prob
from stable_baselines3 import SAC

from sb3_meso import MeSO, MeSOCrossQ, MeSOTQC
from sb3_meso.common.objective import forward_kl_log_prob, importance_ratio

# The SB3-layout critic: MeSO reproduces SAC bit for bit on it.
SB3_LAYOUT = dict(ensemble_critic=False)


@pytest.mark.parametrize("forward_kl_gradient", ["score", "pathwise"])
@pytest.mark.parametrize("use_sde", [False, True])
def test_sac_equivalence_bitwise(use_sde, forward_kl_gradient):
    kwargs = dict(learning_starts=100, batch_size=64, use_sde=use_sde, seed=3)
    sac = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[32, 32]), **kwargs).learn(400)
    meso_kwargs = dict(policy_kwargs=dict(net_arch=[32, 32], **SB3_LAYOUT), **kwargs)
    meso = MeSO("MlpPolicy", "Pendulum-v1", forward_kl_gradient=forward_kl_gradient, **SAC_EQUIVALENT, **meso_kwargs)
    meso.learn(400)
    assert meso._n_updates == sac._n_updates == 300
    assert_same_parameters(meso, sac)
    assert th.equal(meso.log_ent_coef, sac.log_ent_coef)
    # A MeSO setting must actually change the update, or the equality above proves nothing.
    other = MeSO("MlpPolicy", "Pendulum-v1", beta=0.7, alpha_prime_weight=1.0, alpha_prime_schedule="constant", **meso_kwargs)
    other.learn(400)
    actor_other, actor_sac = other.get_parameters()["policy"], sac.get_parameters()["policy"]
    assert any(not th.equal(actor_other[key], actor_sac[key]) for key in actor_sac if key.startswith("actor."))


# --- hand computation -----------------------------------------------------------------------------------


def mlp_forward(x: th.Tensor, weights: list[tuple[th.Tensor, th.Tensor]]) -> th.Tensor:
    """Linear layers with ReLU between them (SB3's create_mlp), written out."""
    for i, (weight, bias) in enumerate(weights):
        x = x @ weight.T + bias
        if i < len(weights) - 1:
            x = th.relu(x)
    return x


def linear_layers(state_dict: dict[str, th.Tensor], prefix: str) -> list[tuple[th.Tensor, th.Tensor]]:
    names = sorted({k[len(prefix) :].split(".")[0] for k in state_dict if k.startswith(prefix)}, key=int)
    return [(state_dict[f"{prefix}{n}.weight"], state_dict[f"{prefix}{n}.bias"]) for n in names]


def critic_layers(state_dict: dict[str, th.Tensor], critic: int) -> list[tuple[th.Tensor, th.Tensor]]:
    """Critic ``critic``'s (weight, bias) pairs in nn.Linear convention, from either critic layout."""
    if any(k.startswith("qf0.") for k in state_dict):
        return linear_layers(state_dict, f"qf{critic}.")
    names = sorted({k.split(".")[1] for k in state_dict if k.startswith("q_networks.")}, key=int)
    return [(state_dict[f"q_networks.{n}.weight"][critic].T, state_dict[f"q_networks.{n}.bias"][critic, 0]) for n in names]


def replay_draws(seed: int, batch: int, action_dim: int, n_ratio_samples: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    The standard-normal draws of one gradient step seeded with ``seed``, in the order the update makes them:
    a_1 ~ pi(.|s), a' ~ pi(.|s'), then a_2..a_K ~ pi(.|s). A different order in the model fails the test.
    """
    gen = th.Generator().manual_seed(seed)
    first = th.empty(batch, action_dim).normal_(generator=gen)
    next_state = th.empty(batch, action_dim).normal_(generator=gen)
    extra = th.empty(n_ratio_samples - 1, batch, action_dim).normal_(generator=gen)
    return first, next_state, extra


# The critic layouts the eager gradient step runs on (the compiled step is checked against it in
# test_compiled_update.py)
UPDATES = {"sb3_layout": False, "ensemble": True}


@pytest.mark.parametrize("n_step", [False, True])
@pytest.mark.parametrize("forward_kl_gradient", ["score", "pathwise"])
@pytest.mark.parametrize("update", list(UPDATES))
@pytest.mark.parametrize("n_ratio_samples", [2, 4])
def test_losses_match_hand_computation(monkeypatch, n_ratio_samples, update, forward_kl_gradient, n_step):
    beta, weight, alpha, gamma, lr = 0.7, 3.0, 0.3, 0.97, 1e-3
    model = MeSO(
        "MlpPolicy",
        "Pendulum-v1",
        beta=beta,
        alpha_prime_weight=weight,
        alpha_prime_schedule="linear",
        n_ratio_samples=n_ratio_samples,
        ent_coef=alpha,
        gamma=gamma,
        learning_rate=lr,
        ratio_clip=(0.9, 1.1),
        policy_kwargs=dict(net_arch=[8, 8], ensemble_critic=UPDATES[update]),
        forward_kl_gradient=forward_kl_gradient,
        seed=0,
    )
    logger = RecordingLogger()
    model.set_logger(logger)
    model._current_progress_remaining = 0.4
    batch = make_fixed_batch(3, 1, 16)
    # n-step replay: a per-sample discount gamma ** n instead of gamma (n = 1, 2 or 3)
    discounts = gamma ** th.randint(1, 4, (16, 1), generator=th.Generator().manual_seed(5)).float() if n_step else gamma
    if n_step:
        batch = batch._replace(discounts=discounts)
    monkeypatch.setattr(model.replay_buffer, "sample", lambda *args, **kwargs: batch)

    actor_before = {k: v.clone() for k, v in model.actor.state_dict().items()}
    critic_before = {k: v.clone() for k, v in model.critic.state_dict().items()}
    target_before = {k: v.clone() for k, v in model.critic_target.state_dict().items()}
    th.manual_seed(11)
    model.train(gradient_steps=1, batch_size=16)
    noise_first, noise_next, noise_extra = replay_draws(11, 16, 1, n_ratio_samples)
    critic_after = {k: v.clone() for k, v in model.critic.state_dict().items()}

    def actor_params(state, obs):
        latent = th.relu(mlp_forward(obs, linear_layers(state, "latent_pi.")))
        mean = latent @ state["mu.weight"].T + state["mu.bias"]
        log_std = (latent @ state["log_std.weight"].T + state["log_std.bias"]).clamp(-20, 2)
        return mean, log_std.exp()

    def q_min(state, obs, actions):
        q_in = th.cat([obs, actions], dim=-1)
        return th.min(mlp_forward(q_in, critic_layers(state, 0)), mlp_forward(q_in, critic_layers(state, 1)))

    # Critic target, Eq. (17), with alpha' = alpha * w * p
    alpha_prime = alpha * weight * 0.4
    next_mean, next_std = actor_params(actor_before, batch.next_observations)
    g_next = next_mean + noise_next * next_std
    next_log_prob = squashed_log_prob(g_next, next_mean, next_std).reshape(-1, 1)
    next_q = q_min(target_before, batch.next_observations, th.tanh(g_next))
    y = batch.rewards + (1 - batch.dones) * discounts * (next_q - alpha_prime * next_log_prob)
    q_buffer = th.cat([batch.observations, batch.actions], dim=1)
    critic_loss = 0.5 * sum(((mlp_forward(q_buffer, critic_layers(critic_before, j)) - y) ** 2).mean() for j in (0, 1))

    # Ratio, Eq. (15) with the self-normalised log Z estimate, from the critic after its update
    mean, std = actor_params(actor_before, batch.observations)
    g1 = mean + noise_first * std
    samples = th.cat([g1.unsqueeze(0), mean + noise_extra * std], dim=0)  # (K, B, A)
    assert samples.shape == (n_ratio_samples, 16, 1)
    log_pis = squashed_log_prob(samples, mean, std)  # (K, B)
    qs = th.stack([q_min(critic_after, batch.observations, th.tanh(s)).squeeze(-1) for s in samples])
    logits = qs / alpha - log_pis
    log_z_hat = th.log(th.exp(logits - logits.max(0).values).mean(0)) + logits.max(0).values
    raw_ratio = th.exp(logits[0] - log_z_hat)
    ratio = raw_ratio.clamp(0.9, 1.1)
    actor_loss = (alpha * log_pis[0] - qs[0] - beta * alpha * ratio * log_pis[0]).mean()

    history = logger.history
    assert history["alpha_prime"][0] == pytest.approx(alpha_prime, rel=1e-6)
    assert history["critic_loss"][0] == pytest.approx(critic_loss.item(), rel=1e-5)
    assert history["ratio_mean"][0] == pytest.approx(ratio.mean().item(), rel=1e-5)
    assert history["ratio_clip_fraction"][0] == pytest.approx(((raw_ratio < 0.9) | (raw_ratio > 1.1)).float().mean().item())
    assert history["actor_loss"][0] == pytest.approx(actor_loss.item(), rel=1e-5, abs=1e-6)
    assert history["q_mean"][0] == pytest.approx(qs[0].mean().item(), rel=1e-5)
    assert history["policy_std"][0] == pytest.approx(std.mean().item(), rel=1e-5)

    # The actor's gradient (Eq. 16), ratio detached: SAC's terms through the reparameterised action; the
    # forward-KL term at the fixed sample ("score": only mean and std move) or through the action ("pathwise").
    leaves = {k: v.clone().requires_grad_(True) for k, v in actor_before.items()}
    mean_g, std_g = actor_params(leaves, batch.observations)
    g1_g = mean_g + std_g * noise_first
    log_pi_g = squashed_log_prob(g1_g, mean_g, std_g)
    q_g = q_min(critic_after, batch.observations, th.tanh(g1_g)).squeeze(-1)
    log_pi_forward_kl = squashed_log_prob(g1_g.detach(), mean_g, std_g) if forward_kl_gradient == "score" else log_pi_g
    hand_loss = (alpha * log_pi_g - q_g - beta * alpha * ratio.detach() * log_pi_forward_kl).mean()
    hand_loss.backward()
    for name, param in model.actor.named_parameters():
        assert th.allclose(param.grad, leaves[name].grad, rtol=1e-4, atol=1e-6), name
    # The two readings differ in the gradient: the other reading's hand gradient must not match.
    other_leaves = {k: v.clone().requires_grad_(True) for k, v in actor_before.items()}
    mean_o, std_o = actor_params(other_leaves, batch.observations)
    g1_o = mean_o + std_o * noise_first
    log_pi_o = squashed_log_prob(g1_o, mean_o, std_o)
    other_forward_kl = log_pi_o if forward_kl_gradient == "score" else squashed_log_prob(g1_o.detach(), mean_o, std_o)
    q_o = q_min(critic_after, batch.observations, th.tanh(g1_o)).squeeze(-1)
    (alpha * log_pi_o - q_o - beta * alpha * ratio.detach() * other_forward_kl).mean().backward()
    assert not all(
        th.allclose(param.grad, other_leaves[name].grad, rtol=1e-4, atol=1e-6)
        for name, param in model.actor.named_parameters()
    )
    # The critic took no gradient from the actor loss: its grads are the critic loss's alone.
    critic_leaves = {k: v.clone().requires_grad_(True) for k, v in critic_before.items()}
    hand_critic_loss = 0.5 * sum(((mlp_forward(q_buffer, critic_layers(critic_leaves, j)) - y) ** 2).mean() for j in (0, 1))
    hand_critic_loss.backward()
    for name, param in model.critic.named_parameters():
        assert th.allclose(param.grad, critic_leaves[name].grad, rtol=1e-4, atol=1e-6), name


def test_ratio_within_clip_bounds_and_self_normalised():
    clip = (0.5, 3.0)
    gen = th.Generator().manual_seed(0)
    log_probs = th.randn(5, 1000, generator=gen)
    q_values = th.randn(5, 1000, generator=gen)
    ratio, clip_fraction = importance_ratio(log_probs, q_values, th.tensor(1.0), clip)
    extreme, _ = importance_ratio(log_probs * 100, q_values * 1e4, th.tensor(1e-3), clip)
    assert th.all(extreme >= 0.5) and th.all(extreme <= 3.0) and th.isfinite(extreme).all()
    assert ratio.shape == (1000, 1)
    assert th.all(ratio >= 0.5) and th.all(ratio <= 3.0)
    assert 0 < clip_fraction.item() < 1
    # Equal logits for all K samples: w = 1 exactly (the log Z estimate is exact).
    ratio, clip_fraction = importance_ratio(th.zeros(5, 3), th.ones(5, 3), th.tensor(0.5), clip)
    assert th.allclose(ratio, th.ones(3, 1)) and clip_fraction.item() == 0
    # Hand value: K=5, l = (0, log 2, 0, 0, 0) -> w = 1 / mean(1, 2, 1, 1, 1) = 5/6, inside (0.5, 3).
    logits = th.tensor([[0.0], [math.log(2)], [0.0], [0.0], [0.0]])
    # log pi is -logits here, so l_k = logits: w = exp(0) / (6/5) = 5/6
    ratio, _ = importance_ratio(-logits, th.zeros(5, 1), th.tensor(1.0), clip)
    assert ratio.item() == pytest.approx(5 / 6, rel=1e-6)


# --- the forward-KL term's two readings -------------------------------------------------------------------


def gaussian_sample(batch: int = 64, action_dim: int = 3):
    """A squashed Gaussian sample with the pre-tanh action as a leaf, to see where gradients go."""
    gen = th.Generator().manual_seed(4)
    mean = th.randn(batch, action_dim, generator=gen).requires_grad_(True)
    log_std = (0.3 * th.randn(batch, action_dim, generator=gen)).requires_grad_(True)
    noise = th.randn(batch, action_dim, generator=gen)
    std = log_std.exp()
    gaussian_actions = (mean + noise * std).detach().requires_grad_(True)
    actions = th.tanh(gaussian_actions)
    log_prob = (squashed_log_prob(gaussian_actions, mean, std)).reshape(-1, 1)
    return mean, log_std, std, noise, gaussian_actions, actions, log_prob


def test_score_reading_moves_mean_and_std_only():
    mean, log_std, std, noise, gaussian_actions, actions, log_prob = gaussian_sample()
    term = forward_kl_log_prob("score", log_prob, gaussian_actions, actions, mean, std)
    # Its value is log pi(a_1|s), as under the pathwise reading
    assert th.allclose(term, log_prob)
    grad_mean, grad_log_std, grad_action = th.autograd.grad(
        term.sum(), [mean, log_std, gaussian_actions], allow_unused=True, materialize_grads=True
    )
    # No gradient through the sampled action, and the score in closed form: eps / std and eps^2 - 1
    assert th.count_nonzero(grad_action) == 0
    assert th.allclose(grad_mean, noise / std, rtol=1e-5, atol=1e-6)
    assert th.allclose(grad_log_std, noise**2 - 1, rtol=1e-5, atol=1e-6)


def test_pathwise_reading_goes_through_the_action():
    mean, _, std, _, gaussian_actions, actions, log_prob = gaussian_sample()
    term = forward_kl_log_prob("pathwise", log_prob, gaussian_actions, actions, mean, std)
    assert term is log_prob
    (grad_action,) = th.autograd.grad(term.sum(), [gaussian_actions])
    assert th.count_nonzero(grad_action) > 0


def test_beta_zero_gives_the_same_numbers_under_both_readings():
    models = [
        MeSO("MlpPolicy", "Pendulum-v1", beta=0.0, forward_kl_gradient=reading, learning_starts=50, seed=5).learn(200)
        for reading in ("score", "pathwise")
    ]
    assert_same_parameters(*models)


def test_readings_differ_with_beta():
    models = [
        MeSO("MlpPolicy", "Pendulum-v1", forward_kl_gradient=reading, learning_starts=50, seed=5).learn(200)
        for reading in ("score", "pathwise")
    ]
    actor_a, actor_b = (model.actor.state_dict() for model in models)
    assert any(not th.equal(actor_a[key], actor_b[key]) for key in actor_a)


def test_ratio_bounds_during_training():
    model = MeSO("MlpPolicy", "Pendulum-v1", learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=[16]), seed=1)
    logger = RecordingLogger()
    model.set_logger(logger)
    model.learn(300)
    ratios = logger.history["ratio_mean"]
    assert len(ratios) == 250
    assert all(0.8 <= r <= 1.2 for r in ratios)
    assert all(0 <= f <= 1 for f in logger.history["ratio_clip_fraction"])


def track_progress(model, monkeypatch) -> list[float]:
    progress: list[float] = []
    original = model.train

    def train(gradient_steps, batch_size=64):
        progress.append(model._current_progress_remaining)
        original(gradient_steps, batch_size)

    monkeypatch.setattr(model, "train", train)
    return progress


@pytest.mark.parametrize(
    "schedule, ent_coef",
    [("linear", "auto"), ("constant", "auto"), ("linear", 0.2), (lambda p: p**2, "auto")],
)
def test_alpha_prime_follows_schedule(monkeypatch, schedule, ent_coef):
    weight = 2.5
    model = MeSO(
        "MlpPolicy",
        "Pendulum-v1",
        alpha_prime_weight=weight,
        alpha_prime_schedule=schedule,
        ent_coef=ent_coef,
        learning_starts=50,
        batch_size=32,
        policy_kwargs=dict(net_arch=[16]),
        seed=0,
    )
    logger = RecordingLogger()
    model.set_logger(logger)
    progress = track_progress(model, monkeypatch)
    model.learn(250)
    alpha, alpha_prime = logger.history["ent_coef"], logger.history["alpha_prime"]
    assert len(alpha_prime) == len(progress) == 200
    multiplier = {"linear": lambda p: p, "constant": lambda p: 1.0}.get(schedule, schedule)
    for p, a, a_prime in zip(progress, alpha, alpha_prime, strict=True):
        assert a_prime == pytest.approx(a * weight * multiplier(p), rel=1e-5, abs=1e-12)
    if ent_coef == 0.2:
        assert all(a == pytest.approx(0.2) for a in alpha)
    if schedule == "linear":
        assert progress[-1] == pytest.approx(0.0, abs=1e-9)
        assert alpha_prime[-1] < 1e-6
        assert progress[0] == pytest.approx(1 - 51 / 250) and alpha_prime[0] > 0.5 * weight * alpha[0]


def horizon_model(**kwargs) -> MeSO:
    return MeSO(
        "MlpPolicy",
        "Pendulum-v1",
        alpha_prime_weight=3.0,
        learning_starts=50,
        batch_size=32,
        policy_kwargs=dict(net_arch=[16]),
        seed=0,
        **kwargs,
    )


def learn_in_chunks(model: MeSO, chunks: list[int]) -> list[float]:
    """``learn`` in chunks with ``reset_num_timesteps=False`` (SB3's way of training in pieces); alpha' of every step."""
    logger = RecordingLogger()
    model.set_logger(logger)
    for i, chunk in enumerate(chunks):
        model.learn(chunk, reset_num_timesteps=i == 0)
    return [float(a_prime / a) for a, a_prime in zip(logger.history["ent_coef"], logger.history["alpha_prime"], strict=True)]


def test_without_a_horizon_each_learn_call_restarts_alpha_prime_s_schedule():
    """SB3's progress is that of the current learn(): chunked training anneals alpha' once per chunk."""
    factors = learn_in_chunks(horizon_model(), [150, 150])
    # Chunk 1 anneals to 0 over its 150 steps; chunk 2's progress starts again at 1 - 150/300 = 0.5
    assert factors[99] == pytest.approx(3.0 * (1 - 150 / 150), abs=1e-6)
    assert factors[100] == pytest.approx(3.0 * (1 - 151 / 300), rel=1e-6)


def test_a_horizon_holds_across_chunked_learn_calls():
    chunked = horizon_model(alpha_prime_horizon=300)
    factors = learn_in_chunks(chunked, [150, 100, 50])
    # Every gradient step t (51..300) on the one schedule 1 - t/300, whatever the chunks
    expected = [3.0 * (1 - t / 300) for t in range(51, 301)]
    assert factors == pytest.approx(expected, rel=1e-6, abs=1e-6)
    # ... which is the schedule of one learn(300): the same parameters, bit for bit
    whole = horizon_model()
    whole.learn(300)
    for (name, a), (_, b) in zip(chunked.policy.state_dict().items(), whole.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name


def test_a_horizon_longer_than_learn_s_budget_anneals_as_the_long_run():
    """learn(200) of a 1000-step horizon is the first 200 steps of the 1000-step schedule, stopped early."""
    factors = learn_in_chunks(horizon_model(alpha_prime_horizon=1000), [200])
    assert factors == pytest.approx([3.0 * (1 - t / 1000) for t in range(51, 201)], rel=1e-6)
    # Past the horizon alpha' stays at 0
    model = horizon_model(alpha_prime_horizon=100)
    model.num_timesteps = 150
    assert model.alpha_prime_factor() == 0.0


def test_the_horizon_is_saved_and_loaded(tmp_path):
    horizon_model(alpha_prime_horizon=1_000_000).save(tmp_path / "model")
    assert MeSO.load(tmp_path / "model").alpha_prime_horizon == 1_000_000


def test_a_yaml_horizon_is_a_number_of_steps():
    assert horizon_model(alpha_prime_horizon=1e6).alpha_prime_horizon == 1_000_000


def test_alpha_prime_factor_method():
    model = MeSO("MlpPolicy", "Pendulum-v1", alpha_prime_weight=7.0, policy_kwargs=dict(net_arch=[8]))
    assert model.alpha_prime_factor(1.0) == 7.0
    assert model.alpha_prime_factor(0.25) == pytest.approx(1.75)
    assert model.alpha_prime_factor(0.0) == 0.0


# --- bad input --------------------------------------------------------------------------------------------


class ExplodingEnv(gym.Env):
    """Fails if anything touches it: bad hyperparameters must be caught first."""

    def __init__(self):
        raise AssertionError("the environment was built before the hyperparameters were checked")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(beta=-0.1), "`beta` must be a finite float >= 0"),
        (dict(beta=float("nan")), "`beta`"),
        (dict(beta="0.7"), "`beta`"),
        (dict(alpha_prime_weight=-1), "`alpha_prime_weight` must be a finite float >= 0"),
        (dict(alpha_prime_weight=float("inf")), "`alpha_prime_weight`"),
        (dict(alpha_prime_schedule="cosine"), "`alpha_prime_schedule` must be one of ('linear', 'constant')"),
        (dict(alpha_prime_schedule=None), "`alpha_prime_schedule`"),
        (dict(alpha_prime_horizon=0), "`alpha_prime_horizon` must be None or a whole number of steps >= 1"),
        (dict(alpha_prime_horizon=1.5e3 + 0.5), "`alpha_prime_horizon`"),
        (dict(alpha_prime_horizon="1e6"), "`alpha_prime_horizon`"),
        (dict(ratio_clip=(1.1, 1.2)), "`ratio_clip` must be a pair (lo, hi) of floats with 0 < lo <= 1 <= hi"),
        (dict(ratio_clip=(0.0, 1.2)), "0 < lo <= 1 <= hi"),
        (dict(ratio_clip=(0.8, 0.9)), "0 < lo <= 1 <= hi"),
        (dict(ratio_clip=0.2), "`ratio_clip`"),
        (dict(ratio_clip=(0.8, 1.0, 1.2)), "`ratio_clip`"),
        (dict(n_ratio_samples=0), "`n_ratio_samples` must be an int >= 1"),
        (dict(n_ratio_samples=2.0), "`n_ratio_samples` must be an int >= 1"),
        (dict(n_ratio_samples=True), "`n_ratio_samples`"),
        (dict(forward_kl_gradient="reparameterised"), "`forward_kl_gradient` must be one of ('score', 'pathwise')"),
        (dict(forward_kl_gradient=None), "`forward_kl_gradient`"),
        (dict(compile_update="yes"), "`compile_update` must be a bool or None"),
        (dict(bf16_matmul=1), "`bf16_matmul` must be a bool"),
    ],
)
def test_bad_input_raises_before_env_is_built(kwargs, message):
    with pytest.raises(ValueError) as error:
        MeSO("MlpPolicy", ExplodingEnv, **kwargs)
    assert message in str(error.value)


def test_valid_edge_values_accepted():
    model = MeSO("MlpPolicy", "Pendulum-v1", beta=0, alpha_prime_weight=0, ratio_clip=[1, 1], n_ratio_samples=np.int64(3))
    assert model.ratio_clip == (1.0, 1.0) and model.n_ratio_samples == 3 and model.beta == 0.0


def test_single_ratio_sample_warns_once_and_ratio_is_one():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = MeSO("MlpPolicy", "Pendulum-v1", n_ratio_samples=1, learning_starts=20, batch_size=16, seed=0)
        logger = RecordingLogger()
        model.set_logger(logger)
        model.learn(60)
    messages = [str(w.message) for w in caught if "n_ratio_samples=1" in str(w.message)]
    assert len(messages) == 1 and "always 1" in messages[0]
    assert set(logger.history["ratio_mean"]) == {1.0}
    assert set(logger.history["ratio_clip_fraction"]) == {0.0}


def test_single_ratio_sample_with_beta_zero_does_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MeSO("MlpPolicy", "Pendulum-v1", beta=0.0, n_ratio_samples=1)


# --- models saved before forward_kl_gradient existed ------------------------------------------------------


def without_saved_attribute(path, name: str):
    """Rewrite a model zip as a version that did not have the attribute ``name`` would have saved it."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(buffer, "w") as target:
        for item in source.infolist():
            content = source.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                del data[name]
                content = json.dumps(data).encode()
            target.writestr(item, content)
    path.write_bytes(buffer.getvalue())


@pytest.mark.parametrize("as_file_object", [False, True])
def test_model_saved_before_forward_kl_gradient_loads_as_pathwise(tmp_path, as_file_object):
    model = MeSO("MlpPolicy", "Pendulum-v1", learning_starts=20, batch_size=16, seed=0, policy_kwargs=dict(net_arch=[8]))
    model.learn(40)
    path = tmp_path / "old.zip"
    model.save(path)
    without_saved_attribute(path, "forward_kl_gradient")
    source = open(path, "rb") if as_file_object else path  # noqa: SIM115
    with pytest.warns(UserWarning, match="saved before `forward_kl_gradient` existed") as caught:
        loaded = MeSO.load(source, env=model.get_env())
    if as_file_object:
        source.close()
    assert sum("forward_kl_gradient" in str(w.message) for w in caught) == 1
    assert loaded.forward_kl_gradient == "pathwise"
    obs = np.zeros((1, 3), dtype=np.float32)
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.learn(40, reset_num_timesteps=False)


def test_model_saved_now_keeps_its_reading_without_warning(tmp_path):
    for reading in ("score", "pathwise"):
        MeSO("MlpPolicy", "Pendulum-v1", forward_kl_gradient=reading).save(tmp_path / reading)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert MeSO.load(tmp_path / reading).forward_kl_gradient == reading
    # An explicit value at load wins over the saved one, as for any SB3 attribute
    assert MeSO.load(tmp_path / "score", forward_kl_gradient="pathwise").forward_kl_gradient == "pathwise"


# --- alpha' schedules and zips of other algorithms ---------------------------------------------------------


def raising_schedule(progress_remaining):
    raise RuntimeError("schedule bug")


@pytest.mark.parametrize(
    ("schedule", "message"),
    [
        (lambda p: -1.0, "returned -1.0 at progress_remaining=1.0; it must return a finite number >= 0"),
        (lambda p: float("nan"), "returned nan"),
        (lambda p: p - 0.5, "returned -0.5 at progress_remaining=0.0"),
        (raising_schedule, "raised RuntimeError: schedule bug at progress_remaining=1.0"),
        (lambda p: "high", "`alpha_prime_schedule` returned 'high' at progress_remaining=1.0; it must return a finite"),
    ],
)
def test_bad_alpha_prime_schedule_fails_at_construction(schedule, message):
    with pytest.raises(ValueError, match="alpha_prime_schedule") as error:
        MeSO("MlpPolicy", ExplodingEnv, alpha_prime_schedule=schedule)
    assert message in str(error.value)


def test_alpha_prime_schedule_checked_at_run_time_too():
    # Fine at the probed points (1, 0.5, 0), NaN in between
    model = MeSO("MlpPolicy", "Pendulum-v1", alpha_prime_schedule=lambda p: float("nan") if 0.6 < p < 0.9 else p)
    with pytest.raises(ValueError, match=r"`alpha_prime_schedule` returned nan at progress_remaining=0\.7"):
        model.alpha_prime_factor(0.7)


def test_loading_another_algorithms_zip_is_refused(tmp_path):
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8])).save(tmp_path / "sac")
    with pytest.raises(ValueError, match=r"not saved by MeSO .*stable_baselines3\.sac\.policies"):
        MeSO.load(tmp_path / "sac")


def test_check_parameters_lists_every_bad_value():
    errors = MeSO.check_parameters(beta=-1, ratio_clip=(2, 3), forward_kl_gradient="x", learning_rate=1e-3, foo=1)
    assert len(errors) == 3
    assert any("`beta`" in e for e in errors) and any("`ratio_clip`" in e for e in errors)
    assert any("`forward_kl_gradient`" in e for e in errors)
    assert MeSO.check_parameters(beta=0.5, alpha_prime_schedule="constant") == []


# --- the constructors' parameters ---------------------------------------------------------------------------


@pytest.mark.parametrize("algorithm", [MeSO, MeSOTQC, MeSOCrossQ])
@pytest.mark.parametrize(
    "keyword, closest",
    [("bta", "beta"), ("alpha_prime_wieght", "alpha_prime_weight"), ("learnig_rate", "learning_rate")],
)
def test_an_unknown_keyword_names_the_closest_parameter_before_env_is_built(algorithm, keyword, closest):
    with pytest.raises(TypeError) as error:
        algorithm("MlpPolicy", ExplodingEnv, beta=0.5, **{keyword: 0.5})
    expected = f"{algorithm.__name__}.__init__() got an unexpected keyword argument {keyword!r}; did you mean {closest!r}?"
    assert str(error.value) == expected
    # With nothing close, the message is Python's own (``__init__`` called directly, where Python answers)
    with pytest.raises(TypeError) as python_error:
        algorithm.__init__(object.__new__(algorithm), "MlpPolicy", ExplodingEnv, zzzz=1)
    with pytest.raises(TypeError) as error:
        algorithm("MlpPolicy", ExplodingEnv, zzzz=1)
    assert (
        str(error.value)
        == str(python_error.value)
        == f"{algorithm.__name__}.__init__() got an unexpected keyword argument 'zzzz'"
    )


def test_a_subclass_taking_any_keyword_gets_its_keywords():
    class WithOptions(MeSO):
        def __init__(self, *args, **kwargs):
            self.option = kwargs.pop("option")
            super().__init__(*args, **kwargs)

    assert WithOptions("MlpPolicy", "Pendulum-v1", option=3, beta=0.25).option == 3


def test_meso_s_parameters_are_assigned_by_name_as_sac_s_are():
    """``self.beta = ...``, one line a parameter, not ``setattr`` over ``locals()``: a reader follows each name."""
    from sb3_meso.common import mixin
    from sb3_meso.common.parameters import PARAMETER_CHECKS
    from sb3_meso.meso import meso
    from sb3_meso.meso_crossq import meso_crossq
    from sb3_meso.meso_tqc import meso_tqc

    def nodes(module):
        return list(ast.walk(ast.parse(inspect.getsource(module))))

    assigned = {
        target.attr
        for node in nodes(mixin)
        if isinstance(node, ast.Assign)
        for target in node.targets
        if isinstance(target, ast.Attribute) and getattr(target.value, "id", None) == "self"
    }
    assert set(PARAMETER_CHECKS) <= assigned
    for module in (mixin, meso, meso_tqc, meso_crossq):
        called = {node.func.id for node in nodes(module) if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)}
        assert not {"setattr", "locals"} & called, module.__name__


@pytest.mark.parametrize("algorithm", [MeSO, MeSOTQC, MeSOCrossQ])
def test_every_class_stores_each_parameter_as_checked(algorithm):
    model = algorithm(
        "MlpPolicy",
        "Pendulum-v1",
        beta=1,
        alpha_prime_weight=np.float32(2),
        alpha_prime_schedule="constant",
        alpha_prime_horizon=1e3,
        ratio_clip=[0.5, 2],
        n_ratio_samples=np.int64(3),
        forward_kl_gradient="pathwise",
        policy_kwargs=dict(net_arch=[8]),
    )
    stored = {name: getattr(model, name) for name in ("beta", "alpha_prime_weight", "alpha_prime_horizon", "ratio_clip")}
    assert stored == {"beta": 1.0, "alpha_prime_weight": 2.0, "alpha_prime_horizon": 1000, "ratio_clip": (0.5, 2.0)}
    assert type(model.alpha_prime_horizon) is int and type(model.n_ratio_samples) is int and model.n_ratio_samples == 3
    assert (model.alpha_prime_schedule, model.forward_kl_gradient) == ("constant", "pathwise")
    assert model.meso_parent_algorithm == algorithm._parent_algorithm().__name__
