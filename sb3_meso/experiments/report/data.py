"""
The report's numbers as data: ``report.json``, which ``sb3-meso report`` writes beside ``report.md``. It holds the
summary table's rows and the claims tables' rows with their numbers unrounded (a missing number is ``null``), and
how many runs the report read. This module needs the standard library only, so that a script without pandas (such
as ``benchmarks/at_a_glance.py``) reads a report's numbers through :func:`read_report_data` instead of its Markdown.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPORT_DATA_FILE = "report.json"


# The layout of report.json: a reader refuses any other (a change of its keys changes it)
REPORT_DATA_FORMAT = 1


class ReportDataError(ValueError):
    """A folder's ``report.json`` is missing, unreadable, or not of this format."""


@dataclass(frozen=True)
class ReportData:
    """
    A report's numbers.

    :param summary: the summary table's rows (the columns of ``summary.csv``), in its order
    :param claims: the claims tables' rows (the columns of ``claims.csv``, and for the rows across tasks the
        probability of improvement ``probability`` with its 95% CI ``probability_low`` and ``probability_high``), in
        their order; a pair without runs is one row whose verdict is ``no claims table``
    :param runs: how many runs the report read: ``finished``, ``paused``, ``failed`` and ``left_out`` (incomplete,
        damaged, of mixed cells, or stopped before the stage)
    """

    summary: tuple[Mapping[str, Any], ...]
    claims: tuple[Mapping[str, Any], ...]
    runs: Mapping[str, int]

    def to_json(self) -> bytes:
        """The data as ``report.json``'s content: numbers as Python writes them (unrounded), NaN as ``null``."""
        data = {
            "format": REPORT_DATA_FORMAT,
            "runs": dict(self.runs),
            "summary": [_finite(row) for row in self.summary],
            "claims": [_finite(row) for row in self.claims],
        }
        return (json.dumps(data, indent=1, allow_nan=False, default=_plain) + "\n").encode()


def _finite(row: Mapping[str, Any]) -> dict[str, Any]:
    # JSON has no NaN: a number that is missing (or infinite) is null
    return {key: None if isinstance(value, float) and not math.isfinite(value) else value for key, value in row.items()}


def _plain(value: Any) -> Any:
    """A NumPy scalar (a DataFrame's cell) as the Python number or bool it holds."""
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not a number of a report")


def read_report_data(folder: str | os.PathLike) -> ReportData:
    """
    The numbers of the report in ``folder``.

    :param folder: the folder ``sb3-meso report`` wrote into
    :raises ReportDataError: naming the file and the fix, when it is missing, not JSON, or of another format
    """
    path = Path(folder) / REPORT_DATA_FILE
    fix = f"regenerate it: sb3-meso report {folder}"
    try:
        data = json.loads(path.read_text())
    except OSError as error:
        raise ReportDataError(f"{path}: cannot be read ({error.strerror or error}); {fix}") from None
    except ValueError as error:
        raise ReportDataError(f"{path}: not valid JSON ({error}); {fix}") from None
    if not isinstance(data, dict) or data.get("format") != REPORT_DATA_FORMAT:
        found = data.get("format") if isinstance(data, dict) else None
        raise ReportDataError(f"{path}: format {found!r}, not {REPORT_DATA_FORMAT}; {fix}")
    return ReportData(tuple(data["summary"]), tuple(data["claims"]), data["runs"])


def across_tasks(data: ReportData, measure: str) -> list[Mapping[str, Any]]:
    """
    The rows of the claims tables across tasks of one measure (one per claims pair), and the rows of the pairs
    without runs.

    :param data: a report's numbers
    :param measure: a claim's measure (``final_return``, ...)
    """
    return [
        row
        for row in data.claims
        if row["verdict"] == "no claims table" or (str(row["task"]).startswith("across ") and row["measure"] == measure)
    ]


def task_steps(rows: Sequence[Mapping[str, Any]]) -> dict[str, tuple[int, int]]:
    """
    Each task's steps in a summary table: the fewest steps any of its rows was read at (PPO completes its last
    rollout past the others), and the shortest schedule (a row's budget, ``schedule``; its steps in tables written
    before the column existed).

    :param rows: :attr:`ReportData.summary`
    :return: ``{task: (steps, schedule)}``
    """
    steps: dict[str, tuple[int, int]] = {}
    for row in rows:
        read, schedule = int(row["timesteps"]), int(row.get("schedule") or row["timesteps"])
        before = steps.get(row["env"], (read, schedule))
        steps[row["env"]] = (min(read, before[0]), min(schedule, before[1]))
    return steps
