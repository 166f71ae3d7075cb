import contextlib
import io
import json
import math
import os
import pathlib
import warnings
import zipfile
from collections import defaultdict
from collections.abc import Iterable, Iterator
from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.distributions import TanhBijector
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_meso.meso.compilation import compile_loss
from sb3_meso.meso.objective import (
    FORWARD_KL_GRADIENTS,
    actor_loss,
    critic_loss,
    critic_target,
    forward_kl_log_prob,
    importance_ratio,
    squashed_log_prob,
    temperature_loss,
)
from sb3_meso.meso.policies import CnnPolicy, EnsembleContinuousCritic, MlpPolicy, MultiInputPolicy, SACPolicy

SelfMeSO = TypeVar("SelfMeSO", bound="MeSO")

ALPHA_PRIME_SCHEDULES = ("linear", "constant")

# Set to 0 to make ``compile_update=None`` (the default) mean eager in every process, e.g. a test suite's workers.
COMPILE_UPDATE_ENV = "SB3_MESO_COMPILE_UPDATE"


class PolicyNoise(NamedTuple):
    """The standard-normal draws of one gradient step (``None`` under gSDE, whose noise is the actor's)."""

    first: th.Tensor | None
    next_state: th.Tensor | None
    extra: th.Tensor


class PolicySample(NamedTuple):
    """An action of the squashed Gaussian policy, ``a = tanh(u)``, with its log-prob and the Gaussian's parameters."""

    actions: th.Tensor
    log_prob: th.Tensor
    gaussian_actions: th.Tensor
    mean: th.Tensor
    std: th.Tensor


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


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"`{name}` must be one of {choices}, got {value!r}")
    return value


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"`{name}` must be a bool, got {value!r}")
    return value


def _check_optional_bool(name: str, value: Any) -> bool | None:
    if value is not None and not isinstance(value, bool):
        raise ValueError(f"`{name}` must be a bool or None, got {value!r}")
    return value


@contextlib.contextmanager
def _bf16_float32_matmuls() -> Iterator[None]:
    """float32 matrix products computed by oneDNN in bf16 (fp32 inputs, outputs and accumulation), then restored."""
    previous = th.backends.mkldnn.matmul.fp32_precision
    th.backends.mkldnn.matmul.fp32_precision = "bf16"
    try:
        yield
    finally:
        th.backends.mkldnn.matmul.fp32_precision = previous


def _polyak_update(params: Iterable[th.Tensor], target_params: Iterable[th.Tensor], tau: float) -> None:
    """
    SB3's ``polyak_update``, ``target = target * (1 - tau) + tau * param``, with the same two float operations
    per element (so the same numbers, bit for bit), as two multi-tensor kernels instead of two per tensor.
    """
    with th.no_grad():
        targets = [target.data for target in target_params]
        sources = [param.data for param in params]
        if len(targets) != len(sources):
            raise ValueError(f"polyak update of {len(targets)} target tensors from {len(sources)} tensors")
        th._foreach_mul_(targets, 1 - tau)
        th._foreach_add_(targets, sources, alpha=tau)


