"""
The paper's measures (Fig. 4-7, Table II) as a Stable-Baselines3 callback.

:class:`PaperMetricsCallback` works with any SB3 algorithm. Every ``eval_freq`` environment steps (and once before
training and once at its end) it runs deterministic episodes on a separate evaluation env and records

- ``mean_return``: mean undiscounted episode return (Fig. 4),
- ``action_smoothness``: ``mean_t mean_i |a_t,i - a_{t-1,i}|`` per episode, in the env's action units, averaged over
  the episodes (Fig. 5),
- ``ctrl_reward``: the per-episode sum of ``info["reward_ctrl"]``, averaged over episodes (Table II; NaN when the env
  does not provide it),
- ``policy_std``: mean std of the Gaussian policy over a batch of states (Fig. 6; NaN for deterministic policies),
- ``q_min_mean``: mean ``min_j Q_j(s, a)`` over a replay batch ``(s, a)`` (Fig. 7; NaN without twin/continuous critics;
  for a quantile critic such as TQC's, ``Q_j`` is the mean of critic ``j``'s quantiles),
- ``alpha``, ``alpha_prime`` and ``log_prob_mean``: the entropy terms of a max-entropy actor (SAC, MeSO, TQC,
  CrossQ): the entropy coefficient ``alpha``, the critic target's coefficient (MeSO's ``alpha'``; ``alpha`` for the
  others), and the mean ``log pi(a|s)`` of actions drawn from the policy at the replay batch's states (NaN for the
  algorithms without them).

For off-policy algorithms the batch of states is a replay batch; for on-policy ones (no replay buffer) it is the
states visited in the evaluation episodes. Replay samples are drawn with the global NumPy RNG saved and restored, so
adding the callback does not change the training run.

The values go to SB3's logger under ``paper/`` (so TensorBoard shows them when enabled) and, one row per
evaluation, to ``<results_dir>/evaluations.csv``. The per-step action differences ``|a_t - a_{t-1}|`` of the first
episode of the latest evaluation go to ``<results_dir>/action_diffs.csv`` (input of the Fig. 5 heatmap).

File formats (plain CSV with a header row):

``evaluations.csv``
    ``timesteps, wall_time_s, n_episodes, mean_return, std_return, mean_ep_length, action_smoothness, ctrl_reward,
    policy_std, q_min_mean, alpha, alpha_prime, log_prob_mean`` (empty field = not available)
``action_diffs.csv``
    ``timesteps, step, d_0, ..., d_{n-1}``: row ``step = t`` holds ``|a_t,i - a_{t-1,i}|`` for ``t = 1..T-1``.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, sync_envs_normalization

from sb3_meso.common.objective import min_over_critics
from sb3_meso.evaluation_files import ACTION_DIFFS_FILE, EVALUATION_FIELDS, EVALUATIONS_FILE


def action_differences(actions: np.ndarray) -> np.ndarray:
    """
    Per-step absolute differences of consecutive actions.

    :param actions: the actions of one episode, shape ``(T, action_dim)`` (or ``(T,)``)
    :return: ``|a_t - a_{t-1}|`` for ``t = 1..T-1``, shape ``(T - 1, action_dim)``
    """
    actions = np.asarray(actions, dtype=np.float64)
    actions = actions.reshape(len(actions), -1)
    return np.abs(np.diff(actions, axis=0))


def action_smoothness(actions: np.ndarray) -> float:
    """
    The paper's action smoothness of one episode: ``mean_t mean_i |a_t,i - a_{t-1,i}|`` (lower is smoother).

    :param actions: the actions of one episode, shape ``(T, action_dim)``
    :return: the mean absolute difference of consecutive actions, NaN when ``T < 2``
    """
    diffs = action_differences(actions)
    return float(diffs.mean()) if diffs.size else math.nan


@dataclass
class EvaluationEpisodes:
    """What one evaluation's episodes gave, per episode (``visited``: the observations of every step)."""

    returns: list[float]
    lengths: list[int]
    smoothness: list[float]
    ctrl_rewards: list[float]
    actions: list[np.ndarray]
    visited: list[Any]


