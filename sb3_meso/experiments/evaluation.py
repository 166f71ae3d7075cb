"""
Each env's evaluation schedule, the same for every algorithm, kept to a share of the training steps where it is not
given (:func:`plan_evaluations`), and the warnings where a given one costs more.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

from sb3_meso.experiments.arguments import parse_per_env

DEFAULT_EVAL_FREQ = 10_000


# Evaluations per run when --eval-freq is not given and its default exceeds a budget
EVALUATIONS_PER_SHORT_RUN = 20


DEFAULT_N_EVAL_EPISODES = 5


# An automatic evaluation schedule costs at most this share of a run's training steps, each evaluation episode
# counted at the env's step limit (its most)
MAX_EVAL_SHARE = 0.25


# Evaluations (step 0 and the end included) an automatic schedule keeps before it runs fewer episodes per evaluation
MIN_EVALUATIONS = 5


@dataclasses.dataclass(frozen=True)
class EvaluationPlan:
    """
    When the runs of one env are evaluated, the same for every algorithm and variant of the grid.

    :param eval_freq: environment steps between evaluations (after the one at step 0; one more at the end)
    :param n_eval_episodes: episodes per evaluation
    :param budget: the shortest training budget of the env's runs (0: not known)
    :param episode_steps: the env's step limit, what an evaluation episode costs at most (``None``: no limit)
    :param chosen: what was chosen automatically: ``"eval_freq"``, ``"n_eval_episodes"``, both or neither
    :param budgets_differ: the env's runs have budgets longer than ``budget`` too (evaluated at the same steps,
        up to their own end)
    """

    eval_freq: int
    n_eval_episodes: int
    budget: int
    episode_steps: int | None
    chosen: frozenset[str] = frozenset()
    budgets_differ: bool = False

    @property
    def n_evaluations(self) -> int:
        """Evaluations of a run of ``budget`` steps: at step 0, every ``eval_freq`` steps, and at the end."""
        return 1 + math.ceil(self.budget / self.eval_freq) if self.budget else 0

    @property
    def eval_steps(self) -> int | None:
        """Environment steps the evaluations take at most (``None``: not known)."""
        if not self.budget or not self.episode_steps:
            return None
        return self.n_evaluations * self.n_eval_episodes * self.episode_steps

    @property
    def share(self) -> float | None:
        """``eval_steps`` over the training steps (``None``: not known)."""
        return None if self.eval_steps is None else self.eval_steps / self.budget

    def describe(self, env_id: str) -> str:
        """:return: one line: the schedule, its cost and share, and how it was chosen."""
        if self.chosen and self.share is not None and self.share > MAX_EVAL_SHARE:
            # even the fewest evaluations (at step 0 and the end, one episode) cost more on so short a budget
            how = f"{' and '.join(sorted(self.chosen))} chosen as the least evaluation, still above {MAX_EVAL_SHARE:.0%}"
        elif self.chosen:
            how = f"{' and '.join(sorted(self.chosen))} chosen to keep evaluation to at most {MAX_EVAL_SHARE:.0%}"
        else:
            how = "`eval_freq` and `n_eval_episodes` as given"
        episodes = f"{self.n_eval_episodes} episode{'s' if self.n_eval_episodes != 1 else ''}"
        line = f"evaluation on {env_id}: every {self.eval_freq} steps, {episodes} each"
        if self.eval_steps is None:
            unknown = "the env has no step limit" if self.budget else "the budget is the zoo's, not known here"
            return f"{line} ({how}; its cost is not known: {unknown})"
        return (
            f"{line}: {self.n_evaluations} evaluations, at most {self.eval_steps} env steps, {self.share:.0%} of the "
            f"{self.budget} training steps{' of its shortest run' if self.budgets_differ else ''} ({how})"
        )


def _round_interval(minimum: int, multiple: int) -> int:
    """The smallest interval >= ``minimum`` with two significant digits that is a multiple of ``multiple``."""
    magnitude = 10 ** max(0, len(str(minimum)) - 2)
    step = math.lcm(magnitude, multiple)
    return -(-minimum // step) * step


def plan_evaluations(
    eval_freq: Sequence[str] | None,
    n_eval_episodes: int | None,
    envs: Sequence[str],
    budgets: dict[str, int],
    episode_steps: dict[str, int | None],
    n_envs: dict[str, dict[str, int]] | None = None,
) -> dict[str, EvaluationPlan]:
    """
    The evaluation schedule of each env, the same for all its runs: what is given (``--eval-freq``,
    ``--n-eval-episodes``) is used as given; what is not is chosen so that evaluation costs at most
    ``MAX_EVAL_SHARE`` (25%) of the training steps, each episode counted at the env's step limit:

    - the interval: ``DEFAULT_EVAL_FREQ``, or about ``EVALUATIONS_PER_SHORT_RUN`` evaluations on a shorter budget,
      made longer where that costs more than the share (a round number, and a multiple of the ``n_envs`` of the
      env's runs, so that each algorithm is evaluated at the same steps);
    - the episodes: ``DEFAULT_N_EVAL_EPISODES``, fewer (down to 1) where fewer than ``MIN_EVALUATIONS``
      evaluations would fit the share.

    On a budget too short for even one episode at the start and one at the end within the share, the schedule is
    those two evaluations of one episode.

    :param eval_freq: ``--eval-freq`` items (``None``: not given)
    :param n_eval_episodes: ``--n-eval-episodes`` (``None``: not given)
    :param envs: the grid's environments
    :param budgets: the shortest training budget of each env's runs (0: not known)
    :param episode_steps: each env's step limit (``None``: none)
    :param n_envs: ``{env: {algorithm or variant: n_envs}}`` of the grid's runs (default: 1 each)
    :return: ``{env: plan}``
    :raises GridError: an ``--eval-freq`` item is not ``N`` or ``ENV=N``
    """
    parsed = parse_per_env(eval_freq, envs, DEFAULT_EVAL_FREQ, "eval_freq", minimum=1)
    # an item N gives every env its interval, ENV=N one env
    named = {item.rpartition("=")[0] for item in eval_freq or ()}
    given = {env: parsed[env] for env in envs if "" in named or env in named}
    plans = {}
    for env in envs:
        budget, limit = budgets.get(env, 0), episode_steps.get(env)
        multiple = math.lcm(1, *(n_envs or {}).get(env, {}).values())
        episodes = n_eval_episodes or DEFAULT_N_EVAL_EPISODES
        if env in given:
            freq = given[env]
        elif budget and budget < DEFAULT_EVAL_FREQ:
            freq = _round_interval(max(1, budget // EVALUATIONS_PER_SHORT_RUN), multiple)
        else:
            freq = _round_interval(DEFAULT_EVAL_FREQ, multiple)
        chosen = {name for name, value in (("eval_freq", env in given), ("n_eval_episodes", n_eval_episodes)) if not value}
        plan = EvaluationPlan(freq, episodes, budget, limit)
        if chosen and budget and limit and plan.share is not None and plan.share > MAX_EVAL_SHARE:
            allowed = int(MAX_EVAL_SHARE * budget) // limit  # evaluation episodes within the share
            if "eval_freq" in chosen:
                if "n_eval_episodes" in chosen:
                    episodes = max(1, min(episodes, allowed // MIN_EVALUATIONS))
                most = allowed // episodes  # evaluations within the share
                freq = budget if most <= 2 else min(budget, _round_interval(math.ceil(budget / (most - 1)), multiple))
            else:
                episodes = max(1, min(episodes, allowed // plan.n_evaluations))
        plans[env] = EvaluationPlan(freq, episodes, budget, limit, frozenset(chosen))
    return plans


def evaluation_warnings(plans: dict[str, EvaluationPlan], n_envs: dict[str, dict[str, int]] | None = None) -> list[str]:
    """
    What is unusual about an evaluation schedule: evaluation costing more than ``MAX_EVAL_SHARE`` of the training
    steps, an interval longer than the budget, or one that a run stepping several envs at once cannot meet exactly.

    :param plans: the schedules (:func:`plan_evaluations`)
    :param n_envs: ``{env: {algorithm or variant: n_envs}}`` of the grid's runs
    :return: one message per problem
    """
    warnings = []
    for env, plan in plans.items():
        if plan.share is not None and plan.share > MAX_EVAL_SHARE:
            if plan.chosen:
                why = "even one episode at the start and one at the end cost more on so short a budget"
            else:
                why = "fewer episodes (`n_eval_episodes`) or a longer interval (`eval_freq`) cost less"
            warnings.append(
                f"evaluation on {env} costs {plan.share:.0%} of the {plan.budget} training steps, above "
                f"{MAX_EVAL_SHARE:.0%}: {why}"
            )
        if plan.budget and plan.eval_freq > plan.budget:
            warnings.append(
                f"`eval_freq` {plan.eval_freq} exceeds the {plan.budget}-step budget of {env}: only the evaluations at "
                "the start and the final one"
            )
        for label, count in sorted((n_envs or {}).get(env, {}).items()):
            if count > 1 and plan.eval_freq % count:
                warnings.append(
                    f"`eval_freq` {plan.eval_freq} on {env} is not a multiple of n_envs {count} of {label}, which steps "
                    f"{count} envs at once: {label} is evaluated at its first step at or after each multiple of "
                    f"{plan.eval_freq}, the others at the multiple"
                )
    return warnings


def episode_step_limits(envs: Sequence[str]) -> dict[str, int | None]:
    """
    :param envs: registered environment ids
    :return: each env's step limit (its registration's ``max_episode_steps``; ``None``: none)
    """
    import gymnasium as gym

    return {env: gym.spec(env).max_episode_steps for env in envs}
