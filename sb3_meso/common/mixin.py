"""
MeSO's algorithm, in one place for every class that has it (``MeSO`` on SB3's SAC, ``MeSOTQC`` and ``MeSOCrossQ``
on sb3-contrib's TQC and CrossQ).

:class:`MeSOMixin` holds the ``alpha'`` schedule, the gradient step (noise draws, the actor loss with the importance
ratio, the temperature step) and its logging. Each algorithm class declares only what its parent does differently:
its critic loss (with ``alpha'`` in the target), the critic's Q estimate that the actor loss and the ratio read,
and, where the parent has them, a delayed actor step or another order of its random draws. The equations are the
pure functions of :mod:`sb3_meso.common.objective`; the parameter checks live in
:mod:`~sb3_meso.common.parameters`, loading in :mod:`~sb3_meso.common.persistence`, the compiled and bf16 step in
:mod:`~sb3_meso.common.compilation`.
"""

import io
import math
import pathlib
import warnings
from collections import defaultdict
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple, TypeVar

import torch as th
from stable_baselines3.common.distributions import TanhBijector
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import GymEnv, PyTorchObs, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_meso.common import compilation, parameters, persistence
from sb3_meso.common.diagnostics import divergence_error
from sb3_meso.common.objective import (
    actor_loss,
    forward_kl_log_prob,
    importance_ratio,
    reparameterised_sample,
    temperature_loss,
)

SelfMeSOAlgorithm = TypeVar("SelfMeSOAlgorithm", bound="MeSOMixin")

# The statistics a gradient step logs, as tensors until the end of ``train``
Stats = defaultdict[str, list[th.Tensor]]


class PolicyNoise(NamedTuple):
    """The standard-normal draws of one gradient step (``None`` under gSDE, whose noise is the actor's)."""

    actor: th.Tensor | None
    next_state: th.Tensor | None
    extra: th.Tensor