def _saved_attributes(path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """A model zip's ``data`` entry as raw JSON (nothing is deserialised); a file object is rewound."""
    if isinstance(path, io.BufferedIOBase):
        position = path.tell()
        try:
            with zipfile.ZipFile(path) as archive:
                return json.loads(archive.read("data"))
        finally:
            path.seek(position)
    path = pathlib.Path(path)
    if not path.exists() and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


def _schedule_multiplier(schedule: Schedule, progress_remaining: float) -> float:
    """A callable ``alpha_prime_schedule``'s value, which must be a finite number >= 0 (``alpha'`` is an entropy weight)."""
    try:
        value = float(schedule(progress_remaining))
    except Exception as error:
        raise ValueError(
            f"`alpha_prime_schedule` raised {type(error).__name__}: {error} at progress_remaining={progress_remaining}"
        ) from error
    if not math.isfinite(value) or value < 0:
        raise ValueError(
            f"`alpha_prime_schedule` returned {value!r} at progress_remaining={progress_remaining}; "
            "it must return a finite number >= 0"
        )
    return value


def _check_alpha_prime_schedule(schedule: Any) -> str | Schedule:
    if isinstance(schedule, str) and schedule in ALPHA_PRIME_SCHEDULES:
        return schedule
    if callable(schedule):
        # Probed now, so that a broken schedule fails before any environment step is spent
        for progress_remaining in (1.0, 0.5, 0.0):
            _schedule_multiplier(schedule, progress_remaining)
        return schedule
    raise ValueError(
        f"`alpha_prime_schedule` must be one of {ALPHA_PRIME_SCHEDULES} or a callable progress_remaining -> multiplier, "
        f"got {schedule!r}"
    )


# MeSO's own constructor arguments and their checks (all run before SAC's constructor)
_PARAMETER_CHECKS: dict[str, Any] = {
    "beta": lambda value: _check_non_negative("beta", value),
    "alpha_prime_weight": lambda value: _check_non_negative("alpha_prime_weight", value),
    "alpha_prime_schedule": _check_alpha_prime_schedule,
    "ratio_clip": _check_ratio_clip,
    "n_ratio_samples": lambda value: _check_n_ratio_samples(value, beta=0.0),
    "forward_kl_gradient": lambda value: _check_choice("forward_kl_gradient", value, FORWARD_KL_GRADIENTS),
    "compile_update": lambda value: _check_optional_bool("compile_update", value),
    "bf16_matmul": lambda value: _check_bool("bf16_matmul", value),
}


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
    :param ratio_clip: ``(lo, hi)`` bounds of the importance ratio ``pi_Q(a|s) / pi(a|s)``,
        with ``0 < lo <= 1 <= hi``. Paper: ``(0.8, 1.2)``.
    :param n_ratio_samples: number ``K`` of actions per state used for the self-normalised estimate of
        ``log Z(s)`` in the ratio (the actor's reparameterised action plus ``K - 1`` further draws from the
        same distribution). With ``K = 1`` the ratio is always 1 (a warning says so). Must be an int >= 1.
    :param forward_kl_gradient: how the forward-KL term of Eq. (16) is differentiated: ``"score"`` (the paper,
        default) takes the gradient of ``log pi_phi(a|s)`` at the fixed sampled action, through the Gaussian's
        mean and std only; ``"pathwise"`` (an ablation, this project's first reading) differentiates it through
        the reparameterised action too, which only scales the entropy bonus to ``alpha (1 - beta w)``.
        Both give the same loss value. See ``docs/algorithm.md``.
    :param compile_update: run the critic and actor losses through ``torch.compile`` (forward and backward
        passes; the optimizer steps and random draws stay eager, so the numbers are the eager step's within
        float32 rounding). ``None`` (default) means ``True`` unless the environment variable
        ``SB3_MESO_COMPILE_UPDATE`` is ``0``. Compilation happens once, at the first ``train()`` call; if it
        fails, one warning names the reason and the eager step runs. ``uses_compiled_update`` says which runs.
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
        self.beta = _check_non_negative("beta", beta)
        self.alpha_prime_weight = _check_non_negative("alpha_prime_weight", alpha_prime_weight)
        self.alpha_prime_schedule = _check_alpha_prime_schedule(alpha_prime_schedule)
        self.ratio_clip = _check_ratio_clip(ratio_clip)
        self.n_ratio_samples = _check_n_ratio_samples(n_ratio_samples, self.beta)
        self.forward_kl_gradient = _check_choice("forward_kl_gradient", forward_kl_gradient, FORWARD_KL_GRADIENTS)
        self.compile_update = _check_optional_bool("compile_update", compile_update)
        self.bf16_matmul = _check_bool("bf16_matmul", bf16_matmul)
        self._compiled_losses: dict[str, Any] | None = None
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
        self._compiled_losses = None
        if self.bf16_matmul and self.device.type != "cpu":
            raise ValueError(f"`bf16_matmul` runs on the CPU (oneDNN), not on {self.device}")
        if self.bf16_matmul and not th.ops.mkldnn._is_mkldnn_bf16_supported():
            raise ValueError("`bf16_matmul`: this CPU has no bf16 matrix instructions (AMX or AVX-512-BF16)")
        compile_update = self.compile_update
        if compile_update is None:
            compile_update = os.environ.get(COMPILE_UPDATE_ENV, "1") != "0"
        if compile_update:
            self._compiled_losses = {name: compile_loss(loss, self.device) for name, loss in self._eager_losses.items()}

    @classmethod
    def check_parameters(cls, **kwargs: Any) -> list[str]:
        """
        What is wrong with MeSO's own arguments among ``kwargs``, without building anything: the checks the
        constructor makes (``sb3-meso compare`` runs them on a grid's hyperparameters before any run starts).

        :return: one message per bad value (empty when all are valid)
        """
        errors = []
        for name, check in _PARAMETER_CHECKS.items():
            if name in kwargs:
                try:
                    check(kwargs[name])
                except ValueError as error:
                    errors.append(str(error))
        return errors

    @property
    def _eager_losses(self) -> dict[str, Any]:
        return {"critic": self._critic_loss, "actor": self._actor_loss}

    def _stop_compiling(self, reason: str) -> None:
        warnings.warn(f"MeSO: the compiled update failed ({reason}); the eager step runs instead", UserWarning)
        self._compiled_losses = None

    @property
    def uses_compiled_update(self) -> bool:
        """Whether ``train`` runs the losses through ``torch.compile`` (see ``compile_update``)."""
        return self._compiled_losses is not None

    def _excluded_save_params(self) -> list[str]:
        # Compiled functions cannot be saved; ``_setup_model`` rebuilds them on load.
        return [*super()._excluded_save_params(), "_compiled_losses"]

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMeSO],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfMeSO:
        """
        SB3's ``load``, for a model that MeSO saved (another algorithm's zip raises ``ValueError``). A model saved
        before ``forward_kl_gradient`` existed was trained with the ``"pathwise"`` reading, so it loads with that
        reading, and a warning says so.
        """
        saved = _saved_attributes(path)
        if "beta" not in saved:
            policy_module = (saved.get("policy_class") or {}).get("__module__", "unknown")
            raise ValueError(
                f"{path} was not saved by MeSO (it has none of MeSO's parameters; its policy comes from {policy_module}): "
                "load it with the class that saved it, e.g. stable_baselines3.SAC.load"
            )
        if "forward_kl_gradient" not in kwargs and "forward_kl_gradient" not in saved:
            warnings.warn(
                "MeSO: this model was saved before `forward_kl_gradient` existed; it loads with the objective it was "
                "trained with, forward_kl_gradient='pathwise' (the default is now 'score', the paper's Eq. 16)",
                UserWarning,
                stacklevel=2,
            )
            kwargs["forward_kl_gradient"] = "pathwise"
        return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)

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
            multiplier = _schedule_multiplier(self.alpha_prime_schedule, progress_remaining)  # type: ignore[arg-type]
        return self.alpha_prime_weight * multiplier

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        # Progress only moves between calls to train(), so alpha'/alpha is fixed within one call.
        alpha_prime_factor = self.alpha_prime_factor()
        # Logged values stay tensors until the end of the call: one host sync per train(), not per step.
        stats: defaultdict[str, list[th.Tensor]] = defaultdict(list)

        for gradient_step in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            # For n-step replay, discount factor is gamma**n_steps (when no early termination)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
            self._gradient_step(replay_data, discounts, alpha_prime_factor, stats)

            if gradient_step % self.target_update_interval == 0:
                _polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                # Copy running stats, see SB3 GH issue #996
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self._record_stats(stats)

    def _draw_noise(self, actions: th.Tensor) -> PolicyNoise:
        """
        The standard-normal draws of one gradient step, made eagerly and in the order SB3's SAC makes them
        (``a_1 ~ pi(.|s)``, then ``a' ~ pi(.|s')``), then ``a_2..a_K ~ pi(.|s)``: the compiled and the eager step
        take the same draws as inputs. Under gSDE the actor's exploration matrix is the noise of ``a_1`` and ``a'``.
        """
        batch_size, action_dim = actions.shape
        first = next_state = None
        if not self.use_sde:
            # What torch.distributions.Normal.rsample draws
            first = th.empty_like(actions).normal_()
            next_state = th.empty_like(actions).normal_()
        # K - 1 further draws; none when beta = 0 (the ratio is not used then)
        n_extra = self.n_ratio_samples - 1 if self.beta > 0 else 0
        extra = th.empty(n_extra, batch_size, action_dim, dtype=actions.dtype, device=actions.device).normal_()
        return PolicyNoise(first, next_state, extra)

    def _sample_policy(self, observations: PyTorchObs, noise: th.Tensor | None) -> PolicySample:
        """``a = tanh(u)``, ``u ~ pi(.|s)`` reparameterised with ``noise``, and ``log pi(a|s)`` (SB3's ``action_log_prob``)."""
        if noise is None:
            # gSDE: the noise is the actor's exploration matrix, so SB3's sampler draws the action.
            actions, log_prob = self.actor.action_log_prob(observations)
            gaussian = self.actor.action_dist.distribution
            # The pre-tanh action as SB3's gSDE log-prob recovers it
            gaussian_actions = TanhBijector.inverse(actions)
            return PolicySample(actions, log_prob.reshape(-1, 1), gaussian_actions, gaussian.mean, gaussian.stddev)
        mean, log_std, _ = self.actor.get_action_dist_params(observations)
        std = log_std.exp()
        # torch.distributions.Normal.rsample: loc + eps * scale
        gaussian_actions = mean + noise * std
        actions = th.tanh(gaussian_actions)
        log_prob = squashed_log_prob(gaussian_actions, actions, mean, std)
        return PolicySample(actions, log_prob.reshape(-1, 1), gaussian_actions, mean, std)

    def _critic_loss(
        self,
        observations: PyTorchObs,
        actions: th.Tensor,
        next_observations: PyTorchObs,
        rewards: th.Tensor,
        dones: th.Tensor,
        discounts: th.Tensor | float,
        next_noise: th.Tensor | None,
        alpha_prime: th.Tensor,
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """The critic loss, Eq. (17)-(18), and nothing to log besides it."""
        with th.no_grad():
            next_sample = self._sample_policy(next_observations, next_noise)
            next_q_values = _q_values(self.critic_target, next_observations, next_sample.actions)
            target_q_values = critic_target(rewards, dones, discounts, next_q_values, next_sample.log_prob, alpha_prime)
        current_q_values = self.critic(observations, actions)
        return critic_loss(current_q_values, target_q_values), {}

    def _actor_loss(
        self, observations: PyTorchObs, noise: th.Tensor | None, extra_noise: th.Tensor, ent_coef: th.Tensor
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        The actor loss, Eq. (15)/(16), with the critic after its update, and the values it logs.

        The ratio's ``K - 1`` extra actions reuse ``pi(.|s)`` (no second actor pass) and go through the critic in
        one batched call without autograd: in the same call as ``a_1`` they would be carried through the backward
        pass too.
        """
        sample = self._sample_policy(observations, noise)
        min_q_values, _ = th.min(_q_values(self.critic, observations, sample.actions), dim=1, keepdim=True)
        terms = {"log_prob": sample.log_prob.detach(), "q_mean": min_q_values.detach().mean()}
        terms["policy_std"] = sample.std.detach().mean()
        ratio = forward_kl_term = None
        if self.beta > 0:
            n_extra = extra_noise.shape[0]
            if n_extra > 0:
                with th.no_grad():
                    mean, std = sample.mean.detach(), sample.std.detach()
                    gaussian_extra = mean + extra_noise * std
                    actions_extra = th.tanh(gaussian_extra)
                    log_prob_extra = squashed_log_prob(gaussian_extra, actions_extra, mean, std)
                    q_extra = _q_values(
                        self.critic, _repeat_obs(observations, n_extra), actions_extra.reshape(-1, actions_extra.shape[-1])
                    )
                    min_q_extra = q_extra.min(dim=1).values.reshape(n_extra, -1)
                ratio, clip_fraction = importance_ratio(
                    th.cat([sample.log_prob.reshape(1, -1), log_prob_extra]),
                    th.cat([min_q_values.reshape(1, -1), min_q_extra]),
                    ent_coef,
                    self.ratio_clip,
                )
            else:
                # K = 1: the self-normalised ratio is exactly 1
                ratio, clip_fraction = th.ones_like(min_q_values), th.zeros((), device=min_q_values.device)
            terms.update(ratio_mean=ratio.mean(), ratio_clip_fraction=clip_fraction)
            forward_kl_term = forward_kl_log_prob(
                self.forward_kl_gradient, sample.log_prob, sample.gaussian_actions, sample.actions, sample.mean, sample.std
            )
        loss = actor_loss(sample.log_prob, min_q_values, ent_coef, self.beta, ratio, forward_kl_term)
        return loss, terms

    def _gradient_step(
        self,
        replay_data: ReplayBufferSamples,
        discounts: th.Tensor | float,
        alpha_prime_factor: float,
        stats: dict[str, list[th.Tensor]],
    ) -> None:
        """
        One gradient step of the critics, the actor and the temperature, with autograd (every policy), through
        the compiled losses where ``uses_compiled_update``.

        SB3's SAC updates the temperature first, but every loss of the step uses the temperature from before that
        update, and the temperature loss only needs the detached ``log pi(a_1|s)``: updating it last changes no
        number, and lets the actor's forward pass serve both losses.

        :param replay_data: the sampled minibatch
        :param discounts: ``gamma`` (or ``gamma ** n`` per sample for n-step replay)
        :param alpha_prime_factor: ``alpha' / alpha`` for this ``train()`` call
        :param stats: logged values, appended as tensors
        """
        # `log_std` may have changed between two gradient steps
        if self.use_sde:
            self.actor.reset_noise()
        noise = self._draw_noise(replay_data.actions)
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            ent_coef = th.exp(self.log_ent_coef.detach())
        else:
            ent_coef = self.ent_coef_tensor
        alpha_prime = ent_coef * alpha_prime_factor

        critic_loss_value, _ = self._minimise(
            "critic",
            self.critic.optimizer,
            replay_data.observations,
            replay_data.actions,
            replay_data.next_observations,
            replay_data.rewards,
            replay_data.dones,
            discounts,
            noise.next_state,
            alpha_prime,
        )
        # The critic is frozen for the actor's backward pass: it takes no gradient from the actor loss.
        self._critic_parameters_require_grad(False)
        try:
            actor_loss_value, terms = self._minimise(
                "actor", self.actor.optimizer, replay_data.observations, noise.first, noise.extra, ent_coef
            )
        finally:
            self._critic_parameters_require_grad(True)

        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            assert isinstance(self.target_entropy, float)
            ent_coef_loss = temperature_loss(self.log_ent_coef, terms["log_prob"], self.target_entropy)
            self.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()
            stats["ent_coef_loss"].append(ent_coef_loss.detach())
        stats["ent_coef"].append(ent_coef)
        stats["alpha_prime"].append(alpha_prime)
        # Copies: compiled CUDA graphs (mode "reduce-overhead") reuse their outputs' memory at the next call
        stats["critic_loss"].append(critic_loss_value.clone())
        stats["actor_loss"].append(actor_loss_value.clone())
        for key in ("q_mean", "policy_std", "ratio_mean", "ratio_clip_fraction"):
            if key in terms:
                stats[key].append(terms[key].clone())

    def _critic_parameters_require_grad(self, requires_grad: bool) -> None:
        for param_group in self.critic.optimizer.param_groups:
            for param in param_group["params"]:
                param.requires_grad_(requires_grad)

    def _minimise(self, loss_name: str, optimizer: th.optim.Optimizer, *inputs: Any) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        One optimizer step on the loss ``loss_name`` (``"critic"`` or ``"actor"``), compiled or eager.

        If the compiled loss fails (in its forward or its backward pass, before the optimizer step), the update
        falls back to the eager losses, with one warning naming the error, and redoes this step with the same
        inputs. An error that the eager loss raises too is raised.
        :return: the detached loss and the loss function's logged values
        """
        losses = self._compiled_losses or self._eager_losses
        precision = _bf16_float32_matmuls() if self.bf16_matmul else contextlib.nullcontext()
        with precision:
            try:
                loss, terms = losses[loss_name](*inputs)
                optimizer.zero_grad()
                loss.backward()
            except Exception as error:
                if self._compiled_losses is None:
                    raise
                self._stop_compiling(f"{type(error).__name__}: {error}")
                loss, terms = self._eager_losses[loss_name](*inputs)
                optimizer.zero_grad()
                loss.backward()
        optimizer.step()
        return loss.detach(), terms

    def _record_stats(self, stats: dict[str, list[th.Tensor]]) -> None:
        # One copy to the host for all values (each is a single number), then the means per key
        values = th.cat([value.detach().reshape(1).float() for key_values in stats.values() for value in key_values]).tolist()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        start = 0
        for key, key_values in stats.items():
            self.logger.record(f"train/{key}", sum(values[start : start + len(key_values)]) / len(key_values))
            start += len(key_values)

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
