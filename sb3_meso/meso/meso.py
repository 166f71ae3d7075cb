import math
import warnings
from collections import defaultdict
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import polyak_update
from torch.distributions import Normal
from torch.nn import functional as F

from sb3_meso.meso.fused import FusedMlpUpdate, fused_update_unsupported
from sb3_meso.meso.policies import (
    CnnPolicy,
    EnsembleContinuousCritic,
    MlpPolicy,
    MultiInputPolicy,
    SACPolicy,
    squashed_log_prob,
)

SelfMeSO = TypeVar("SelfMeSO", bound="MeSO")

ALPHA_PRIME_SCHEDULES = ("linear", "constant")


def _check_non_negative(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"`{name}` must be a finite float >= 0, got {value!r}")
    return float(value)


def _check_ratio_clip(ratio_clip: Any) -> tuple[float, float]:
    message = f"`ratio_clip` must be a pair (lo, hi) of floats with 0 < lo <= 1 <= hi, got {ratio_clip!r}"
    try:
        lo, hi = (float(bound) for bound in ratio_clip)
    except (TypeError, ValueError):
        raise ValueError(message) from None
    if not (0.0 < lo <= 1.0 <= hi < math.inf):
        raise ValueError(message)
    return lo, hi


def _check_n_ratio_samples(n_ratio_samples: Any, beta: float) -> int:
    if isinstance(n_ratio_samples, bool) or not isinstance(n_ratio_samples, (int, np.integer)) or n_ratio_samples < 1:
        raise ValueError(f"`n_ratio_samples` must be an int >= 1, got {n_ratio_samples!r}")
    # With beta = 0 the ratio does not enter the loss, so there is nothing to warn about.
    if n_ratio_samples == 1 and beta > 0:
        warnings.warn(
            "MeSO: n_ratio_samples=1 cannot estimate log Z(s), so the importance ratio pi_Q/pi is always 1 "
            "and the actor loss reduces to SAC's with alpha scaled by (1 - beta). Use n_ratio_samples >= 2 "
            "for the paper's objective.",
            UserWarning,
            stacklevel=3,
        )
    return int(n_ratio_samples)


def _check_alpha_prime_schedule(schedule: Any) -> str | Schedule:
    if callable(schedule) or schedule in ALPHA_PRIME_SCHEDULES:
        return schedule
    raise ValueError(
        f"`alpha_prime_schedule` must be one of {ALPHA_PRIME_SCHEDULES} or a callable progress_remaining -> multiplier, "
        f"got {schedule!r}"
    )


def _repeat_obs(obs: PyTorchObs, n_repeats: int) -> PyTorchObs:
    """Stack ``n_repeats`` copies of a batch of observations along the batch dimension (Dict observations too)."""
    if isinstance(obs, dict):
        return {key: _repeat_obs(value, n_repeats) for key, value in obs.items()}  # type: ignore[misc]
    return obs.repeat(n_repeats, *([1] * (obs.ndim - 1)))


