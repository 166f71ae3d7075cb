"""
``sb3-meso report``'s command line: its options, checked, and the exit status. The report itself is
:func:`~sb3_meso.experiments.report.build.write_report`, whose :class:`~sb3_meso.experiments.report.build.ReportError`
becomes a one-line message here.
"""

from __future__ import annotations

import argparse
import math
import sys

from sb3_meso.experiments.arguments import as_options
from sb3_meso.experiments.report.build import ReportError, write_report


def main(argv: list[str] | None = None) -> None:
    """
    Entry point of ``sb3-meso report`` / ``python -m sb3_meso.experiments.report``.

    :param argv: command-line arguments (default: ``sys.argv[1:]``)
    """
    parser = argparse.ArgumentParser(prog="sb3-meso report", description="Markdown report and figures of a compare grid.")
    parser.add_argument("results_dir", help="the folder `sb3-meso compare` wrote")
    parser.add_argument("--output-dir", default=None, help="where to write report.md and figures/ (default: RESULTS_DIR)")
    parser.add_argument(
        "--claims",
        nargs="+",
        default=None,
        metavar="ALGO:BASELINE",
        help="pairs whose claims table to write (default: the pairs of RESULTS_DIR/plan.yml, else meso:sac); names as "
        "in the report, variants included; a pair or claim the plan does not name is exploratory",
    )
    parser.add_argument(
        "--at",
        type=int,
        default=None,
        metavar="STEP",
        help="judge every run at this step of its schedule, on its evaluations up to it; runs that stopped before it "
        "are left out and listed (default: each cell at the largest step all of its runs reached)",
    )
    parser.add_argument(
        "--threshold",
        nargs="+",
        action="extend",
        default=[],
        metavar="ENV=RETURN",
        help="also judge the steps to a mean evaluation return on a task (e.g. Humanoid-v5=5000; repeatable): a run "
        "that did not reach it counts at its next evaluation, after every run that did",
    )
    parser.add_argument(
        "--strict",
        action="store_true",
        help="exit with status 1 if any run is incomplete or damaged, or a cell mixes settings (left out either way)",
    )
    args = parser.parse_args(argv)
    pairs: list[tuple[str, str]] = []
    for item in args.claims or []:
        algo, sep, baseline = item.partition(":")
        if not sep or not algo or not baseline:
            parser.error(f"--claims: {item!r} is not ALGO:BASELINE")
        pairs.append((algo, baseline))
    if args.at is not None and args.at < 0:
        parser.error(f"--at must be a step >= 0, got {args.at}")
    thresholds = []
    for item in args.threshold:
        env, sep, value = item.rpartition("=")
        try:
            threshold = float(value)
        except ValueError:
            threshold = math.nan
        if not sep or not env or not math.isfinite(threshold):
            parser.error(f"--threshold: {item!r} is not ENV=RETURN (a number)")
        thresholds.append((env, threshold))
    try:
        report, incomplete = write_report(
            args.results_dir, args.output_dir, pairs if args.claims is not None else None, args.at, thresholds
        )
    except ReportError as error:
        # The library names its settings by field (`threshold`): shown here by their options (--threshold)
        options = {action.dest: action.option_strings[0] for action in parser._actions if action.option_strings}
        raise SystemExit(f"sb3-meso report: {as_options(str(error), options)} (nothing was written)") from None
    except OSError as error:
        # An output folder that is a file, below a file or read-only: one line, as for an unusable results folder
        output = args.output_dir or args.results_dir
        raise SystemExit(f"sb3-meso report: cannot write the report into {output} ({error})") from None
    for path, problems in incomplete:
        print(f"left out {path}: {'; '.join(problems)}", file=sys.stderr)
    print(f"wrote {report}")
    if incomplete and args.strict:
        sys.exit(1)
