"""
The claims table of one pair of algorithms at several budgets, side by side: each verdict as ``sb3-meso report``
gives it, from each results folder's raw run files, on the tasks that all the folders share.

    python benchmarks/verdicts_by_budget.py --folders 30k=benchmarks/results/mid_budget \\
        100k=benchmarks/results/budget_100k --pair meso:sac --envs Hopper-v5 HalfCheetah-v5

Each folder's runs are read and checked by the report's own loader (layout, integrity records, budgets, one
configuration per cell), and each verdict comes from the report's own functions, restricted to ``--envs``: the
per-task verdicts are those of each folder's ``report.md``; the rows across tasks are computed over ``--envs`` only,
so they differ from a report's own when that report spans more tasks. The runs a folder leaves out (incomplete,
damaged or mixed) are listed under the table.
"""

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_meso.experiments.report.claims import CLAIMS, claim_rows, comparisons
from sb3_meso.experiments.report.runs import load_runs


def claim_verdicts(
    folder: Path, algo: str, baseline: str, envs: Sequence[str]
) -> tuple[dict[tuple[str, str], tuple[str, str, str]], list[str]]:
    """
    ``algo`` against ``baseline`` in ``folder``, on ``envs``.

    :return: ``{(task, claim): (steps, verdict, numbers)}`` (task: an env id, or ``"across tasks"``), and what the
        folder left out, one line each
    """
    runs, failed, left_out = load_runs(folder)
    runs = [run for run in runs if run.env_id in envs and not run.did_not_train]
    missing = [
        f"{env}/{name}"
        for env in envs
        for name in (algo, baseline)
        if not any(run.env_id == env and run.algo == name for run in runs)
    ]
    if missing:
        raise SystemExit(f"{folder}: no finished runs of {', '.join(missing)}")
    rows, totals = claim_rows(runs, algo, baseline, comparisons(runs))
    verdicts = {}
    for row in rows:
        env, _, steps = row.task.partition(" (")
        verdicts[(env, row.claim.text)] = (steps.removesuffix(" steps)"), row.verdict, row.numbers)
    for row in totals:
        verdicts[("across tasks", row.claim.text)] = ("", row.verdict, row.numbers)
    notes = [f"{path}: {'; '.join(problems)}" for path, problems in left_out if any(env in str(path) for env in envs)]
    notes += [f"{run.path}: failed" for run in failed if run.env_id in envs]
    return verdicts, notes


def side_by_side(folders: dict[str, Path], algo: str, baseline: str, envs: Sequence[str]) -> list[str]:
    """The Markdown table (one row per task and claim, one verdict and its numbers per folder) and its notes."""
    results: dict[str, Any] = {label: claim_verdicts(path, algo, baseline, envs) for label, path in folders.items()}
    header = "| task | claim | " + " | ".join(f"{label}: verdict | {label}: numbers" for label in folders) + " |"
    lines = [header, "|" + " --- |" * (2 + 2 * len(folders))]
    for task in [*envs, "across tasks"]:
        for claim in CLAIMS:
            cells = []
            for label in folders:
                steps, verdict, numbers = results[label][0].get((task, claim.text), ("", "n/a", "not measured"))
                cells += [f"**{verdict}**" + (f" ({steps} steps)" if steps else ""), numbers]
            task_text = f"across {len(envs)} tasks" if task == "across tasks" else task
            lines.append(f"| {task_text} | {claim.text} | " + " | ".join(cells) + " |")
    for label, (_, notes) in results.items():
        lines.append("")
        lines.append(f"{label} ({folders[label]}): " + ("nothing left out" if not notes else f"{len(notes)} left out:"))
        lines += [f"- {note}" for note in notes]
    return lines


def _label_and_path(text: str) -> tuple[str, Path]:
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"expected LABEL=FOLDER, got {text!r}")
    return label, Path(path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--folders", nargs="+", type=_label_and_path, required=True, help="LABEL=FOLDER, in order")
    parser.add_argument("--pair", required=True, help="ALGO:BASELINE, as in `sb3-meso report --claims`")
    parser.add_argument("--envs", nargs="+", required=True, help="the tasks to compare (all folders must have them)")
    parser.add_argument("--out", type=Path, help="also write the table to this file")
    args = parser.parse_args(argv)
    algo, sep, baseline = args.pair.partition(":")
    if not sep or not algo or not baseline:
        parser.error(f"--pair: expected ALGO:BASELINE, got {args.pair!r}")
    folders = dict(args.folders)
    for label, path in folders.items():
        if not path.is_dir():
            parser.error(f"--folders: {label}={path} is not a folder")
    lines = side_by_side(folders, algo, baseline, args.envs)
    text = "\n".join(lines) + "\n"
    sys.stdout.write(text)
    if args.out is not None:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
