"""
Every committed grid's verdicts (per task, and across tasks) before and after a change of the report's rules, side
by side: the old verdicts from each grid's ``report.md`` at a git revision, the new ones from its current
``claims.csv``. A row across tasks has no Holm verdict ("-").

    python benchmarks/verdicts_before_after.py --before b11822a > benchmarks/results/verdicts_before_after.md

A claim the new rules no longer judge (the absolute Q spikiness) shows "-" after; one the old rules did not judge
(control cost per step) shows "-" before. Standard library only (and git).
"""

from __future__ import annotations

import argparse
import csv
import subprocess
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path("benchmarks") / "results"
GRIDS = ("short_budget", "forward_kl", "fused_update", "mid_budget", "family", "budget_100k")
# The old reports' claim texts, by the start that names their measure (the steps-to-threshold claims end in "fewer")
OLD_CLAIMS = (
    ("return at least", "final_return"),
    ("consecutive actions smoother", "action_smoothness"),
    ("control cost lower", "ctrl_reward"),
    ("policy std above", "policy_std"),
    ("Q estimates less spiky relative", "q_spikiness_relative"),
    ("Q estimates less spiky", "q_spikiness"),
)


def old_verdicts(revision: str, grid: str) -> dict[tuple[str, str, str, str], tuple[str, str]]:
    """``{(algo, baseline, env, measure): (verdict, holm)}`` of the grid's ``report.md`` at ``revision``."""
    text = subprocess.run(
        ["git", "show", f"{revision}:{(RESULTS / grid / 'report.md').as_posix()}"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    verdicts, pair = {}, None
    for line in text.splitlines():
        if line.startswith("### ") and " vs " in line:
            pair = tuple(line[4:].split(" vs "))
        elif line.startswith("## "):
            pair = None
        elif pair and line.startswith("| ") and not line.startswith(("| task", "| ---")):
            cells = [cell.strip() for cell in line.strip("|").split("|")]
            env = "across tasks" if cells[0].startswith("across ") else cells[0].split(" (")[0]
            claim = cells[1]
            measure = next((m for start, m in OLD_CLAIMS if claim.startswith(start)), None)
            if claim.startswith("steps to a return of "):
                measure = "steps_to_" + claim.split()[5]
            if measure is not None:
                verdicts[(*pair, env, measure)] = (cells[2].strip("*"), cells[3].strip("*"))
    return verdicts


def new_verdicts(grid: str) -> dict[tuple[str, str, str, str], tuple[str, str]]:
    """The same keys from the grid's current ``claims.csv``."""
    verdicts = {}
    with (ROOT / RESULTS / grid / "claims.csv").open(newline="") as file:
        for row in csv.DictReader(file):
            if row["task"] and row["measure"]:
                env = "across tasks" if row["task"].startswith("across ") else row["task"].split(" (")[0]
                verdicts[(row["algo"], row["baseline"], env, row["measure"])] = (
                    row["verdict"],
                    row["holm"],
                )
    return verdicts


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", required=True, help="the git revision of the old reports")
    args = parser.parse_args(argv)
    judged = ("holds", "contradicted", "inconclusive")
    changes: Counter[tuple[str, str]] = Counter()
    rows = []
    for grid in GRIDS:
        before, after = old_verdicts(args.before, grid), new_verdicts(grid)
        for key in sorted(set(before) | set(after)):
            old, new = before.get(key, ("-", "-")), after.get(key, ("-", "-"))
            if old[0] in judged or new[0] in judged:
                changes[(old[0], new[0])] += 1
                mark = " **changed**" if old != new else ""
                rows.append(
                    f"| {grid} | {key[0]} vs {key[1]} | {key[2]} | {key[3]} | {' / '.join(old)} | {' / '.join(new)}{mark} |"
                )
    print(f"Verdicts of the committed grids, before (`report.md` at `{args.before}`) and after (`claims.csv`).")
    print("Each cell: plain verdict / Holm-corrected verdict.\n")
    print("| plain verdict before | plain verdict after | cells |\n| --- | --- | ---: |")
    for (old, new), count in sorted(changes.items()):
        print(f"| {old} | {new} | {count} |")
    print("\n| grid | pair | task | measure | before | after |\n| --- | --- | --- | --- | --- | --- |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
