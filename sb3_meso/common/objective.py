"""
MeSO's objective, each equation once, as a pure function of tensors.

Equation numbers are those of the paper ("MeSO: Max-Entropy Stable Optimization"); ``docs/algorithm.md``
states every rule, including the choices the paper leaves open. These functions compute values and nothing
else: they draw no random numbers, touch no module and log nothing, so the same definitions serve the eager
gradient step and the compiled one (``torch.compile`` traces them as they are).
"""

import math
from collections.abc import Iterable

import torch as th
from torch.nn import functional as F

# Same epsilon as SB3's SquashedDiagGaussianDistribution / TanhBijector log-prob correction.
TANH_EPSILON = 1e-6

FORWARD_KL_GRADIENTS = ("score", "pathwise")


def gaussian_log_prob(gaussian_actions: th.Tensor, mean: th.Tensor, std: th.Tensor) -> th.Tensor:
    """
    ``log N(u; mean, std)`` summed over the last (action) dimension.

    The formula is ``torch.distributions.Normal.log_prob``'s, term for term, so the numbers are SB3's to the bit
    (and the compiled step needs no distribution object).
    """
    log_density = -((gaussian_actions - mean) ** 2) / (2 * std**2) - std.log() - math.log(math.sqrt(2 * math.pi))
    return log_density.sum(dim=-1)


def squashed_log_prob(gaussian_actions: th.Tensor, actions: th.Tensor, mean: th.Tensor, std: th.Tensor) -> th.Tensor:
    """
    ``log pi(a|s)`` of the tanh-squashed Gaussian, ``a = tanh(u)``, summed over the action dimension, for samples
    of any leading shape: SB3's ``SquashedDiagGaussianDistribution.log_prob``.

    :param gaussian_actions: ``u``, the pre-tanh sample
    :param actions: ``a = tanh(u)`` (passed in, so that a gradient through ``a`` meets one tanh node, as in SB3)
    :param mean: the Gaussian's mean
    :param std: the Gaussian's standard deviation
    """
    return gaussian_log_prob(gaussian_actions, mean, std) - th.log(1 - actions**2 + TANH_EPSILON).sum(dim=-1)


