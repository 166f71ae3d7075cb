"""
The evidence at a glance: a short table of the committed grids' verdicts across tasks, written into README.md
between the lines ``<!-- at-a-glance:start -->`` and ``<!-- at-a-glance:end -->``.

    python benchmarks/at_a_glance.py           # rewrite README.md's block
    python benchmarks/at_a_glance.py --check   # exit 1 if README.md's block is not what it would write

It reads each grid's committed ``report.json`` (the report's numbers as data, which ``sb3-meso report`` writes:
the claims rows across tasks, computed with rliable, the pairs without runs, and the summary table's steps) through
:func:`sb3_meso.experiments.report.data.read_report_data`, so it needs no training and no install: the standard
library only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
# Run as a script from anywhere, without an install: the package's reader of report.json needs the standard library only
sys.path.insert(0, str(ROOT))

from sb3_meso.experiments.report.data import ReportData, across_tasks, read_report_data, task_steps  # noqa: E402

README = ROOT / "README.md"
RESULTS = Path("benchmarks") / "results"
# The committed grids whose reports have the section across tasks, in the order of the README
GRIDS = ("short_budget", "forward_kl", "mid_budget", "family", "budget_100k")
PAPER_STEPS = 1_000_000
START, END = "<!-- at-a-glance:start -->", "<!-- at-a-glance:end -->"
RETURN_MEASURE = "final_return"


def budget(data: ReportData) -> tuple[str, int]:
    """
    :param data: a grid's report's numbers
    :return: the steps its runs were read at, as a share of the paper's 1M steps, and the schedule they ran on
        (``0.5-0.8% (5k-8k steps), each its own schedule``: each task's steps are the fewest any algorithm ran on
        it, since PPO completes its last rollout past them; a run's schedule is its budget ``n_timesteps``, over
        which alpha' anneals), and its number of tasks
    """
    per_task = task_steps(data.summary)
    steps = [read for read, _ in per_task.values()]

    def share(n: int) -> str:
        return f"{100 * n / PAPER_STEPS:g}"

    def thousands(n: int) -> str:
        return f"{n / 1000:g}k" if n < PAPER_STEPS else f"{n / PAPER_STEPS:g}M"

    def span(values: list[int], text: Any) -> str:
        low, high = min(values), max(values)
        return text(low) if low == high else f"{text(low)}-{text(high)}"

    read = f"{span(steps, share)}% ({span(steps, thousands)} steps)"
    if all(read >= schedule for read, schedule in per_task.values()):
        return f"{read}, each its own schedule", len(per_task)
    schedules = [schedule for _, schedule in per_task.values()]
    return f"{read} of a {span(schedules, thousands)}-step schedule", len(per_task)


def return_verdicts(data: ReportData) -> list[str]:
    """
    :param data: a grid's report's numbers
    :return: per claims pair, its probability of improvement on final return across tasks with its CI and verdict
        (``P(meso > sac) = 0.520 [0.300, 0.740]: **inconclusive**``), or why it has none (``meso vs td3: no finished
        runs of `td3```)
    """
    verdicts = []
    for row in across_tasks(data, RETURN_MEASURE):
        if row["verdict"] == "no claims table":
            verdicts.append(f"`{row['algo']}` vs `{row['baseline']}`: {row['numbers']}")
        elif row["probability"] is None:
            verdicts.append(f"{row['numbers']}: **{row['verdict']}**")
        else:
            low, high = row["probability_low"], row["probability_high"]
            ci = f" [{low:.3f}, {high:.3f}]" if low is not None else ""
            # The return claim is that A's is higher
            verdicts.append(f"P({row['algo']} > {row['baseline']}) = {row['probability']:.3f}{ci}: **{row['verdict']}**")
    return verdicts


def block() -> str:
    """The Markdown between the markers."""
    lines = [
        "**The evidence at a glance** (written by `benchmarks/at_a_glance.py` from the committed reports): for each "
        "claims pair, the probability that a run of the first algorithm ends above a run of the second on a task, "
        "averaged over the grid's tasks, with its 95% stratified-bootstrap CI over seeds (rliable) and its verdict "
        "(holds only when its CI at the Bonferroni level over the report's rows across tasks lies above 0.5 under each "
        "of 5 bootstrap seeds; see [`docs/statistics.md`](docs/statistics.md)). A run's "
        "schedule is the budget its alpha' anneals over: a grid whose runs are each their own schedule ran shorter "
        "runs than the paper's 1M, not the paper's runs stopped early.",
        "",
        "| grid | steps (share of the paper's 1M) and schedule | tasks | P(A > B) on final return across tasks [95% CI]: "
        "verdict |",
        "| --- | --- | ---: | --- |",
    ]
    for grid in GRIDS:
        folder = RESULTS / grid
        data = read_report_data(ROOT / folder)
        share, tasks = budget(data)
        verdicts = return_verdicts(data) or ["no claims pair"]
        lines.append(f"| [`{grid}`]({folder.as_posix()}/) | {share} | {tasks} | {'<br>'.join(verdicts)} |")
    return "\n".join(lines)


def with_block(readme: str, content: str) -> str:
    """
    :param readme: README.md's text
    :param content: the block
    :return: the text with everything between the two markers replaced by ``content``
    :raises SystemExit: when the markers are missing, repeated or out of order
    """
    if readme.count(START) != 1 or readme.count(END) != 1 or readme.index(START) > readme.index(END):
        raise SystemExit(f"at_a_glance: {README.name} needs one line {START} and, after it, one line {END}")
    head, rest = readme.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{content}\n{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if README.md's block differs; write nothing")
    args = parser.parse_args(argv)
    readme = README.read_text()
    updated = with_block(readme, block())
    if args.check:
        if updated != readme:
            print(f"at_a_glance: {README.name}'s block is out of date: run python benchmarks/at_a_glance.py", file=sys.stderr)
            return 1
        return 0
    if updated != readme:
        README.write_text(updated)
    return 0


if __name__ == "__main__":
    sys.exit(main())
