"""
A grid's analysis plan, ``plan.yml`` in its results folder: the pairs, claims and thresholds its report judges, the
tests and the multiplicity family, and when the plan was fixed. ``sb3-meso report`` judges only what the plan names,
and only if the plan was fixed before the grid's first run started; everything else it prints is exploratory.

.. code-block:: yaml

    fixed_at: "2026-12-22T02:05:00+00:00"   # before the first run's started_at
    pairs: ["meso:sac", "meso-w1:sac"]
    claims: [final_return, ctrl_reward, steps_to_5000]
    thresholds: {Humanoid-v5: [5000]}
    tests: [welch, permutation]             # the report's own; a plan naming another is refused
    multiplicity: holm                      # over every planned cell of the report, at alpha
    alpha: 0.05
"""

from __future__ import annotations

import datetime
import math
from dataclasses import dataclass
from pathlib import Path

import yaml

from sb3_meso.experiments.report.stats import TEST_ALPHA

PLAN_FILE = "plan.yml"


# What the report runs: a plan that names other tests, another correction or another level cannot be honoured
REPORT_TESTS = ("welch", "permutation")


REPORT_MULTIPLICITY = "holm"


class PlanError(ValueError):
    """A ``plan.yml`` that cannot be read, or that names what the report does not do."""


@dataclass(frozen=True)
class AnalysisPlan:
    """
    :param fixed_at: when the plan was fixed (timezone-aware)
    :param pairs: the ``(algorithm, baseline)`` pairs it judges
    :param claims: the claims' measure names (``final_return``, ``steps_to_5000``, ...)
    :param thresholds: ``(env, return)`` pairs of its steps-to-threshold claims
    :param alpha: the per-cell level and the family-wise level (the report's ``TEST_ALPHA``)
    :param path: the file
    """

    fixed_at: datetime.datetime
    pairs: tuple[tuple[str, str], ...]
    claims: tuple[str, ...]
    thresholds: tuple[tuple[str, float], ...]
    alpha: float
    path: Path

    def names(self, pair: tuple[str, str], measure: str) -> bool:
        """Whether the plan judges ``measure`` for ``pair``."""
        return pair in self.pairs and measure in self.claims


def _timestamp(value: object, what: str, path: Path) -> datetime.datetime:
    if isinstance(value, datetime.datetime):
        stamp = value
    else:
        try:
            stamp = datetime.datetime.fromisoformat(str(value))
        except ValueError:
            raise PlanError(f"{path}: {what} {value!r} is not an ISO 8601 time (e.g. 2026-12-22T02:05:00+00:00)") from None
    if stamp.tzinfo is None:
        raise PlanError(f"{path}: {what} {value!r} has no time zone (add +00:00 for UTC)")
    return stamp


def read_plan(results_dir: Path) -> AnalysisPlan | None:
    """
    :param results_dir: a results folder
    :return: its plan, or None when it has no ``plan.yml``
    :raises PlanError: the file is not a plan the report can follow (named in the message)
    """
    path = Path(results_dir) / PLAN_FILE
    if not path.is_file():
        return None
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise PlanError(f"{path}: cannot be read: {error}") from None
    if not isinstance(data, dict):
        raise PlanError(f"{path}: not a mapping of plan keys")
    known = {"fixed_at", "pairs", "claims", "thresholds", "tests", "multiplicity", "alpha"}
    if unknown := sorted(set(map(str, data)) - known):
        raise PlanError(f"{path}: unknown key(s) {', '.join(unknown)}; a plan has {', '.join(sorted(known))}")
    if missing := sorted(known - {"thresholds"} - set(data)):
        raise PlanError(f"{path}: missing key(s) {', '.join(missing)}")
    pairs = []
    for item in data["pairs"] or []:
        algo, sep, baseline = str(item).partition(":")
        if not sep or not algo or not baseline:
            raise PlanError(f"{path}: pair {item!r} is not ALGO:BASELINE")
        pairs.append((algo, baseline))
    if list(data["tests"] or []) != list(REPORT_TESTS):
        raise PlanError(f"{path}: tests {data['tests']!r}: sb3-meso report runs {list(REPORT_TESTS)} (both must hold)")
    if data["multiplicity"] != REPORT_MULTIPLICITY:
        raise PlanError(
            f"{path}: multiplicity {data['multiplicity']!r}: sb3-meso report corrects with {REPORT_MULTIPLICITY!r}"
        )
    alpha = data["alpha"]
    if alpha != TEST_ALPHA or isinstance(alpha, bool):
        raise PlanError(f"{path}: alpha {alpha!r}: sb3-meso report tests at {TEST_ALPHA}")
    thresholds = []
    for env, values in (data.get("thresholds") or {}).items():
        for value in values if isinstance(values, list) else [values]:
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise PlanError(f"{path}: threshold {value!r} of {env} is not a number")
            thresholds.append((str(env), float(value)))
    claims = tuple(str(c) for c in data["claims"] or [])
    return AnalysisPlan(
        _timestamp(data["fixed_at"], "fixed_at", path), tuple(pairs), claims, tuple(thresholds), float(alpha), path
    )