def _q_values(critic: ContinuousCritic | EnsembleContinuousCritic, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
    """The critics' Q-values as one ``(batch, n_critics)`` tensor, for either critic layout."""
    if isinstance(critic, EnsembleContinuousCritic):
        return critic.q_values(obs, actions)
    return th.cat(critic(obs, actions), dim=1)


class MeSO(SAC):
    """
    Max-entropy Stable Optimization (MeSO).

    SAC with two changes (see ``docs/algorithm.md``):

    1. the policy minimises the beta-symmetric KL divergence ``KL(pi || pi_Q) + beta * KL(pi_Q || pi)``
       (Eq. 15/16), whose forward-KL term enters the gradient through the clipped importance ratio
       ``w = pi_Q(a|s) / pi(a|s)``;
    2. the critic target uses its own, annealed entropy coefficient ``alpha' = alpha * w0 * schedule(p)``
       instead of ``alpha`` (Eq. 17, Appendix C).

    Everything else (twin critics, target networks, automatic temperature tuning, replay buffers, gSDE,
    n-step returns, HER) is SB3's ``SAC``; with ``beta=0, alpha_prime_weight=1, alpha_prime_schedule="constant"``
    MeSO is SB3's SAC, bit for bit.

    Paper: "MeSO: Max-Entropy Stable Optimization" (``shared/seed/meso-paper.txt``)

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, ...)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for adam optimizer,
        the same learning rate will be used for all networks (Q-Values, Actor and Value function)
        it can be a function of the current progress remaining (from 1 to 0)
    :param buffer_size: size of the replay buffer
    :param learning_starts: how many steps of the model to collect transitions for before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1)
    :param gamma: the discount factor
    :param train_freq: Update the model every ``train_freq`` steps. Alternatively pass a tuple of frequency and unit
        like ``(5, "step")`` or ``(2, "episode")``.
    :param gradient_steps: How many gradient steps to do after each rollout (see ``train_freq``)
        Set to ``-1`` means to do as many gradient steps as steps done in the environment
        during the rollout.
    :param action_noise: the action noise type (None by default), this can help
        for hard exploration problem. Cf common.noise for the different action noise type.
    :param replay_buffer_class: Replay buffer class to use (for instance ``HerReplayBuffer``).
        If ``None``, it will be automatically selected.
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation.
    :param optimize_memory_usage: Enable a memory efficient variant of the replay buffer
        at a cost of more complexity.
    :param n_steps: When n_step > 1, uses n-step return (with the NStepReplayBuffer) when updating the Q-value network.
    :param ent_coef: Entropy regularization coefficient ``alpha``, learned as in SAC when 'auto'
        ('auto_0.1' for using 0.1 as initial value), or a fixed float.
    :param target_update_interval: update the target network every ``target_network_update_freq``
        gradient steps.
    :param target_entropy: target entropy when learning ``ent_coef`` (``ent_coef = 'auto'``)
    :param use_sde: Whether to use generalized State Dependent Exploration (gSDE)
        instead of action noise exploration (default: False)
    :param sde_sample_freq: Sample a new noise matrix every n steps when using gSDE
        Default: -1 (only sample at the beginning of the rollout)
    :param use_sde_at_warmup: Whether to use gSDE instead of uniform sampling
        during the warm up phase (before learning starts)
    :param beta: weight of the forward KL divergence ``KL(pi_Q || pi)`` in the policy objective (Eq. 9);
        ``0`` gives SAC's policy loss. Paper default (Table III): 0.7. Must be >= 0.
    :param alpha_prime_weight: initial weight ``w`` of the critic-target entropy coefficient,
        ``alpha' = alpha * alpha_prime_weight * schedule(progress_remaining)`` (Table IV). Must be >= 0.
    :param alpha_prime_schedule: the annealing factor of ``alpha'``: ``"linear"`` (``progress_remaining``,
        i.e. the paper's ``1 - t/T``), ``"constant"`` (1), or a callable ``progress_remaining -> multiplier``
        (an SB3 ``Schedule``).
    :param ratio_clip: ``(lo, hi)`` bounds of the importance ratio ``pi_Q(a|s) / pi(a|s)``,
        with ``0 < lo <= 1 <= hi``. Paper: ``(0.8, 1.2)``.
    :param n_ratio_samples: number ``K`` of actions per state used for the self-normalised estimate of
        ``log Z(s)`` in the ratio (the actor's reparameterised action plus ``K - 1`` further draws from the
        same distribution). With ``K = 1`` the ratio is always 1 (a warning says so). Must be an int >= 1.
    :param fused_update: compute the gradient step's gradients in closed form, into buffers reused from step
        to step, instead of with autograd (``sb3_meso/meso/fused.py``; the same update up to float32 rounding,
        and faster). It applies where the policy allows it, i.e. ``MlpPolicy`` with ReLU layers, the ensemble
        critic and no gSDE; elsewhere, and with ``fused_update=False``, the autograd step runs.
        ``uses_fused_update`` says which one runs.
    :param stats_window_size: Window size for the rollout logging, specifying the number of episodes to average
        the reported success rate, mean episode length, and mean reward over
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: Verbosity level: 0 for no output, 1 for info messages (such as device or wrappers used), 2 for
        debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: SACPolicy

    def __init__(
        self,
        policy: str | type[SACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        beta: float = 0.7,
        alpha_prime_weight: float = 1.0,
        alpha_prime_schedule: str | Schedule = "linear",
        ratio_clip: tuple[float, float] = (0.8, 1.2),
        n_ratio_samples: int = 2,
        fused_update: bool = True,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        # Validated before SAC's constructor so that a bad value fails before any environment is built.
        self.beta = _check_non_negative("beta", beta)
        self.alpha_prime_weight = _check_non_negative("alpha_prime_weight", alpha_prime_weight)
        self.alpha_prime_schedule = _check_alpha_prime_schedule(alpha_prime_schedule)
        self.ratio_clip = _check_ratio_clip(ratio_clip)
        self.n_ratio_samples = _check_n_ratio_samples(n_ratio_samples, self.beta)
        if not isinstance(fused_update, bool):
            raise ValueError(f"`fused_update` must be a bool, got {fused_update!r}")
        self.fused_update = fused_update
        self._fused_update: FusedMlpUpdate | None = None
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )

    def _setup_model(self) -> None:
        super()._setup_model()
        # ``load`` restores attributes from JSON, where the ``ratio_clip`` tuple became a list.
        self.ratio_clip = _check_ratio_clip(self.ratio_clip)
        self._fused_update = None
        if self.fused_update:
            unsupported = fused_update_unsupported(self)
            if unsupported is None:
                self._fused_update = FusedMlpUpdate()
            elif self.verbose >= 1:
                print(f"MeSO: the fused update does not support {unsupported}; the autograd step runs instead")

    @property
    def uses_fused_update(self) -> bool:
        """Whether ``train`` runs the closed-form gradient step (see ``fused_update``)."""
        return self._fused_update is not None

    def _excluded_save_params(self) -> list[str]:
        # The fused update only holds scratch buffers; it is rebuilt by ``_setup_model`` on load.
        return [*super()._excluded_save_params(), "_fused_update"]

    def alpha_prime_factor(self, progress_remaining: float | None = None) -> float:
        """
        ``alpha' / alpha = alpha_prime_weight * schedule(progress_remaining)`` (Appendix C, Table III).

        :param progress_remaining: 1 at the start of ``learn``, 0 at its end
            (default: the model's current progress).
        :return: the factor that multiplies ``alpha`` in the critic target
        """
        if progress_remaining is None:
            progress_remaining = self._current_progress_remaining
        if self.alpha_prime_schedule == "linear":
            multiplier = progress_remaining
        elif self.alpha_prime_schedule == "constant":
            multiplier = 1.0
        else:
            multiplier = float(self.alpha_prime_schedule(progress_remaining))  # type: ignore[operator]
        return self.alpha_prime_weight * multiplier

    def _importance_ratio(
        self, log_prob_pi: th.Tensor, q_values: th.Tensor, ent_coef: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Clipped, self-normalised importance ratio ``w = pi_Q(a_1|s) / pi(a_1|s)`` (Eq. 15, Remark 2).

        :param log_prob_pi: ``log pi(a_k|s)`` for the ``K`` actions, shape ``(K, batch)``
        :param q_values: ``Qmin(s, a_k)`` for the ``K`` actions, shape ``(K, batch)``
        :param ent_coef: the current temperature ``alpha``
        :return: ``w`` (detached, shape ``(batch, 1)``) and the fraction of states whose ratio was clipped
        """
        lo, hi = self.ratio_clip
        # l_k = log pi_Q(a_k|s) + log Z(s) - log pi(a_k|s); log Z cancels in the self-normalisation below.
        log_weights = q_values / ent_coef - log_prob_pi
        log_ratio = log_weights[0] - (th.logsumexp(log_weights, dim=0) - math.log(self.n_ratio_samples))
        ratio = log_ratio.exp()
        clip_fraction = ((ratio < lo) | (ratio > hi)).float().mean()
        return ratio.clamp(lo, hi).reshape(-1, 1), clip_fraction

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        # Progress only moves between calls to train(), so alpha'/alpha is fixed within one call.
        alpha_prime_factor = self.alpha_prime_factor()
        n_ratio_samples = self.n_ratio_samples if self.beta > 0 else 1
        actor_params = list(self.actor.parameters())
        # Logged values stay tensors until the end of the call: one host sync per train(), not per step.
        stats: defaultdict[str, list[th.Tensor]] = defaultdict(list)

        for gradient_step in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            # For n-step replay, discount factor is gamma**n_steps (when no early termination)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
            if self._fused_update is not None:
                self._fused_update.gradient_step(self, replay_data, discounts, alpha_prime_factor, n_ratio_samples, stats)
            else:
                self._gradient_step(replay_data, discounts, alpha_prime_factor, n_ratio_samples, actor_params, stats)

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                # Copy running stats, see SB3 GH issue #996
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self._record_stats(stats)

    def _gradient_step(
        self,
        replay_data: ReplayBufferSamples,
        discounts: th.Tensor | float,
        alpha_prime_factor: float,
        n_ratio_samples: int,
        actor_params: list[th.nn.Parameter],
        stats: dict[str, list[th.Tensor]],
    ) -> None:
        """
        One gradient step of the temperature, the critics and the actor, with autograd (every policy).

        :param replay_data: the sampled minibatch
        :param discounts: ``gamma`` (or ``gamma ** n`` per sample for n-step replay)
        :param alpha_prime_factor: ``alpha' / alpha`` for this ``train()`` call
        :param n_ratio_samples: ``K`` (1 when ``beta = 0``: the ratio is not used)
        :param actor_params: the actor's parameters, the only ones the actor loss updates
        :param stats: logged values, appended as tensors
        """
        # `log_std` may have changed between two gradient steps
        if self.use_sde:
            self.actor.reset_noise()

        # a_1 ~ pi(.|s), reparameterised
        actions_pi, log_prob = self.actor.action_log_prob(replay_data.observations)
        log_prob = log_prob.reshape(-1, 1)
        # Keep pi(.|s): the next-state call below replaces the actor's distribution.
        gaussian_pi = self.actor.action_dist.distribution
        stats["policy_std"].append(gaussian_pi.stddev.detach().mean())

        # Temperature alpha: unchanged from SAC
        ent_coef_loss = None
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            ent_coef = th.exp(self.log_ent_coef.detach())
            assert isinstance(self.target_entropy, float)
            ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
            stats["ent_coef_loss"].append(ent_coef_loss.detach())
        else:
            ent_coef = self.ent_coef_tensor
        stats["ent_coef"].append(ent_coef)

        if ent_coef_loss is not None and self.ent_coef_optimizer is not None:
            self.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()

        alpha_prime = ent_coef * alpha_prime_factor
        stats["alpha_prime"].append(alpha_prime)

        with th.no_grad():
            next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)
            next_q_values = _q_values(self.critic_target, replay_data.next_observations, next_actions)
            next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
            # Eq. (17): the entropy term of the target uses alpha', not alpha
            next_q_values = next_q_values - alpha_prime * next_log_prob.reshape(-1, 1)
            target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values

        # Eq. (18), summed over the critics
        current_q_values = self.critic(replay_data.observations, replay_data.actions)
        critic_loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
        assert isinstance(critic_loss, th.Tensor)
        stats["critic_loss"].append(critic_loss.detach())

        self.critic.optimizer.zero_grad()
        critic_loss.backward()
        self.critic.optimizer.step()

        # Eq. (15)/(16), multiplied through by alpha: alpha * log pi - beta * alpha * w * log pi - Qmin
        if n_ratio_samples > 1:
            min_qf_pi, ratio, clip_fraction = self._actor_q_and_ratio(
                replay_data.observations, actions_pi, log_prob, gaussian_pi, ent_coef
            )
        else:
            q_values_pi = _q_values(self.critic, replay_data.observations, actions_pi)
            min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
            ratio, clip_fraction = None, None
        stats["q_mean"].append(min_qf_pi.detach().mean())
        log_prob_weight = self._log_prob_weight(ent_coef, ratio, clip_fraction, stats)
        actor_loss = (log_prob_weight * log_prob - min_qf_pi).mean()
        stats["actor_loss"].append(actor_loss.detach())

        self.actor.optimizer.zero_grad()
        # The critic is frozen in this pass (spec section 2): only the actor's gradients are computed.
        actor_loss.backward(inputs=actor_params)
        self.actor.optimizer.step()

    def _log_prob_weight(
        self,
        ent_coef: th.Tensor,
        ratio: th.Tensor | None,
        clip_fraction: th.Tensor | None,
        stats: dict[str, list[th.Tensor]],
    ) -> th.Tensor:
        """
        ``alpha * (1 - beta * w)``, the weight of ``log pi(a_1|s)`` in the actor loss (Eq. 16 multiplied by
        ``alpha``), and the ratio's logged values.

        :param ent_coef: the temperature ``alpha``
        :param ratio: the clipped ratio ``w``, shape ``(batch, 1)``, or ``None`` for ``K = 1``, where it is exactly 1
        :param clip_fraction: the fraction of clipped ratios (``None`` with ``ratio``)
        :param stats: logged values, appended as tensors
        """
        if self.beta == 0:
            return ent_coef
        if ratio is None or clip_fraction is None:
            ratio, clip_fraction = th.ones((), device=ent_coef.device), th.zeros((), device=ent_coef.device)
        stats["ratio_mean"].append(ratio.mean())
        stats["ratio_clip_fraction"].append(clip_fraction)
        return ent_coef * (1 - self.beta * ratio)

    def _actor_q_and_ratio(
        self,
        observations: PyTorchObs,
        actions_pi: th.Tensor,
        log_prob: th.Tensor,
        gaussian_pi: Normal,
        ent_coef: th.Tensor,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        ``Qmin(s, a_1)`` (with gradient through ``a_1``) and the ratio ``w`` with its clip fraction, from
        ``a_1`` and ``K - 1`` further draws ``a_2..a_K`` from the same ``pi(.|s)`` (no second actor pass).

        The ``K - 1`` extra actions go through the critic in one batched call without autograd: evaluating
        them in the same call as ``a_1`` would carry them through the backward pass too (measured slower).
        """
        n_extra = self.n_ratio_samples - 1
        batch_size, action_dim = actions_pi.shape
        min_q_pi = _q_values(self.critic, observations, actions_pi).min(dim=1, keepdim=True).values
        with th.no_grad():
            gaussian_extra = gaussian_pi.sample((n_extra,))
            log_prob_extra = squashed_log_prob(gaussian_pi, gaussian_extra)
            actions_extra = th.tanh(gaussian_extra).reshape(-1, action_dim)
            q_extra = _q_values(self.critic, _repeat_obs(observations, n_extra), actions_extra).min(dim=1).values
            min_q = th.cat([min_q_pi.reshape(1, -1), q_extra.reshape(n_extra, batch_size)], dim=0)
            log_prob_all = th.cat([log_prob.reshape(1, -1), log_prob_extra], dim=0)
            ratio, clip_fraction = self._importance_ratio(log_prob_all, min_q, ent_coef)
        return min_q_pi, ratio, clip_fraction

    def _record_stats(self, stats: dict[str, list[th.Tensor]]) -> None:
        means = th.stack([th.stack(values).float().mean() for values in stats.values()]).tolist()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, value in zip(stats, means, strict=True):
            self.logger.record(f"train/{key}", value)

    def learn(
        self: SelfMeSO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MeSO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMeSO:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