class PolicySample(NamedTuple):
    """An action of the squashed Gaussian policy, ``a = tanh(u)``, with its log-prob and the Gaussian's parameters."""

    actions: th.Tensor
    log_prob: th.Tensor
    gaussian_actions: th.Tensor
    mean: th.Tensor
    std: th.Tensor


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

    Everything else is the parent algorithm's.
    """

    # What a class declares where its parent differs from SAC:
    # the order in which the parent draws the actor's and the next state's action (CrossQ draws a' first)
    _policy_draw_order: ClassVar[tuple[str, str]] = ("actor", "next_state")

    # Defaults for a class that offers no compiled or bf16 step (its constructor does not take these arguments)
    compile_update: bool | None = False
    bf16_matmul: bool = False
    _compiled_critic_loss: Callable[..., Any] | None = None
    _compiled_actor_loss: Callable[..., Any] | None = None

    beta: float
    alpha_prime_weight: float
    alpha_prime_schedule: str | Schedule
    alpha_prime_horizon: int | None
    ratio_clip: tuple[float, float]
    n_ratio_samples: int
    forward_kl_gradient: str
    meso_parent_algorithm: str

    # The parent algorithm's attributes that the gradient step uses
    policy: Any
    actor: Any
    critic: Any
    critic_target: Any
    batch_norm_stats: list[th.Tensor]
    batch_norm_stats_target: list[th.Tensor]
    replay_buffer: Any
    ent_coef_optimizer: th.optim.Adam | None
    log_ent_coef: th.Tensor | None
    ent_coef_tensor: th.Tensor
    target_entropy: str | float
    target_update_interval: int
    gamma: float
    tau: float
    device: th.device
    use_sde: bool
    logger: Logger
    _vec_normalize_env: Any
    _current_progress_remaining: float
    _n_updates: int
    num_timesteps: int

    if TYPE_CHECKING:

        def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None: ...

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        persistence.register_meso_class(cls, cls._parent_algorithm().__name__)

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        # Python's TypeError for an unknown keyword comes before ``__init__`` runs: this one names the closest
        # parameter too (MeSO's or the parent algorithm's)
        error = parameters.unexpected_keyword_error(cls.__init__, kwargs)
        if error is not None:
            raise error
        return super().__new__(cls)

    def _set_meso_parameters(
        self,
        *,
        beta: float,
        alpha_prime_weight: float,
        alpha_prime_schedule: str | Schedule,
        alpha_prime_horizon: int | None,
        ratio_clip: tuple[float, float],
        n_ratio_samples: int,
        forward_kl_gradient: str,
    ) -> None:
        """
        Check and store MeSO's objective parameters, before the parent's constructor runs: bad input fails before
        any env is built. Each is checked by its entry in :data:`~sb3_meso.common.parameters.PARAMETER_CHECKS`.

        :param beta: weight of the forward KL in the actor loss, read by :meth:`_actor_loss`
        :param alpha_prime_weight: ``w`` in ``alpha' = alpha * w * schedule(p)``, read by :meth:`alpha_prime_factor`
        :param alpha_prime_schedule: the schedule of ``alpha'``, read by :meth:`alpha_prime_factor`
        :param alpha_prime_horizon: the schedule's horizon ``T``, read by :meth:`alpha_prime_factor`
        :param ratio_clip: the importance ratio's bounds, read by :meth:`_actor_loss`
        :param n_ratio_samples: the actions per state of the ratio, read by :meth:`_draw_noise`
        :param forward_kl_gradient: how the forward-KL term is differentiated, read by :meth:`_actor_loss`
        """
        self.beta = parameters.checked("beta", beta)
        self.alpha_prime_weight = parameters.checked("alpha_prime_weight", alpha_prime_weight)
        self.alpha_prime_schedule = parameters.checked("alpha_prime_schedule", alpha_prime_schedule)
        self.alpha_prime_horizon = parameters.checked("alpha_prime_horizon", alpha_prime_horizon)
        self.ratio_clip = parameters.checked("ratio_clip", ratio_clip)
        self.n_ratio_samples = parameters.checked("n_ratio_samples", n_ratio_samples)
        self.forward_kl_gradient = parameters.checked("forward_kl_gradient", forward_kl_gradient)
        parameters.warn_if_ratio_is_one(self.n_ratio_samples, self.beta)
        # Saved with the model, so that ``load`` can tell MeSO on SAC from MeSO on TQC or CrossQ
        self.meso_parent_algorithm = self._parent_algorithm().__name__

    def _set_update_options(self, *, compile_update: bool | None, bf16_matmul: bool) -> None:
        """
        Check and store how the gradient step runs, for a class that offers a compiled and a bf16 step.

        :param compile_update: whether the losses run through ``torch.compile`` (``None``: the device decides)
        :param bf16_matmul: whether the losses' matrix products run in bf16
        """
        self.compile_update = parameters.checked("compile_update", compile_update)
        self.bf16_matmul = parameters.checked("bf16_matmul", bf16_matmul)

    @classmethod
    def _parent_algorithm(cls) -> type:
        """The SB3 / sb3-contrib algorithm this class adds MeSO to (``SAC``, ``TQC``, ``CrossQ``)."""
        return next(base for base in cls.__mro__ if base.__module__.startswith(("stable_baselines3.", "sb3_contrib.")))

    @classmethod
    def check_parameters(cls, **kwargs: Any) -> list[str]:
        """
        What is wrong with MeSO's own arguments among ``kwargs``, without building anything: the checks the
        constructor makes (``sb3-meso compare`` runs them on a grid's hyperparameters before any run starts).

        :return: one message per bad value (empty when all are valid)
        """
        return parameters.parameter_errors(kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()  # type: ignore[misc]
        # ``load`` restores attributes from JSON, where the ``ratio_clip`` tuple became a list.
        self.ratio_clip = parameters.checked("ratio_clip", self.ratio_clip)
        if self.bf16_matmul:
            compilation.check_bf16_matmul(self.device)
        self._compiled_critic_loss = self._compiled_actor_loss = None
        if compilation.compile_requested(self.compile_update, self.device):
            self._compiled_critic_loss = compilation.compile_loss(self._critic_loss, self.device)
            self._compiled_actor_loss = compilation.compile_loss(self._actor_loss, self.device)

    @property
    def uses_compiled_update(self) -> bool:
        """Whether ``train`` runs the losses through ``torch.compile`` (see ``compile_update``)."""
        return self._compiled_critic_loss is not None

    @property
    def uses_bf16_matmul(self) -> bool:
        """Whether ``train``'s losses compute their float32 matrix products in bf16 (see ``bf16_matmul``)."""
        return self.bf16_matmul

    def _excluded_save_params(self) -> list[str]:
        # Compiled functions cannot be saved; ``_setup_model`` rebuilds them on load.
        return [*super()._excluded_save_params(), "_compiled_critic_loss", "_compiled_actor_loss"]  # type: ignore[misc]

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
        SB3's ``load``, for a model that a MeSO class saved (another algorithm's zip raises ``ValueError``). A zip
        that records no ``forward_kl_gradient`` (only pre-release development versions of this package wrote such
        zips, and they all trained with ``"pathwise"``) loads with ``"pathwise"``, and a warning says so.
        """
        kwargs = persistence.load_kwargs(path, cls.__name__, cls._parent_algorithm().__name__, kwargs)
        return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)  # type: ignore[misc]

    def alpha_prime_factor(self, progress_remaining: float | None = None) -> float:
        """
        ``alpha' / alpha = alpha_prime_weight * schedule(p)`` (Appendix C, Table III), where ``p`` is the paper's
        ``1 - t/T``: with ``alpha_prime_horizon`` ``H``, ``max(0, 1 - num_timesteps / H)`` whatever ``learn``'s
        budget and however many ``learn`` calls; without one, SB3's progress of the current ``learn``.

        :param progress_remaining: ``p`` to evaluate the factor at instead of the model's current one, clamped to
            ``[0, 1]``
        :return: the factor that multiplies ``alpha`` in the critic target
        """
        if progress_remaining is None:
            if self.alpha_prime_horizon is not None:
                progress_remaining = parameters.horizon_progress(self.num_timesteps, self.alpha_prime_horizon)
            else:
                progress_remaining = self._current_progress_remaining
        progress_remaining = parameters.clamped_progress(progress_remaining)
        if self.alpha_prime_schedule == "linear":
            multiplier = progress_remaining
        elif self.alpha_prime_schedule == "constant":
            multiplier = 1.0
        else:
            multiplier = parameters.schedule_multiplier(self.alpha_prime_schedule, progress_remaining)  # type: ignore[arg-type]
        return self.alpha_prime_weight * multiplier

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """
        SAC's ``train``, with MeSO's two changes:

        1. the critic target's entropy term uses ``alpha'`` (Eq. 17): ``alpha_prime`` below, read by
           :meth:`_critic_loss`;
        2. the actor loss is Eq. (15)/(16): :meth:`_actor_loss`.

        Three departures from SAC's code, none of which changes a number:

        - the temperature is updated last, not first: every loss of the step uses the temperature from before its
          update either way, and its loss needs only the detached ``log pi(a_1|s)`` of the actor's forward pass;
        - the step's standard-normal noise is drawn ahead (:meth:`_draw_noise`), in the parent's order, with the
          same calls ``Normal.rsample`` makes, so the compiled and the eager losses take the same draws as inputs;
        - the Polyak update of the target critics runs as multi-tensor kernels with SB3's two float operations
          per element (:func:`_polyak_update`).
        """
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        # Progress only moves between calls to train(), so alpha'/alpha is fixed within one call.
        alpha_prime_factor = self.alpha_prime_factor()
        # Logged values stay tensors until the end of the call: one host sync per train(), not per step.
        stats: Stats = defaultdict(list)

        for gradient_step in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            update_actor = self._updates_actor(gradient_step)
            # `log_std` may have changed between two gradient steps
            if self.use_sde:
                self.actor.reset_noise()
            noise = self._draw_noise(replay_data.actions, update_actor)

            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
            else:
                ent_coef = self.ent_coef_tensor
            alpha_prime = ent_coef * alpha_prime_factor
            stats["ent_coef"].append(ent_coef)
            stats["alpha_prime"].append(alpha_prime)

            self._update_critic(replay_data, noise.next_state, alpha_prime, stats)
            if update_actor:
                log_prob = self._update_actor(replay_data, noise, ent_coef, stats)
                self._update_temperature(log_prob, stats)
            self._update_target_networks(gradient_step)

        self._n_updates += gradient_steps
        self._record_stats(stats)

    def _updates_actor(self, gradient_step: int) -> bool:
        """Whether the actor (and the temperature) take a step at this gradient step: always, unless the parent delays them."""
        return True

    def _update_critic(
        self, replay_data: ReplayBufferSamples, next_noise: th.Tensor | None, alpha_prime: th.Tensor, stats: Stats
    ) -> None:
        """One optimizer step of the critics on :meth:`_critic_loss`, Eq. (17)-(18)."""
        loss, _ = self._minimise(
            self.critic.optimizer, self._critic_loss, self._compiled_critic_loss, replay_data, next_noise, alpha_prime
        )
        # Copies: compiled CUDA graphs (mode "reduce-overhead") reuse their outputs' memory at the next call
        stats["critic_loss"].append(loss.clone())

    def _update_actor(
        self, replay_data: ReplayBufferSamples, noise: PolicyNoise, ent_coef: th.Tensor, stats: Stats
    ) -> th.Tensor:
        """
        One optimizer step of the actor on :meth:`_actor_loss`, Eq. (15)/(16), with the critic frozen: it takes no
        gradient from the actor loss.

        :return: the detached ``log pi(a_1|s)``, for the temperature step
        """
        self._critic_parameters_require_grad(False)
        try:
            loss, terms = self._minimise(
                self.actor.optimizer,
                self._actor_loss,
                self._compiled_actor_loss,
                replay_data.observations,
                noise.actor,
                noise.extra,
                ent_coef,
            )
        finally:
            self._critic_parameters_require_grad(True)
        stats["actor_loss"].append(loss.clone())
        for key in ("q_mean", "policy_std", "ratio_mean", "ratio_clip_fraction"):
            if key in terms:
                stats[key].append(terms[key].clone())
        return terms["log_prob"]

    def _update_temperature(self, log_prob: th.Tensor, stats: Stats) -> None:
        """SAC's temperature step, where the temperature is learned."""
        if self.ent_coef_optimizer is None or self.log_ent_coef is None:
            return
        ent_coef_loss = temperature_loss(self.log_ent_coef, log_prob, float(self.target_entropy))
        self.ent_coef_optimizer.zero_grad()
        ent_coef_loss.backward()
        self.ent_coef_optimizer.step()
        stats["ent_coef_loss"].append(ent_coef_loss.detach())

    def _update_target_networks(self, gradient_step: int) -> None:
        """The parent's Polyak update of the target critics, every ``target_update_interval`` gradient steps."""
        if gradient_step % self.target_update_interval == 0:
            _polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            # Copy running stats, see SB3 GH issue #996
            polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

    def _draw_noise(self, actions: th.Tensor, update_actor: bool) -> PolicyNoise:
        """
        The standard-normal draws of one gradient step, made eagerly and in the order the parent algorithm makes
        them (``a_1 ~ pi(.|s)`` and ``a' ~ pi(.|s')``, in :attr:`_policy_draw_order`; no ``a_1`` on a step without
        actor update), then ``a_2..a_K ~ pi(.|s)``. Under gSDE the actor's exploration matrix is the noise of
        ``a_1`` and ``a'``.
        """
        batch_size, action_dim = actions.shape
        draws: dict[str, th.Tensor | None] = {"actor": None, "next_state": None}
        if not self.use_sde:
            for name in self._policy_draw_order:
                if name == "next_state" or update_actor:
                    # What torch.distributions.Normal.rsample draws
                    draws[name] = th.empty_like(actions).normal_()
        # K - 1 further draws; none when beta = 0 (the ratio is not used then)
        n_extra = self.n_ratio_samples - 1 if self.beta > 0 and update_actor else 0
        extra = th.empty(n_extra, batch_size, action_dim, dtype=actions.dtype, device=actions.device).normal_()
        return PolicyNoise(draws["actor"], draws["next_state"], extra)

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
        gaussian_actions, actions, log_prob = reparameterised_sample(mean, std, noise)
        return PolicySample(actions, log_prob.reshape(-1, 1), gaussian_actions, mean, std)

    def _discounts(self, replay_data: ReplayBufferSamples) -> th.Tensor | float:
        """``gamma``, or ``gamma ** n`` per sample for n-step replay (when no early termination)."""
        return replay_data.discounts if replay_data.discounts is not None else self.gamma

    def _q_estimate(self, observations: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """The critic's Q estimate that the parent's actor loss maximises, ``(batch, 1)``: the ``Q`` of Eq. (15)/(16)."""
        raise NotImplementedError

    def _critic_loss(
        self, replay_data: ReplayBufferSamples, next_noise: th.Tensor | None, alpha_prime: th.Tensor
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
                    _, actions_extra, log_prob_extra = reparameterised_sample(
                        sample.mean.detach(), sample.std.detach(), extra_noise
                    )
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

    def _critic_parameters_require_grad(self, requires_grad: bool) -> None:
        for param_group in self.critic.optimizer.param_groups:
            for param in param_group["params"]:
                param.requires_grad_(requires_grad)

    def _minimise(
        self,
        optimizer: th.optim.Optimizer,
        eager_loss: Callable[..., tuple[th.Tensor, dict[str, th.Tensor]]],
        compiled_loss: Callable[..., tuple[th.Tensor, dict[str, th.Tensor]]] | None,
        *inputs: Any,
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        One optimizer step on a loss: ``compiled_loss`` where there is one, else ``eager_loss``.

        If the compiled loss fails (in its forward or its backward pass, before the optimizer step), the update
        falls back to the eager losses, with one warning naming the error, and redoes this step with the same
        inputs. An error that the eager loss raises too is raised.

        :return: the detached loss and the loss function's logged values
        """
        with compilation.matmul_precision(self.bf16_matmul):
            try:
                loss, terms = (compiled_loss or eager_loss)(*inputs)
                optimizer.zero_grad()
                loss.backward()
            except Exception as error:
                if compiled_loss is None:
                    raise
                warnings.warn(
                    f"MeSO: the compiled update failed ({type(error).__name__}: {error}); the eager step runs instead",
                    UserWarning,
                )
                self._compiled_critic_loss = self._compiled_actor_loss = None
                loss, terms = eager_loss(*inputs)
                optimizer.zero_grad()
                loss.backward()
        optimizer.step()
        return loss.detach(), terms

    def _record_stats(self, stats: Stats) -> None:
        # One copy to the host for all values (each is a single number), then the means per key
        values = th.cat([value.detach().reshape(1).float() for key_values in stats.values() for value in key_values]).tolist()
        means = {}
        start = 0
        for key, key_values in stats.items():
            means[key] = sum(values[start : start + len(key_values)]) / len(key_values)
            start += len(key_values)
        # The losses and the temperature are on the host already: checking them costs no extra copy. A non-finite
        # gradient or parameter shows in the next step's losses, so training stops at most one step after it.
        if not all(map(math.isfinite, means.values())):
            raise divergence_error(self, [key for key, mean in means.items() if not math.isfinite(mean)])
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, mean in means.items():
            self.logger.record(f"train/{key}", mean)