def reparameterised_sample(mean: th.Tensor, std: th.Tensor, noise: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    ``a = tanh(u)``, ``u = mean + noise * std`` (``torch.distributions.Normal.rsample`` with the standard-normal
    ``noise`` drawn outside), and ``log pi(a|s)``, for ``noise`` of any leading shape broadcastable against ``mean``.

    :return: ``(u, a, log pi(a|s))``, the log-prob summed over the action dimension
    """
    gaussian_actions = mean + noise * std
    actions = th.tanh(gaussian_actions)
    return gaussian_actions, actions, squashed_log_prob(gaussian_actions, actions, mean, std)


def min_over_critics(q_values: th.Tensor) -> th.Tensor:
    """``Qmin(s, a) = min_j Q_j(s, a)``: ``(batch, n_critics)`` -> ``(batch, 1)`` (SAC's clipped double-Q)."""
    min_q_values, _ = th.min(q_values, dim=1, keepdim=True)
    return min_q_values


def temperature_loss(log_ent_coef: th.Tensor, log_prob: th.Tensor, target_entropy: float) -> th.Tensor:
    """SAC's temperature loss ``-mean(log alpha * (log pi(a|s) + target_entropy))``, unchanged by MeSO."""
    return -(log_ent_coef * (log_prob + target_entropy).detach()).mean()


def critic_target(
    rewards: th.Tensor,
    dones: th.Tensor,
    discounts: th.Tensor | float,
    next_q_values: th.Tensor,
    next_log_prob: th.Tensor,
    alpha_prime: th.Tensor,
) -> th.Tensor:
    """
    Eq. (17): ``y = r + gamma (1 - done) (min_j Q_targ_j(s', a') - alpha' log pi(a'|s'))``, with ``a' ~ pi(.|s')``.

    :param rewards: ``(batch, 1)``
    :param dones: ``(batch, 1)``
    :param discounts: ``gamma``, or ``gamma ** n`` per sample for n-step replay (``(batch, 1)``)
    :param next_q_values: the target critics' ``Q_j(s', a')``, ``(batch, n_critics)``
    :param next_log_prob: ``log pi(a'|s')``, ``(batch, 1)``
    :param alpha_prime: the critic target's entropy coefficient ``alpha'``
    """
    soft_next_values = min_over_critics(next_q_values) - alpha_prime * next_log_prob
    return rewards + (1 - dones) * discounts * soft_next_values


def truncated_quantile_target(
    rewards: th.Tensor,
    dones: th.Tensor,
    discounts: th.Tensor | float,
    next_quantiles: th.Tensor,
    n_target_quantiles: int,
    next_log_prob: th.Tensor,
    alpha_prime: th.Tensor,
) -> th.Tensor:
    """
    Eq. (17) on TQC's distributional critic: the target atoms
    ``y_i = r + gamma (1 - done) (z_(i)(s', a') - alpha' log pi(a'|s'))`` for the ``n_target_quantiles`` smallest
    atoms ``z_(i)`` of the pooled target quantiles (TQC's truncation), with ``a' ~ pi(.|s')``. With
    ``alpha' = alpha`` this is TQC's target, operation for operation.

    :param rewards: ``(batch, 1)``
    :param dones: ``(batch, 1)``
    :param discounts: ``gamma``, or ``gamma ** n`` per sample for n-step replay (``(batch, 1)``)
    :param next_quantiles: the target critics' quantiles at ``(s', a')``, ``(batch, n_critics, n_quantiles)``
    :param n_target_quantiles: how many of the smallest pooled atoms are kept
    :param next_log_prob: ``log pi(a'|s')``, ``(batch, 1)``
    :param alpha_prime: the critic target's entropy coefficient ``alpha'``
    :return: the target atoms, ``(batch, 1, n_target_quantiles)`` (broadcastable against each critic's quantiles)
    """
    sorted_quantiles, _ = th.sort(next_quantiles.reshape(next_quantiles.shape[0], -1))
    target_quantiles = sorted_quantiles[:, :n_target_quantiles] - alpha_prime * next_log_prob
    target_quantiles = rewards + (1 - dones) * discounts * target_quantiles
    return target_quantiles.unsqueeze(dim=1)


def critic_loss(current_q_values: Iterable[th.Tensor], target_q_values: th.Tensor) -> th.Tensor:
    """Eq. (18), summed over the critics: ``sum_j 0.5 * mean((Q_j(s, a) - y)^2)`` (SAC's critic loss)."""
    loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
    assert isinstance(loss, th.Tensor)
    return loss


def importance_ratio(
    log_prob: th.Tensor, q_values: th.Tensor, ent_coef: th.Tensor, ratio_clip: tuple[float, float]
) -> tuple[th.Tensor, th.Tensor]:
    """
    Eq. (15) and Remark 2: the clipped ratio ``w = pi_Q(a_1|s) / pi(a_1|s)``, ``pi_Q = exp(Q / alpha - log Z)``,
    with ``log Z(s)`` estimated by self-normalised importance sampling over ``K`` actions ``a_1..a_K ~ pi(.|s)``.

    :param log_prob: ``log pi(a_k|s)``, shape ``(K, batch)``
    :param q_values: the critic's Q estimate at ``(s, a_k)`` (``Qmin`` for twin critics, the mean quantile for
        TQC's), shape ``(K, batch)``
    :param ent_coef: the temperature ``alpha``
    :param ratio_clip: ``(lo, hi)``
    :return: ``w`` clipped to ``[lo, hi]`` (shape ``(batch, 1)``, no gradient) and the fraction of states whose
        ratio was clipped
    """
    lo, hi = ratio_clip
    n_samples = log_prob.shape[0]
    # l_k = log pi_Q(a_k|s) + log Z(s) - log pi(a_k|s); log Z cancels in the self-normalisation below.
    log_weights = (q_values / ent_coef - log_prob).detach()
    log_ratio = log_weights[0] - (th.logsumexp(log_weights, dim=0) - math.log(n_samples))
    ratio = log_ratio.exp()
    clip_fraction = ((ratio < lo) | (ratio > hi)).float().mean()
    return ratio.clamp(lo, hi).reshape(-1, 1), clip_fraction


def forward_kl_log_prob(
    forward_kl_gradient: str,
    log_prob: th.Tensor,
    gaussian_actions: th.Tensor,
    actions: th.Tensor,
    mean: th.Tensor,
    std: th.Tensor,
) -> th.Tensor:
    """
    The ``log pi_phi(a_1|s)`` of Eq. (16)'s forward-KL term: its value is ``log_prob``; its gradient depends on
    the reading.

    - ``"score"`` (the paper): ``KL(pi_Q || pi) = E_{a ~ pi_Q}[-log pi_phi(a|s)] + const`` is estimated by
      importance sampling at a *fixed* sample, so only the density's parameters move:
      ``log pi_phi(sg(a_1)|s)``, the squashed Gaussian density of the detached sample under the current
      ``mean(s), std(s)``. Its gradient reaches ``mean`` and ``std`` only, never the action.
    - ``"pathwise"`` (ablation): ``log_prob`` itself, differentiated through the reparameterised action as well.
      For a Gaussian this only scales the entropy bonus, to ``alpha (1 - beta w)``.

    :param forward_kl_gradient: ``"score"`` or ``"pathwise"``
    :param log_prob: ``log pi(a_1|s)`` with the reparameterised action, shape ``(batch, 1)``
    :param gaussian_actions: ``u_1``, the pre-tanh sample of ``a_1``
    :param actions: ``a_1 = tanh(u_1)``
    :param mean: the Gaussian's mean at ``s``
    :param std: the Gaussian's standard deviation at ``s``
    """
    if forward_kl_gradient == "pathwise":
        return log_prob
    return squashed_log_prob(gaussian_actions.detach(), actions.detach(), mean, std).reshape(-1, 1)


def actor_loss(
    log_prob: th.Tensor,
    q_values: th.Tensor,
    ent_coef: th.Tensor,
    beta: float,
    ratio: th.Tensor | None,
    forward_kl_log_prob: th.Tensor | None,
) -> th.Tensor:
    """
    Eq. (15)/(16), multiplied through by ``alpha`` as SAC does:
    ``mean(alpha log pi(a_1|s) - Q(s, a_1) - beta alpha w log pi_phi(a_1|s))``.

    The first two terms are SAC's actor loss, differentiated through the reparameterised action ``a_1``.
    The last is the forward-KL term, with the ratio ``w`` held fixed; ``forward_kl_log_prob`` carries its
    gradient (see :func:`forward_kl_log_prob`). With ``beta = 0`` it is left out, so the loss is SAC's to the bit.

    :param log_prob: ``log pi(a_1|s)``, shape ``(batch, 1)``
    :param q_values: the critic's Q estimate at ``(s, a_1)``, shape ``(batch, 1)``: ``Qmin = min_j Q_j`` for twin
        critics (SAC, CrossQ), the mean over all quantiles for TQC's
    :param ent_coef: the temperature ``alpha``
    :param beta: the forward KL's weight
    :param ratio: ``w``, shape ``(batch, 1)`` (``None`` when ``beta = 0``)
    :param forward_kl_log_prob: the forward-KL term's ``log pi_phi(a_1|s)`` (``None`` when ``beta = 0``)
    """
    loss = ent_coef * log_prob - q_values
    if beta > 0:
        assert ratio is not None and forward_kl_log_prob is not None
        loss = loss - beta * ent_coef * ratio * forward_kl_log_prob
    return loss.mean()
