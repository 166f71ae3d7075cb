from typing import Any, ClassVar, TypeVar

import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, ReplayBufferSamples, Schedule

from sb3_meso.common.mixin import MeSOMixin
from sb3_meso.common.objective import critic_loss, critic_target, min_over_critics
from sb3_meso.meso.policies import CnnPolicy, EnsembleContinuousCritic, MlpPolicy, MultiInputPolicy, SACPolicy

SelfMeSO = TypeVar("SelfMeSO", bound="MeSO")


def _q_values(critic: ContinuousCritic | EnsembleContinuousCritic, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
    """The critics' Q-values as one ``(batch, n_critics)`` tensor, for either critic layout."""
    if isinstance(critic, EnsembleContinuousCritic):
        return critic.q_values(obs, actions)
    return th.cat(critic(obs, actions), dim=1)


class MeSO(MeSOMixin, SAC):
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

    Paper: "MeSO: Max-Entropy Stable Optimization"; equation numbers in the code are the paper's.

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
    :param alpha_prime_horizon: the paper's ``T`` in ``1 - t/T``, in environment steps: the schedule's progress is
        ``max(0, 1 - num_timesteps / alpha_prime_horizon)`` whatever ``learn``'s budget and across several ``learn``
        calls (``reset_num_timesteps=False``). ``None`` (default): the progress of the current ``learn`` call, SB3's
        ``progress_remaining``. The paper's runs: ``1_000_000``. Must be None or an int >= 1.
    :param ratio_clip: ``(lo, hi)`` bounds of the importance ratio ``pi_Q(a|s) / pi(a|s)``,
        with ``0 < lo <= 1 <= hi``. Paper: ``(0.8, 1.2)``.
    :param n_ratio_samples: number ``K`` of actions per state used for the self-normalised estimate of
        ``log Z(s)`` in the ratio (the actor's reparameterised action plus ``K - 1`` further draws from the
        same distribution). With ``K = 1`` the ratio is always 1 (a warning says so). Must be an int >= 1.
    :param forward_kl_gradient: how the forward-KL term of Eq. (16) is differentiated: ``"score"`` (the paper,
        default) takes the gradient of ``log pi_phi(a|s)`` at the fixed sampled action, through the Gaussian's
        mean and std only; ``"pathwise"`` (an ablation, not the paper's objective) differentiates it through the
        reparameterised action as well, as SAC differentiates its own ``log pi`` term. For a Gaussian policy that
        only scales the entropy bonus down to ``alpha (1 - beta w)``: MeSO then behaves as SAC with a smaller
        entropy weight. Both give the same loss value. See ``docs/algorithm.md``.
    :param compile_update: run the critic and actor losses through ``torch.compile`` (forward and backward
        passes; the optimizer steps and random draws stay eager, so the numbers are the eager step's within
        float32 rounding). ``None`` (default) means ``True`` on the CPU unless the environment variable
        ``SB3_MESO_COMPILE_UPDATE`` is ``0``, and ``False`` on CUDA, where the compiled step (with CUDA graphs)
        has not been measured yet: ``True`` there is an opt-in that warns so. Compilation happens once, at the
        first ``train()`` call; if it fails, one warning names the reason and the eager step runs.
        ``uses_compiled_update`` says which runs.
    :param bf16_matmul: compute the networks' matrix products in bf16 in the gradient step (weights, optimizer
        state, activations and losses stay float32; oneDNN rounds the products' inputs to bf16 and accumulates in
        float32), which CPUs with AMX or AVX-512-BF16 run several times faster. Opt-in: see ``docs/performance.md``
        for its speed and what is known of its effect on learning. CPU only.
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
        # Validated before SAC's constructor so that a bad value fails before any environment is built.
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
        """``Qmin(s, a) = min_j Q_j(s, a)`` over the twin critics, as SAC's actor loss reads it."""
        return min_over_critics(_q_values(self.critic, observations, actions))

    def _critic_loss(
        self, replay_data: ReplayBufferSamples, next_noise: th.Tensor | None, alpha_prime: th.Tensor
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """The critic loss, Eq. (17)-(18), and nothing to log besides it."""
        with th.no_grad():
            next_sample = self._sample_policy(replay_data.next_observations, next_noise)
            next_q_values = _q_values(self.critic_target, replay_data.next_observations, next_sample.actions)
            target_q_values = critic_target(
                replay_data.rewards,
                replay_data.dones,
                self._discounts(replay_data),
                next_q_values,
                next_sample.log_prob,
                alpha_prime,
            )
        current_q_values = self.critic(replay_data.observations, replay_data.actions)
        return critic_loss(current_q_values, target_q_values), {}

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
