from typing import Any, TypeVar

import torch as th
from sb3_contrib import CrossQ
from sb3_contrib.crossq.policies import CrossQPolicy
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, ReplayBufferSamples, Schedule

from sb3_meso.common.mixin import MeSOMixin
from sb3_meso.common.objective import critic_loss, critic_target, min_over_critics

SelfMeSOCrossQ = TypeVar("SelfMeSOCrossQ", bound="MeSOCrossQ")


class MeSOCrossQ(MeSOMixin, CrossQ):
    """
    MeSO on sb3-contrib's CrossQ (no target networks, batch renormalisation): CrossQ with MeSO's two changes
    (``docs/algorithm.md``).

    1. The actor minimises the beta-symmetric KL of Eq. (15)/(16), with ``Qmin = min_j Q_j`` of the critics in
       evaluation mode (as CrossQ's actor loss reads them) in both the loss and the importance ratio.
    2. The critic target's entropy term uses ``alpha'`` instead of ``alpha`` (Eq. 17), in CrossQ's joint forward
       pass over ``(s, a)`` and ``(s', a')``.

    Everything else is CrossQ's: the joint pass with its batch statistics, the batch-norm modes, ``policy_delay``
    (the actor and the temperature step every ``policy_delay`` gradient steps). With ``beta=0,
    alpha_prime_weight=1, alpha_prime_schedule="constant"`` MeSOCrossQ is CrossQ, bit for bit. Its update runs
    eagerly (no ``compile_update``): the batch-norm mode switches inside the losses are module state that a
    compiled graph would have to guard on.

    :param policy: The policy model to use (MlpPolicy), CrossQ's policy
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for adam optimizer (a float or a schedule of the progress remaining)
    :param buffer_size: size of the replay buffer
    :param learning_starts: how many steps of the model to collect transitions for before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param gamma: the discount factor
    :param train_freq: Update the model every ``train_freq`` steps, or a tuple like ``(5, "step")``
    :param gradient_steps: How many gradient updates after each rollout (``-1``: as many as env steps)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: Replay buffer class to use (for instance ``HerReplayBuffer``)
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation.
    :param optimize_memory_usage: Enable a memory efficient variant of the replay buffer
    :param n_steps: When n_step > 1, uses n-step return (with the NStepReplayBuffer) when updating the critic.
    :param ent_coef: Entropy regularization coefficient ``alpha`` ('auto', 'auto_0.1' or a fixed float)
    :param target_entropy: target entropy when learning ``ent_coef`` (``ent_coef = 'auto'``)
    :param policy_delay: Policy and entropy coefficient updates happen every ``policy_delay`` gradient steps
    :param use_sde: Whether to use generalized State Dependent Exploration (gSDE)
    :param sde_sample_freq: Sample a new noise matrix every n steps when using gSDE (-1: once per rollout)
    :param use_sde_at_warmup: Whether to use gSDE instead of uniform sampling during the warm up phase
    :param beta: weight of the forward KL ``KL(pi_Q || pi)`` in the policy objective (Eq. 9), ``>= 0``; 0 gives
        CrossQ's actor loss. As in :class:`~sb3_meso.MeSO`.
    :param alpha_prime_weight: initial weight ``w`` of ``alpha' = alpha * w * schedule(p)`` (Table IV), ``>= 0``
    :param alpha_prime_schedule: ``"linear"`` (the paper's ``1 - t/T``), ``"constant"`` or a callable
        ``progress_remaining -> multiplier``
    :param alpha_prime_horizon: the paper's ``T`` in ``1 - t/T``, in environment steps: the schedule's progress is
        ``max(0, 1 - num_timesteps / alpha_prime_horizon)`` whatever ``learn``'s budget and across several ``learn``
        calls (``reset_num_timesteps=False``). ``None`` (default): the progress of the current ``learn`` call, SB3's
        ``progress_remaining``. The paper's runs: ``1_000_000``. Must be None or an int >= 1.
    :param ratio_clip: ``(lo, hi)`` bounds of the importance ratio, ``0 < lo <= 1 <= hi``
    :param n_ratio_samples: number ``K >= 1`` of actions per state in the ratio's ``log Z(s)`` estimate
    :param forward_kl_gradient: ``"score"`` (the paper's Eq. 16, default) or ``"pathwise"`` (ablation)
    :param stats_window_size: Window size for the rollout logging (episodes)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation (``net_arch``,
        ``batch_norm_momentum``, ...)
    :param verbose: the verbosity level: 0 no output, 1 info, 2 debug
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy: CrossQPolicy
    # CrossQ samples the next-state action before the actor's action
    _policy_draw_order = ("next_state", "actor")

    def __init__(
        self,
        policy: str | type[CrossQPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_entropy: str | float = "auto",
        policy_delay: int = 3,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        beta: float = 0.7,
        alpha_prime_weight: float = 1.0,
        alpha_prime_schedule: str | Schedule = "linear",
        alpha_prime_horizon: int | None = None,
        ratio_clip: tuple[float, float] = (0.8, 1.2),
        n_ratio_samples: int = 2,
        forward_kl_gradient: str = "score",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        self._set_meso_parameters(
            beta=beta,
            alpha_prime_weight=alpha_prime_weight,
            alpha_prime_schedule=alpha_prime_schedule,
            alpha_prime_horizon=alpha_prime_horizon,
            ratio_clip=ratio_clip,
            n_ratio_samples=n_ratio_samples,
            forward_kl_gradient=forward_kl_gradient,
        )
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_entropy=target_entropy,
            policy_delay=policy_delay,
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

    def _updates_actor(self, gradient_step: int) -> bool:
        # CrossQ counts its updates from 1 and steps the actor when the count is a multiple of policy_delay
        return (self._n_updates + gradient_step + 1) % self.policy_delay == 0

    def _update_target_networks(self, gradient_step: int) -> None:
        """CrossQ has no target networks."""

    def _q_estimate(self, observations: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """``Qmin(s, a) = min_j Q_j(s, a)`` (read in the actor loss, with the critics' batch norm in evaluation mode)."""
        return min_over_critics(th.cat(self.critic(observations, actions), dim=1))

    def _critic_loss(
        self, replay_data: ReplayBufferSamples, next_noise: th.Tensor | None, alpha_prime: th.Tensor
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        CrossQ's critic loss, with ``alpha'`` in the target (Eq. 17): one forward pass over ``(s, a)`` and
        ``(s', a')`` together, in batch-norm training mode, so that both halves share the batch statistics.
        """
        with th.no_grad():
            self.actor.set_bn_training_mode(False)
            next_sample = self._sample_policy(replay_data.next_observations, next_noise)
        all_observations = th.cat([replay_data.observations, replay_data.next_observations], dim=0)
        all_actions = th.cat([replay_data.actions, next_sample.actions], dim=0)
        self.critic.set_bn_training_mode(True)
        all_q_values = th.cat(self.critic(all_observations, all_actions), dim=1)
        self.critic.set_bn_training_mode(False)
        current_q_values, next_q_values = th.split(all_q_values, replay_data.actions.shape[0], dim=0)
        with th.no_grad():
            target_q_values = critic_target(
                replay_data.rewards,
                replay_data.dones,
                self._discounts(replay_data),
                next_q_values.detach(),
                next_sample.log_prob,
                alpha_prime,
            )
        # (batch, n_critics) -> one (batch, 1) column per critic
        return critic_loss(current_q_values.T[..., None], target_q_values), {}

    def _actor_loss(
        self, observations: PyTorchObs, noise: th.Tensor | None, extra_noise: th.Tensor, ent_coef: th.Tensor
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        MeSO's actor loss, as CrossQ reads it: the critics' batch norm in evaluation mode, the actor's in training mode
        for its one forward pass.
        """
        self.critic.set_bn_training_mode(False)
        self.actor.set_bn_training_mode(True)
        try:
            return super()._actor_loss(observations, noise, extra_noise, ent_coef)
        finally:
            self.actor.set_bn_training_mode(False)

    def learn(
        self: SelfMeSOCrossQ,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MeSOCrossQ",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMeSOCrossQ:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
