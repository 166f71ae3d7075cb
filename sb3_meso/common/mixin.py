"""
What MeSO adds to an actor-critic algorithm, in one place for every class that has it (``MeSO`` on SB3's SAC,
``MeSOTQC`` and ``MeSOCrossQ`` on sb3-contrib's TQC and CrossQ).

:class:`MeSOMixin` holds MeSO's parameters and their checks, the ``alpha'`` schedule, the gradient step (noise
draws, the actor loss with the importance ratio, the temperature step, the optional compiled losses) and the
logging. Each algorithm class adds only what its critic changes: the critic loss (with ``alpha'`` in the target)
and the critic's Q estimate that the actor loss and the ratio read. The equations themselves are the pure
functions of :mod:`sb3_meso.meso.objective`.
"""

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
from typing import Any, NamedTuple, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.distributions import TanhBijector
from stable_baselines3.common.type_aliases import GymEnv, PyTorchObs, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_meso.meso.compilation import compile_loss
from sb3_meso.meso.objective import (
    FORWARD_KL_GRADIENTS,
    actor_loss,
    forward_kl_log_prob,
    importance_ratio,
    squashed_log_prob,
    temperature_loss,
)

SelfMeSOAlgorithm = TypeVar("SelfMeSOAlgorithm", bound="MeSOMixin")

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


# Which of sb3-meso's classes adds MeSO to which parent algorithm (for load's messages)
MESO_CLASS_NAMES = {"SAC": "sb3_meso.MeSO", "TQC": "sb3_meso.MeSOTQC", "CrossQ": "sb3_meso.MeSOCrossQ"}

# The loaders of the zips a MeSO class is most likely handed by mistake, by the module of their policy
_LOADERS_BY_POLICY_MODULE = {
    "stable_baselines3.sac.policies": "stable_baselines3.SAC.load",
    "stable_baselines3.td3.policies": "stable_baselines3.TD3.load",
    "sb3_contrib.tqc.policies": "sb3_contrib.TQC.load",
    "sb3_contrib.crossq.policies": "sb3_contrib.CrossQ.load",
}

# MeSO's own constructor arguments and their checks (all run before the parent algorithm's constructor)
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