def _to_vec_env(env: gym.Env | VecEnv) -> VecEnv:
    if isinstance(env, VecEnv):
        if env.num_envs != 1:
            raise ValueError(f"eval_env must hold a single environment, got num_envs={env.num_envs}")
        return env
    return DummyVecEnv([lambda: Monitor(env)])


def _state_batch(model: BaseAlgorithm, batch_size: int) -> tuple[Any, th.Tensor | None] | None:
    """A replay batch ``(observations, actions)`` drawn without touching NumPy's global RNG stream, or None."""
    replay_buffer = getattr(model, "replay_buffer", None)
    if replay_buffer is None or replay_buffer.size() == 0:
        return None
    state = np.random.get_state()
    try:
        samples = replay_buffer.sample(batch_size, env=model.get_vec_normalize_env())
    finally:
        np.random.set_state(state)
    return samples.observations, samples.actions


def policy_std(model: BaseAlgorithm, observations: Any) -> float:
    """
    Mean standard deviation of the policy's Gaussian (before any tanh squashing) over a batch of states.

    :param model: an SB3 model (SAC/MeSO-style actor, or an ``ActorCriticPolicy`` such as PPO's)
    :param observations: a batch of observations as a tensor (or dict of tensors) on the model's device
    :return: the mean std over states and action dimensions; NaN for policies without a Gaussian
    """
    policy = model.policy
    with th.no_grad():
        actor = getattr(policy, "actor", None)
        if actor is not None and hasattr(actor, "get_action_dist_params"):
            mean_actions, log_std, kwargs = actor.get_action_dist_params(observations)
            dist = actor.action_dist.proba_distribution(mean_actions, log_std, **kwargs)
        elif hasattr(policy, "get_distribution"):
            dist = policy.get_distribution(observations)
        else:
            return math.nan
        normal = getattr(dist, "distribution", None)
        if not isinstance(normal, th.distributions.Normal):
            return math.nan
        return float(normal.stddev.mean().item())


def mean_q_min(model: BaseAlgorithm, observations: Any, actions: th.Tensor) -> float:
    """
    Mean over a batch of ``Qmin(s, a) = min_j Q_j(s, a)`` (twin critics; a single critic gives its own value). For a
    quantile critic (TQC's, output ``(batch, n_critics, n_quantiles)``), ``Q_j`` is the mean of critic ``j``'s quantiles.

    :param model: an SB3 model with a continuous critic (SAC, MeSO, TD3, DDPG, TQC, CrossQ)
    :param observations: batch of observations (tensor or dict of tensors) on the model's device
    :param actions: the batch's actions, as stored in the replay buffer (scaled to [-1, 1] for Box actions)
    :return: the mean of ``Qmin``; NaN when the policy has no such critic
    """
    critic = getattr(model.policy, "critic", None)
    if critic is None or not hasattr(critic, "n_critics"):
        return math.nan
    with th.no_grad():
        output = critic(observations, actions)
        q_values = output.mean(dim=2) if isinstance(output, th.Tensor) else th.cat(output, dim=1)
        return float(min_over_critics(q_values).mean().item())


def entropy_terms(model: BaseAlgorithm, observations: Any) -> tuple[float, float, float]:
    """
    The entropy terms of a max-entropy actor-critic at a batch of states: ``alpha``, the critic target's
    coefficient (MeSO's ``alpha' = alpha * alpha_prime_factor()``, Eq. 17; ``alpha`` for SAC, TQC and CrossQ), and the
    mean ``log pi(a|s)`` of actions drawn from the policy. The draw takes torch's generators' state and gives it
    back, so measuring does not change the training run.

    :param model: an SB3 model
    :param observations: a batch of observations (tensor or dict of tensors) on the model's device
    :return: the three values; NaN for a model without an entropy coefficient or a stochastic actor
    """
    actor = getattr(model.policy, "actor", None)
    log_ent_coef = getattr(model, "log_ent_coef", None)
    fixed = getattr(model, "ent_coef_tensor", None)
    if actor is None or not hasattr(actor, "action_log_prob") or (log_ent_coef is None and fixed is None):
        return math.nan, math.nan, math.nan
    with th.no_grad():
        alpha = float(th.exp(log_ent_coef).item()) if log_ent_coef is not None else float(fixed.item())  # type: ignore[union-attr]
        factor = model.alpha_prime_factor() if hasattr(model, "alpha_prime_factor") else 1.0
        cuda = [model.device] if model.device.type == "cuda" else []
        with th.random.fork_rng(devices=cuda):
            _, log_prob = actor.action_log_prob(observations)
        return alpha, alpha * factor, float(log_prob.mean().item())


