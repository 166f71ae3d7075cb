from typing import Any, TypeVar

import torch as th
from sb3_contrib import TQC
from sb3_contrib.common.utils import quantile_huber_loss
from sb3_contrib.tqc.policies import TQCPolicy
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, ReplayBufferSamples, Schedule

from sb3_meso.common.mixin import MeSOMixin
from sb3_meso.common.objective import truncated_quantile_target

SelfMeSOTQC = TypeVar("SelfMeSOTQC", bound="MeSOTQC")


class MeSOTQC(MeSOMixin, TQC):
    """
    MeSO on sb3-contrib's TQC (Truncated Quantile Critics): TQC with MeSO's two changes (``docs/algorithm.md``).

    1. The actor minimises the beta-symmetric KL of Eq. (15)/(16); its ``Q`` and the importance ratio's ``Q`` are
       TQC's actor estimate, the mean of all quantiles of all critics.
    2. The target atoms' entropy term uses ``alpha'`` instead of ``alpha`` (Eq. 17 on TQC's truncated mixture).

    Everything else is TQC's, and every TQC parameter keeps its meaning and default. With ``beta=0,
    alpha_prime_weight=1, alpha_prime_schedule="constant"`` MeSOTQC is TQC, bit for bit.

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, ...), TQC's policies
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for adam optimizer (a float or a schedule of the progress remaining)
    :param buffer_size: size of the replay buffer
    :param learning_starts: how many steps of the model to collect transitions for before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1)
    :param gamma: the discount factor
    :param train_freq: Update the model every ``train_freq`` steps, or a tuple like ``(5, "step")``
    :param gradient_steps: How many gradient updates after each rollout (``-1``: as many as env steps)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: Replay buffer class to use (for instance ``HerReplayBuffer``)
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation.
    :param optimize_memory_usage: Enable a memory efficient variant of the replay buffer
    :param n_steps: When n_step > 1, uses n-step return (with the NStepReplayBuffer) when updating the critic.
    :param ent_coef: Entropy regularization coefficient ``alpha`` ('auto', 'auto_0.1' or a fixed float)
    :param target_update_interval: update the target network every ``target_update_interval`` gradient steps.
    :param target_entropy: target entropy when learning ``ent_coef`` (``ent_coef = 'auto'``)
    :param top_quantiles_to_drop_per_net: Number of quantiles to drop per network (TQC's truncation)
    :param use_sde: Whether to use generalized State Dependent Exploration (gSDE)
    :param sde_sample_freq: Sample a new noise matrix every n steps when using gSDE (-1: once per rollout)
    :param use_sde_at_warmup: Whether to use gSDE instead of uniform sampling during the warm up phase
    :param beta: weight of the forward KL ``KL(pi_Q || pi)`` in the policy objective (Eq. 9), ``>= 0``; 0 gives TQC's
        actor loss. As in :class:`~sb3_meso.MeSO`.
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
    :param compile_update: run the critic and actor losses through ``torch.compile`` (``None``: on the CPU unless the
        environment variable ``SB3_MESO_COMPILE_UPDATE`` is ``0``, off on CUDA), as in :class:`~sb3_meso.MeSO`
    :param bf16_matmul: compute the matrix products of the gradient step in bf16 on CPUs with AMX or AVX-512-BF16
    :param stats_window_size: Window size for the rollout logging (episodes)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation (``n_quantiles``,
        ``n_critics``, ``net_arch``, ...)
    :param verbose: the verbosity level: 0 no output, 1 info, 2 debug
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy: TQCPolicy

    def __init__(
        self,
        policy: str | type[TQCPolicy],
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
        top_quantiles_to_drop_per_net: int = 2,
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
        compile_update: bool | None = None,
        bf16_matmul: bool = False,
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
        self._set_update_options(compile_update=compile_update, bf16_matmul=bf16_matmul)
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
            top_quantiles_to_drop_per_net=top_quantiles_to_drop_per_net,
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

    def _q_estimate(self, observations: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """TQC's actor estimate: the mean over every quantile of every critic (not only the kept ones), ``(batch, 1)``."""
        return self.critic(observations, actions).mean(dim=2).mean(dim=1, keepdim=True)

    def _critic_loss(
        self, replay_data: ReplayBufferSamples, next_noise: th.Tensor | None, alpha_prime: th.Tensor
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """TQC's quantile Huber loss against the truncated target atoms, with ``alpha'`` in them (Eq. 17)."""
        with th.no_grad():
            next_sample = self._sample_policy(replay_data.next_observations, next_noise)
            next_quantiles = self.critic_target(replay_data.next_observations, next_sample.actions)
            n_target_quantiles = self.critic.quantiles_total - self.top_quantiles_to_drop_per_net * self.critic.n_critics
            target_quantiles = truncated_quantile_target(
                replay_data.rewards,
                replay_data.dones,
                self._discounts(replay_data),
                next_quantiles,
                n_target_quantiles,
                next_sample.log_prob,
                alpha_prime,
            )
        current_quantiles = self.critic(replay_data.observations, replay_data.actions)
        # Not summed over the quantile dimension, as in TQC
        return quantile_huber_loss(current_quantiles, target_quantiles, sum_over_quantiles=False), {}

    def learn(
        self: SelfMeSOTQC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MeSOTQC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMeSOTQC:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