class MeSOMixin:
    """
    MeSO's two changes to a max-entropy actor-critic algorithm, for a class ``MeSOX(MeSOMixin, X)``:

    1. the actor loss is the beta-symmetric KL of Eq. (15)/(16), with the clipped, self-normalised importance
       ratio ``w = pi_Q(a|s) / pi(a|s)`` read from the critic's Q estimate (:meth:`_q_estimate`);
    2. the critic target's entropy coefficient is ``alpha' = alpha * alpha_prime_weight * schedule(p)``
       (Eq. 17, Appendix C), used by the class's :meth:`_critic_loss`.

    Everything else is the parent algorithm's. A gradient step is: draw the step's standard-normal noise
    (:meth:`_draw_noise`), one critic step, the actor step with the critic frozen (on the steps where the parent
    updates its actor, :meth:`_updates_actor`), the temperature step, then the parent's target update
    (:meth:`_update_target_networks`).
    """

    # Defaults for a class that offers no compiled or bf16 step (its constructor does not take these arguments)
    compile_update: bool | None = False
    bf16_matmul: bool = False
    # Whether the parent algorithm draws the next-state action before the actor's action (CrossQ does)
    _draws_next_action_first: bool = False
    _compiled_losses: dict[str, Any] | None = None

    beta: float
    alpha_prime_weight: float
    alpha_prime_schedule: str | Schedule
    ratio_clip: tuple[float, float]
    n_ratio_samples: int
    forward_kl_gradient: str
    # The parent algorithm's attributes this mixin uses
    actor: Any
    critic: Any
    device: th.device
    use_sde: bool
    _current_progress_remaining: float
    _n_updates: int

    def _set_meso_parameters(
        self,
        beta: float,
        alpha_prime_weight: float,
        alpha_prime_schedule: str | Schedule,
        ratio_clip: tuple[float, float],
        n_ratio_samples: int,
        forward_kl_gradient: str,
    ) -> None:
        """Check and store MeSO's parameters (before the parent's constructor: bad input fails before any env is built)."""
        self.beta = _check_non_negative("beta", beta)
        self.alpha_prime_weight = _check_non_negative("alpha_prime_weight", alpha_prime_weight)
        self.alpha_prime_schedule = _check_alpha_prime_schedule(alpha_prime_schedule)
        self.ratio_clip = _check_ratio_clip(ratio_clip)
        self.n_ratio_samples = _check_n_ratio_samples(n_ratio_samples, self.beta)
        self.forward_kl_gradient = _check_choice("forward_kl_gradient", forward_kl_gradient, FORWARD_KL_GRADIENTS)
        # Saved with the model, so that ``load`` can tell MeSO on SAC from MeSO on TQC or CrossQ
        self.meso_parent_algorithm = self._parent_algorithm().__name__
        self._compiled_losses = None

    @classmethod
    def _parent_algorithm(cls) -> type:
        """The SB3 / sb3-contrib algorithm this class adds MeSO to (``SAC``, ``TQC``, ``CrossQ``)."""
        return next(base for base in cls.__mro__ if base.__module__.startswith(("stable_baselines3.", "sb3_contrib.")))

    def _set_compile_parameters(self, compile_update: bool | None, bf16_matmul: bool) -> None:
        """Check and store ``compile_update`` and ``bf16_matmul`` (for the classes that offer them)."""
        self.compile_update = _check_optional_bool("compile_update", compile_update)
        self.bf16_matmul = _check_bool("bf16_matmul", bf16_matmul)

    def _setup_model(self) -> None:
        super()._setup_model()  # type: ignore[misc]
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
        return [*super()._excluded_save_params(), "_compiled_losses"]  # type: ignore[misc]

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMeSOAlgorithm],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfMeSOAlgorithm:
        """
        SB3's ``load``, for a model that a MeSO class saved (another algorithm's zip raises ``ValueError``). A model
        saved before ``forward_kl_gradient`` existed was trained with the ``"pathwise"`` reading, so it loads with
        that reading, and a warning says so.
        """
        saved = _saved_attributes(path)
        parent = cls._parent_algorithm()
        if "beta" not in saved:
            policy_module = (saved.get("policy_class") or {}).get("__module__", "unknown")
            loader = _LOADERS_BY_POLICY_MODULE.get(policy_module, "the class that saved it")
            raise ValueError(
                f"{path} was not saved by {cls.__name__} (it has none of MeSO's parameters; its policy comes from "
                f"{policy_module}): load it with {loader}"
            )
        # Zips saved before the family existed are MeSO's, on SAC
        saved_parent = saved.get("meso_parent_algorithm", "SAC")
        if saved_parent != parent.__name__:
            raise ValueError(
                f"{path} was saved by MeSO on {saved_parent}, not by {cls.__name__} (MeSO on {parent.__name__}): load it "
                f"with {MESO_CLASS_NAMES.get(saved_parent, 'the class that saved it')}.load"
            )
        if "forward_kl_gradient" not in kwargs and "forward_kl_gradient" not in saved:
            warnings.warn(
                "MeSO: this model was saved before `forward_kl_gradient` existed; it loads with the objective it was "
                "trained with, forward_kl_gradient='pathwise' (the default is now 'score', the paper's Eq. 16)",
                UserWarning,
                stacklevel=2,
            )
            kwargs["forward_kl_gradient"] = "pathwise"
        return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)  # type: ignore[misc]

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
        algorithm: Any = self
        # Switch to train mode (this affects batch norm / dropout)
        algorithm.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if algorithm.ent_coef_optimizer is not None:
            optimizers += [algorithm.ent_coef_optimizer]
        algorithm._update_learning_rate(optimizers)

        # Progress only moves between calls to train(), so alpha'/alpha is fixed within one call.
        alpha_prime_factor = self.alpha_prime_factor()
        # Logged values stay tensors until the end of the call: one host sync per train(), not per step.
        stats: defaultdict[str, list[th.Tensor]] = defaultdict(list)

        for gradient_step in range(gradient_steps):
            replay_data = algorithm.replay_buffer.sample(batch_size, env=algorithm._vec_normalize_env)
            # For n-step replay, discount factor is gamma**n_steps (when no early termination)
            discounts = replay_data.discounts if replay_data.discounts is not None else algorithm.gamma
            self._gradient_step(replay_data, discounts, alpha_prime_factor, stats, self._updates_actor(gradient_step))
            self._update_target_networks(gradient_step)

        self._n_updates += gradient_steps
        self._record_stats(stats)

    def _updates_actor(self, gradient_step: int) -> bool:
        """Whether the actor (and the temperature) take a step at this gradient step: always, unless the parent delays them."""
        return True

    def _update_target_networks(self, gradient_step: int) -> None:
        """The parent's Polyak update of the target critics, every ``target_update_interval`` gradient steps."""
        algorithm: Any = self
        if gradient_step % algorithm.target_update_interval == 0:
            _polyak_update(self.critic.parameters(), algorithm.critic_target.parameters(), algorithm.tau)
            # Copy running stats, see SB3 GH issue #996
            polyak_update(algorithm.batch_norm_stats, algorithm.batch_norm_stats_target, 1.0)

    def _draw_noise(self, actions: th.Tensor, update_actor: bool) -> PolicyNoise:
        """
        The standard-normal draws of one gradient step, made eagerly and in the order the parent algorithm makes
        them (``a_1 ~ pi(.|s)`` and ``a' ~ pi(.|s')``, in the parent's order; no ``a_1`` on a step without actor
        update), then ``a_2..a_K ~ pi(.|s)``: the compiled and the eager step take the same draws as inputs.
        Under gSDE the actor's exploration matrix is the noise of ``a_1`` and ``a'``.
        """
        batch_size, action_dim = actions.shape
        draws: dict[str, th.Tensor | None] = {"first": None, "next_state": None}
        if not self.use_sde:
            order = ("next_state", "first") if self._draws_next_action_first else ("first", "next_state")
            for name in order:
                if name == "next_state" or update_actor:
                    # What torch.distributions.Normal.rsample draws
                    draws[name] = th.empty_like(actions).normal_()
        # K - 1 further draws; none when beta = 0 (the ratio is not used then)
        n_extra = self.n_ratio_samples - 1 if self.beta > 0 and update_actor else 0
        extra = th.empty(n_extra, batch_size, action_dim, dtype=actions.dtype, device=actions.device).normal_()
        return PolicyNoise(draws["first"], draws["next_state"], extra)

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

    def _q_estimate(self, observations: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """The critic's Q estimate that the parent's actor loss maximises, ``(batch, 1)``: the ``Q`` of Eq. (15)/(16)."""
        raise NotImplementedError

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
        """The parent's critic loss with ``alpha'`` in the target's entropy term (Eq. 17), and values to log."""
        raise NotImplementedError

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
        q_values = self._q_estimate(observations, sample.actions)
        terms = {"log_prob": sample.log_prob.detach(), "q_mean": q_values.detach().mean()}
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
                    q_extra = self._q_estimate(
                        _repeat_obs(observations, n_extra), actions_extra.reshape(-1, actions_extra.shape[-1])
                    ).reshape(n_extra, -1)
                ratio, clip_fraction = importance_ratio(
                    th.cat([sample.log_prob.reshape(1, -1), log_prob_extra]),
                    th.cat([q_values.reshape(1, -1), q_extra]),
                    ent_coef,
                    self.ratio_clip,
                )
            else:
                # K = 1: the self-normalised ratio is exactly 1
                ratio, clip_fraction = th.ones_like(q_values), th.zeros((), device=q_values.device)
            terms.update(ratio_mean=ratio.mean(), ratio_clip_fraction=clip_fraction)
            forward_kl_term = forward_kl_log_prob(
                self.forward_kl_gradient, sample.log_prob, sample.gaussian_actions, sample.actions, sample.mean, sample.std
            )
        loss = actor_loss(sample.log_prob, q_values, ent_coef, self.beta, ratio, forward_kl_term)
        return loss, terms

    def _gradient_step(
        self,
        replay_data: ReplayBufferSamples,
        discounts: th.Tensor | float,
        alpha_prime_factor: float,
        stats: dict[str, list[th.Tensor]],
        update_actor: bool = True,
    ) -> None:
        """
        One gradient step of the critics, then (where ``update_actor``) the actor and the temperature, with
        autograd (every policy), through the compiled losses where ``uses_compiled_update``.

        SAC and TQC update the temperature first, but every loss of the step uses the temperature from before that
        update, and the temperature loss only needs the detached ``log pi(a_1|s)``: updating it last changes no
        number, and lets the actor's forward pass serve both losses.

        :param replay_data: the sampled minibatch
        :param discounts: ``gamma`` (or ``gamma ** n`` per sample for n-step replay)
        :param alpha_prime_factor: ``alpha' / alpha`` for this ``train()`` call
        :param stats: logged values, appended as tensors
        :param update_actor: whether the actor and the temperature take a step too
        """
        algorithm: Any = self
        # `log_std` may have changed between two gradient steps
        if self.use_sde:
            self.actor.reset_noise()
        noise = self._draw_noise(replay_data.actions, update_actor)
        if algorithm.ent_coef_optimizer is not None and algorithm.log_ent_coef is not None:
            ent_coef = th.exp(algorithm.log_ent_coef.detach())
        else:
            ent_coef = algorithm.ent_coef_tensor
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
        stats["ent_coef"].append(ent_coef)
        stats["alpha_prime"].append(alpha_prime)
        # Copies: compiled CUDA graphs (mode "reduce-overhead") reuse their outputs' memory at the next call
        stats["critic_loss"].append(critic_loss_value.clone())
        if not update_actor:
            return
        # The critic is frozen for the actor's backward pass: it takes no gradient from the actor loss.
        self._critic_parameters_require_grad(False)
        try:
            actor_loss_value, terms = self._minimise(
                "actor", self.actor.optimizer, replay_data.observations, noise.first, noise.extra, ent_coef
            )
        finally:
            self._critic_parameters_require_grad(True)

        if algorithm.ent_coef_optimizer is not None and algorithm.log_ent_coef is not None:
            ent_coef_loss = temperature_loss(algorithm.log_ent_coef, terms["log_prob"], float(algorithm.target_entropy))
            algorithm.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            algorithm.ent_coef_optimizer.step()
            stats["ent_coef_loss"].append(ent_coef_loss.detach())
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
        algorithm: Any = self
        # One copy to the host for all values (each is a single number), then the means per key
        values = th.cat([value.detach().reshape(1).float() for key_values in stats.values() for value in key_values]).tolist()
        algorithm.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        start = 0
        for key, key_values in stats.items():
            algorithm.logger.record(f"train/{key}", sum(values[start : start + len(key_values)]) / len(key_values))
            start += len(key_values)