def _fmt(value: float) -> str:
    return "" if value is None or (isinstance(value, float) and math.isnan(value)) else repr(float(value))


class PaperMetricsCallback(BaseCallback):
    """
    Evaluate the deterministic policy on a separate env at a fixed interval and record the paper's measures.

    :param eval_env: the evaluation environment (a single gym env, or a VecEnv holding one env). Use the same
        wrappers as for training (``VecNormalize`` statistics are synchronised from the training env).
    :param eval_freq: evaluate every ``eval_freq`` environment steps (``model.num_timesteps``, summed over envs);
        ``<= 0`` evaluates only before and after training
    :param n_eval_episodes: number of episodes per evaluation
    :param results_dir: folder for ``evaluations.csv`` and ``action_diffs.csv``; None writes no files
    :param batch_size: size of the replay batch for ``policy_std`` and ``q_min_mean`` (default: the model's
        ``batch_size``, else 256)
    :param deterministic: use deterministic actions in the evaluation episodes
    :param eval_at_start: also evaluate before the first step (timestep 0)
    :param verbose: 1 prints one line per evaluation
    """

    def __init__(
        self,
        eval_env: gym.Env | VecEnv,
        eval_freq: int = 10_000,
        n_eval_episodes: int = 5,
        results_dir: str | os.PathLike | None = None,
        batch_size: int | None = None,
        deterministic: bool = True,
        eval_at_start: bool = True,
        verbose: int = 0,
    ):
        super().__init__(verbose=verbose)
        if n_eval_episodes < 1:
            raise ValueError(f"n_eval_episodes must be >= 1, got {n_eval_episodes}")
        self.eval_env = _to_vec_env(eval_env)
        self.eval_freq = int(eval_freq)
        self.n_eval_episodes = int(n_eval_episodes)
        self.results_dir = None if results_dir is None else Path(results_dir)
        self.batch_size = batch_size
        self.deterministic = deterministic
        self.eval_at_start = eval_at_start
        self.records: list[dict[str, float]] = []
        self.last_action_diffs: np.ndarray | None = None
        self._next_eval = 0
        self._start_time = 0.0
        self._last_eval_timestep: int | None = None
        # Set by restore_checkpoint_state, applied when training starts
        self._restored_state: dict[str, Any] | None = None

    # --- SB3 hooks -------------------------------------------------------------------------------------------
    def _init_callback(self) -> None:
        if self.results_dir is not None:
            self.results_dir.mkdir(parents=True, exist_ok=True)
            with open(self.results_dir / EVALUATIONS_FILE, "w", newline="") as f:
                csv.writer(f).writerow(EVALUATION_FIELDS)

    def _on_training_start(self) -> None:
        if self._restored_state is not None:
            self._restore()
            return
        self._start_time = time.perf_counter()
        self._next_eval = self.num_timesteps + self.eval_freq if self.eval_freq > 0 else math.inf
        if self.eval_at_start:
            self.evaluate()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next_eval:
            while self._next_eval <= self.num_timesteps:
                self._next_eval += self.eval_freq
            self.evaluate()
        return True

    def _on_training_end(self) -> None:
        # May be called twice: the zoo's ExperimentManager calls its first callback's on_training_end again, from a
        # ``finally``. When training raised (a TrainingDivergedError, say), evaluating the stopped model would only
        # bury that error under the evaluation's own.
        if sys.exc_info()[1] is not None:
            return
        if self._last_eval_timestep != self.num_timesteps:
            self.evaluate()

    # --- measures -----------------------------------------------------------------------------------------
    def _run_episodes(self) -> EvaluationEpisodes:
        """Run ``n_eval_episodes`` deterministic episodes and measure each."""
        smoothness: list[float] = []
        ctrl: list[float] = []
        episode_actions: list[np.ndarray] = []
        visited: list[Any] = []
        current_actions: list[np.ndarray] = []
        current_ctrl: list[float] = []

        def record_step(locals_: dict[str, Any], _globals: dict[str, Any]) -> None:
            # Called by evaluate_policy after each step of the (single) evaluation env.
            visited.append(locals_["observations"])
            current_actions.append(np.asarray(locals_["actions"][locals_["i"]], dtype=np.float64).reshape(-1))
            if "reward_ctrl" in locals_["info"]:
                current_ctrl.append(float(locals_["info"]["reward_ctrl"]))
            if locals_["done"]:
                episode = np.stack(current_actions)
                episode_actions.append(episode)
                smoothness.append(action_smoothness(episode))
                ctrl.append(sum(current_ctrl) if current_ctrl else math.nan)
                current_actions.clear()
                current_ctrl.clear()

        # Returns and lengths as evaluate_policy reports them (Monitor's, before reward-changing wrappers).
        returns, lengths = evaluate_policy(
            self.model,
            self.eval_env,
            n_eval_episodes=self.n_eval_episodes,
            deterministic=self.deterministic,
            callback=record_step,
            return_episode_rewards=True,
            warn=False,
        )
        return EvaluationEpisodes(
            list(map(float, returns)), list(map(int, lengths)), smoothness, ctrl, episode_actions, visited
        )

    def _batch_measures(self, visited: list[Any]) -> tuple[float, ...]:
        """``policy_std``, ``q_min_mean``, ``alpha``, ``alpha_prime`` and ``log_prob_mean`` over a batch of states."""
        model = self.model
        batch_size = self.batch_size or int(getattr(model, "batch_size", 256) or 256)
        batch = _state_batch(model, batch_size)
        if batch is not None:
            observations, actions = batch
            # Evaluation mode, so that batch norm (CrossQ's) neither uses nor updates batch statistics here
            training = model.policy.training
            model.policy.set_training_mode(False)
            try:
                return (
                    policy_std(model, observations),
                    mean_q_min(model, observations, actions),
                    *entropy_terms(model, observations),
                )
            finally:
                model.policy.set_training_mode(training)
        if getattr(model, "replay_buffer", None) is not None:
            return (math.nan,) * 5  # off-policy, but nothing stored yet
        if isinstance(visited[0], dict):
            stacked: Any = {key: np.concatenate([o[key] for o in visited]) for key in visited[0]}
        else:
            stacked = np.concatenate(visited)
        observations, _ = model.policy.obs_to_tensor(stacked)
        return policy_std(model, observations), math.nan, math.nan, math.nan, math.nan

    def evaluate(self) -> dict[str, float]:
        """
        Run one evaluation now, log it and append it to the results file.

        :return: the recorded values (see ``EVALUATION_FIELDS``)
        """
        if self.model.get_vec_normalize_env() is not None:
            try:
                sync_envs_normalization(self.training_env, self.eval_env)
            except AttributeError as e:
                raise AssertionError("Training and eval env are not wrapped the same way") from e
        self.model.policy.set_training_mode(False)
        evaluation_start = time.perf_counter()
        episodes = self._run_episodes()
        returns, lengths, smoothness = episodes.returns, episodes.lengths, episodes.smoothness
        std, q_min, alpha, alpha_prime, log_prob = self._batch_measures(episodes.visited)
        ctrl_values = [c for c in episodes.ctrl_rewards if not math.isnan(c)]
        record = {
            "timesteps": int(self.num_timesteps),
            "wall_time_s": time.perf_counter() - self._start_time,
            "n_episodes": len(returns),
            "mean_return": float(np.mean(returns)),
            "std_return": float(np.std(returns)),
            "mean_ep_length": float(np.mean(lengths)),
            "action_smoothness": float(np.nanmean(smoothness)) if not np.all(np.isnan(smoothness)) else math.nan,
            "ctrl_reward": float(np.mean(ctrl_values)) if ctrl_values else math.nan,
            "policy_std": std,
            "q_min_mean": q_min,
            "alpha": alpha,
            "alpha_prime": alpha_prime,
            "log_prob_mean": log_prob,
        }
        self.records.append(record)
        self._last_eval_timestep = self.num_timesteps
        self.last_action_diffs = action_differences(episodes.actions[0])

        for key in EVALUATION_FIELDS[3:]:
            if not math.isnan(record[key]):
                self.logger.record(f"paper/{key}", record[key])
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)
        if self.verbose >= 1:
            print(
                f"Eval num_timesteps={self.num_timesteps}, return={record['mean_return']:.2f} "
                f"+/- {record['std_return']:.2f}, smoothness={record['action_smoothness']:.4f}, "
                f"evaluation took {time.perf_counter() - evaluation_start:.2f}s"
            )
        if self.results_dir is not None:
            self._write(record)
        return record

    def _write(self, record: dict[str, float]) -> None:
        self._write_evaluation_row(record)
        self._write_action_diffs(int(record["timesteps"]))

    def _write_evaluation_row(self, record: dict[str, float]) -> None:
        assert self.results_dir is not None
        with open(self.results_dir / EVALUATIONS_FILE, "a", newline="") as f:
            csv.writer(f).writerow(
                [record[k] if k in ("timesteps", "n_episodes") else _fmt(record[k]) for k in EVALUATION_FIELDS]
            )

    def _write_action_diffs(self, timesteps: int) -> None:
        assert self.results_dir is not None and self.last_action_diffs is not None
        diffs = self.last_action_diffs
        tmp = self.results_dir / (ACTION_DIFFS_FILE + ".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["timesteps", "step", *[f"d_{i}" for i in range(diffs.shape[1])]])
            for step, row in enumerate(diffs, start=1):
                writer.writerow([timesteps, step, *[repr(float(v)) for v in row]])
        os.replace(tmp, self.results_dir / ACTION_DIFFS_FILE)

    # --- exact checkpoints (sb3_meso.checkpoint) -----------------------------------------------------------
    def checkpoint_state(self) -> dict[str, Any]:
        """What an exact checkpoint keeps of this callback: the evaluations so far, the next one, the eval env."""
        from sb3_meso.checkpoint import envs_state

        return {
            "records": [dict(record) for record in self.records],
            "last_action_diffs": self.last_action_diffs,
            "next_eval": self._next_eval,
            "last_eval_timestep": self._last_eval_timestep,
            "elapsed_s": time.perf_counter() - self._start_time,
            "eval_env": envs_state(self.eval_env),
        }

    def restore_checkpoint_state(self, state: dict[str, Any]) -> None:
        """Continue from ``state`` (:meth:`checkpoint_state` of the run's callback) when training resumes."""
        self._restored_state = state

    def _restore(self) -> None:
        """At the resumed run's start: the evaluations so far (files rewritten from them), the schedule, the eval env."""
        from sb3_meso.checkpoint import set_envs_state

        state = self._restored_state
        self._restored_state = None
        self.records = [dict(record) for record in state["records"]]
        self.last_action_diffs = state["last_action_diffs"]
        self._next_eval = state["next_eval"]
        self._last_eval_timestep = state["last_eval_timestep"]
        self._start_time = time.perf_counter() - state["elapsed_s"]
        set_envs_state(self.eval_env, state["eval_env"])
        if self.results_dir is not None:
            # The files as they were at the checkpoint (``_init_callback`` has just written the header): rows that
            # the stopped run wrote after it are dropped, and the resumed run writes them again
            for record in self.records:
                self._write_evaluation_row(record)
            if self.last_action_diffs is not None and self._last_eval_timestep is not None:
                self._write_action_diffs(self._last_eval_timestep)
