"""
``sb3-meso compare``: train a grid of algorithms x environments x seeds with the paper's metrics.

Each run uses the hyperparameters the RL Zoo would use (``meso`` from our ``meso.yml``, every other algorithm from
the zoo's own file), goes through the zoo's ``ExperimentManager`` and records
:class:`~sb3_meso.callbacks.PaperMetricsCallback`'s measures. Runs execute in parallel worker processes (default:
one per core, torch threads split between them) or on a dask cluster (``--backend dask --scheduler-address``).

The results folder belongs to one ``compare`` process at a time (a lock), and goes through
:mod:`sb3_meso.experiments.store`. Every argument is checked before any run starts. Each local run is a process of
its own, which dies with ``compare``: a run that crashes or is killed is that run's failure alone, recorded with its
log and exit signal. The grid is resumable: a finished run whose files match its integrity record is never redone, a
run that was interrupted (only its ``.partial`` folder exists) or whose files are damaged starts again from scratch,
and a run that failed is reported at the end and tried again by the next invocation.

Every algorithm of an env trains one budget: the given ``--n-timesteps``, or the largest of the zoo's budgets among
the env's algorithms, rounded up to whole rollouts (:mod:`~sb3_meso.experiments.budgets`); the log names each
algorithm whose zoo budget differs. Before any run starts, the grid's estimated compute is printed
(:mod:`~sb3_meso.experiments.cost`), and a grid estimated above an hour runs only with ``--yes`` (or when the user
says so at a terminal). Library messages name settings by their fields (`` `n_timesteps` ``); this command shows
its options in their place.

Before any run starts, a run that cannot train within its budget (``learning_starts`` at or above it, a rollout
longer than it) is refused unless ``--allow-untrained``, and so is a budget that is not a whole number of a run's
rollouts (SB3 would train past it); each env gets one evaluation schedule for every algorithm, which, where not
given, costs at most 25% of the training steps (:func:`~sb3_meso.experiments.grid.plan_grid`).

Example (12288 steps: three of PPO's 4 x 1024-step rollouts on Pendulum-v1; the zoo's TD3 starts learning at 10000)::

    sb3-meso compare --algos meso sac td3 ppo --envs Pendulum-v1 --seeds 0 1 2 --n-timesteps 12288 \\
        --hyperparams td3:learning_starts=1000 --results-dir benchmarks/results/my-grid
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from typing import NoReturn

from rich.console import Console
from rich.markup import escape

from sb3_meso.experiments.arguments import (
    GridError,
    as_options,
    check_counts,
    parse_algo_seeds,
    parse_hyperparams,
    parse_per_env,
    parse_variants,
)
from sb3_meso.experiments.backends import DASK_CHECKPOINTS_DIR, BackendUnavailable, available_cores, run_grid
from sb3_meso.experiments.cost import GridCost, grid_cost
from sb3_meso.experiments.evaluation import (
    DEFAULT_EVAL_FREQ,
    DEFAULT_N_EVAL_EPISODES,
    EVALUATIONS_PER_SHORT_RUN,
    MAX_EVAL_SHARE,
    MIN_EVALUATIONS,
)
from sb3_meso.experiments.grid import (
    DEFAULT_ALGOS,
    DEFAULT_CHECKPOINT_FREQ,
    DEFAULT_ENVS,
    build_grid,
    plan_grid,
    unrunnable_here,
    validate_grid,
)
from sb3_meso.experiments.spec import RunSpec
from sb3_meso.experiments.store import ResultsFolderBusy, ResultsFolderUnusable, ResultsStore

# A grid estimated to take longer than this runs only with --yes (or when the user says so at a terminal)
CONFIRM_ABOVE_S = 3600.0


def make_parser() -> argparse.ArgumentParser:
    """:return: the command-line parser of ``sb3-meso compare``."""
    parser = argparse.ArgumentParser(
        prog="sb3-meso compare",
        description="Train algorithms x envs x seeds with the zoo's hyperparameters and record the paper's metrics.",
    )
    parser.add_argument(
        "--algos",
        nargs="+",
        default=list(DEFAULT_ALGOS),
        help="zoo algorithm names: rl_zoo3's (sac, td3, ppo, tqc, crossq, ...) and meso, meso_tqc, meso_crossq "
        "(default: %(default)s)",
    )
    parser.add_argument("--envs", nargs="+", default=list(DEFAULT_ENVS), help="environment ids (default: %(default)s)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds (default: %(default)s)")
    parser.add_argument(
        "--algo-seeds", nargs="+", metavar="ALGO=S1,S2", help="seeds for one algorithm instead of --seeds, e.g. td3=0,1,2"
    )
    parser.add_argument(
        "--n-timesteps",
        nargs="+",
        metavar="N|ENV=N",
        help="training steps, for every env (N) or one env (ENV=N); default: the zoo's n_timesteps for each env",
    )
    parser.add_argument(
        "--until",
        type=int,
        default=None,
        metavar="STEP",
        help="take each run to this step of its budget and pause it there with an exact checkpoint, keeping the "
        "schedule of the whole budget (alpha', learning-rate schedules): --n-timesteps 1000000 --until 200000 is the "
        "1M run stopped at 200000; the same command with a later --until, or without, continues each paused run from "
        "its checkpoint, bit for bit as if it never paused (default: run to the budget)",
    )
    parser.add_argument(
        "--eval-freq",
        nargs="+",
        metavar="N|ENV=N",
        help=f"evaluation interval in env steps, the same for every algorithm (default: {DEFAULT_EVAL_FREQ}, or about "
        f"{EVALUATIONS_PER_SHORT_RUN} evaluations on a shorter budget, made longer where evaluation would cost more than "
        f"{MAX_EVAL_SHARE:.0%}% of the training steps, each episode counted at the env's step limit)",
    )
    parser.add_argument(
        "--n-eval-episodes",
        type=int,
        default=None,
        help=f"episodes per evaluation (default: {DEFAULT_N_EVAL_EPISODES}, fewer, down to 1, where fewer than "
        f"{MIN_EVALUATIONS} evaluations would fit in {MAX_EVAL_SHARE:.0%}% of the training steps); given values are used "
        "as given, and the log says what evaluation costs",
    )
    parser.add_argument(
        "--hyperparams",
        nargs="+",
        metavar="ALGO:KEY=VALUE",
        help="override a zoo hyperparameter for one algorithm, e.g. td3:learning_starts=1000 (value read as YAML)",
    )
    parser.add_argument(
        "--variant",
        dest="variants",
        nargs="+",
        metavar="NAME=ALGO:KEY=VALUE",
        help="also run a variant NAME of ALGO with KEY changed, e.g. meso-pathwise=meso:forward_kl_gradient=pathwise "
        "(repeat with the same NAME to change several keys); it has ALGO's --hyperparams plus its own",
    )
    parser.add_argument(
        "--allow-untrained",
        action="store_true",
        help="run the runs that cannot train within their budget (an off-policy learning_starts at or above it, a "
        "rollout longer than it), which are otherwise refused before any run starts",
    )
    parser.add_argument(
        "--yes",
        action="store_true",
        help=f"run a grid whose estimated time (printed before any run) is above {CONFIRM_ABOVE_S / 3600:g} h without "
        "asking (without a terminal, or with CI=true, such a grid is otherwise refused)",
    )
    parser.add_argument("--results-dir", default="benchmarks/results/grid", help="output folder (default: %(default)s)")
    parser.add_argument("--n-workers", type=int, default=None, help="parallel runs (default: one per core)")
    parser.add_argument(
        "--n-threads", type=int, default=None, help="torch threads per run (default: cores // workers, at least 1)"
    )
    parser.add_argument("--backend", choices=["local", "dask"], default="local", help="where runs execute (default: local)")
    parser.add_argument(
        "--scheduler-address", default=None, help="dask scheduler, e.g. tcp://10.0.0.1:8786 (default: start a LocalCluster)"
    )
    parser.add_argument("--no-save-models", action="store_true", help="do not save the trained models")
    parser.add_argument("--tensorboard", action="store_true", help="also write TensorBoard logs (run folder tb/)")
    parser.add_argument("--device", default="auto", help="torch device (default: %(default)s)")
    parser.add_argument(
        "--checkpoint-freq",
        type=int,
        default=DEFAULT_CHECKPOINT_FREQ,
        help="environment steps between each run's exact checkpoints, from which a killed run resumes (0: none; "
        "default: %(default)s)",
    )
    parser.add_argument(
        "--checkpoint-dir",
        default=None,
        help="dask: a folder every worker can read and write (a shared file system) for the runs' checkpoints; a "
        "run whose worker died resumes there on the next worker (default with a LocalCluster: "
        f"RESULTS_DIR/{DASK_CHECKPOINTS_DIR}; with --scheduler-address and no --checkpoint-dir: no checkpoints)",
    )
    return parser


def _options() -> dict[str, str]:
    """:return: ``{field: option}``: the option of ``sb3-meso compare`` that gives each setting the library names."""
    return {action.dest: action.option_strings[0] for action in make_parser()._actions if action.option_strings}


def _shown(message: str) -> str:
    """A library message as this command shows it: its settings named by their options (``--n-timesteps``)."""
    return as_options(message, _options())


def _reached(results_dir: str, specs: list[RunSpec]) -> dict[tuple[str, str, int], int | None]:
    """
    :param results_dir: the grid's results folder
    :param specs: the grid's runs
    :return: the step each run the folder holds has reached: a finished run's budget, a paused run's stage
        (``None``: a damaged run, which starts again)
    """
    store = ResultsStore(results_dir)
    if not store.root.is_dir():
        return {}
    return {spec.key: stored.reached for spec in specs if (stored := store.read(*spec.key)) is not None}


def _confirm(console: Console, cost: GridCost) -> None:
    """
    Go on with a grid estimated above :data:`CONFIRM_ABOVE_S` only if the user says so: asked at a terminal,
    refused (exit status 2) without one or under ``CI=true``.
    """
    hours = f"about {cost.wall_seconds / 3600:.1f} h, above {CONFIRM_ABOVE_S / 3600:g} h"
    if os.environ.get("CI", "").lower() == "true" or not sys.stdin.isatty():
        console.print(
            f"sb3-meso compare: nothing was run: the grid's estimated time is {hours}; give --yes to run it, or "
            "fewer runs or steps (--seeds, --envs, --n-timesteps, --until)",
            highlight=False,
            markup=False,
        )
        sys.exit(2)
    if input(f"The grid's estimated time is {hours}. Run it? [y/N] ").strip().lower() not in ("y", "yes"):
        console.print("sb3-meso compare: nothing was run", highlight=False)
        sys.exit(2)


def _refuse(console: Console, errors: list[str]) -> NoReturn:
    """Print what is wrong with the command (nothing was run) and exit with status 2."""
    console.print("sb3-meso compare: nothing was run; fix these first:", highlight=False)
    for error in errors:
        console.print(f"  - {_shown(error)}", highlight=False, markup=False, soft_wrap=True)
    sys.exit(2)


def main(argv: list[str] | None = None) -> None:
    """
    Entry point of ``sb3-meso compare`` / ``python -m sb3_meso.experiments.compare``; exits with status 1 if a run
    failed (or the grid stopped because the results folder could no longer be written), 2 if the command cannot be
    run as given (bad arguments, runs that cannot train within their budget or would train past it, a results folder
    that is busy, unusable, or holds runs of its cells with other settings: nothing was run), 130 if interrupted
    (SIGINT or SIGTERM).

    :param argv: command-line arguments (default: ``sys.argv[1:]``)
    """
    args = make_parser().parse_args(argv)
    # soft_wrap: lines are not cut at 80 columns when the output goes to a file (a grid's log)
    console = Console(soft_wrap=True)
    errors: list[str] = check_counts(args.n_workers, args.n_threads, args.n_eval_episodes)
    if args.checkpoint_freq < 0:
        errors.append(f"--checkpoint-freq must be >= 0 (0: no checkpoints), got {args.checkpoint_freq}")
    if args.until is not None:
        if args.until < 1:
            errors.append(f"--until must be a step >= 1, got {args.until}")
        if args.checkpoint_freq == 0:
            errors.append("--until pauses each run at an exact checkpoint: it needs --checkpoint-freq > 0")
        if args.backend == "dask" and args.scheduler_address and not args.checkpoint_dir:
            errors.append(
                "--until on a dask cluster needs --checkpoint-dir, a folder every worker shares: a paused run's "
                "checkpoints stay there until the next stage"
            )
    hyperparams = parse_hyperparams(args.hyperparams, args.algos, errors)
    variants = parse_variants(args.variants, args.algos, errors)
    errors += validate_grid(args.algos, args.envs, hyperparams, variants)
    if args.backend == "local":
        errors += unrunnable_here(hyperparams, variants)
    if errors:
        _refuse(console, errors)
    cores = available_cores()
    n_workers = args.n_workers or cores
    n_threads = args.n_threads or max(1, cores // n_workers)
    try:
        n_timesteps = parse_per_env(args.n_timesteps, args.envs, 0, "n_timesteps")
        specs = build_grid(
            algos=args.algos,
            envs=args.envs,
            seeds=parse_algo_seeds(args.algo_seeds, [*args.algos, *variants], args.seeds),
            n_timesteps=n_timesteps,
            eval_freq=dict.fromkeys(args.envs, DEFAULT_EVAL_FREQ),  # plan_grid gives each env its schedule
            n_eval_episodes=args.n_eval_episodes or DEFAULT_N_EVAL_EPISODES,
            n_threads=n_threads,
            hyperparams=hyperparams,
            save_model=not args.no_save_models,
            tensorboard=args.tensorboard,
            device=args.device,
            variants=variants,
            checkpoint_freq=args.checkpoint_freq,
        )
        plan = plan_grid(specs, args.envs, args.eval_freq, args.n_eval_episodes, args.allow_untrained)
    except GridError as error:
        _refuse(console, [str(error)])
    if plan.refusals:
        _refuse(console, plan.refusals)
    specs = [dataclasses.replace(spec, until=args.until or 0) for spec in plan.specs]
    for warning in plan.warnings:
        console.print(f"[yellow]warning[/yellow]: {escape(_shown(warning))}", highlight=False)
    for budget in plan.budgets.values():
        console.print(_shown(budget.describe()), highlight=False, markup=False)
    for env, evaluation in plan.evaluations.items():
        console.print(_shown(evaluation.describe(env)), highlight=False, markup=False)
    cost = grid_cost(specs, plan.hyperparams, plan.evaluations, n_workers, _reached(args.results_dir, specs))
    console.print(cost.describe(), highlight=False, markup=False)
    if cost.wall_seconds > CONFIRM_ABOVE_S and not args.yes:
        _confirm(console, cost)
    console.print(
        f"{len(specs)} runs ({len(args.algos) + len(variants)} algos and variants x {len(args.envs)} envs x seeds), "
        f"backend {args.backend}, "
        f"{n_workers} workers x {n_threads} torch threads, results in {args.results_dir}",
        highlight=False,
    )
    try:
        summary = run_grid(
            specs, args.results_dir, n_workers, args.backend, args.scheduler_address, console, args.checkpoint_dir
        )
    except (ResultsFolderBusy, ResultsFolderUnusable, GridError) as error:
        _refuse(console, [str(error)])
    except BackendUnavailable as error:
        sys.exit(_shown(str(error)))
    except KeyboardInterrupt as interrupt:
        console.print(
            f"sb3-meso compare: interrupted ({str(interrupt) or 'SIGINT'}); finished runs are kept, the runs in "
            "flight were stopped (a local one leaves its .partial folder), and a rerun of the same command goes on "
            "with them from their latest checkpoints",
            highlight=False,
        )
        sys.exit(130)
    stage = ""
    if args.until:
        stage = (
            f", {len(summary.paused)} paused now at step {args.until}, {len(summary.at_stage)} already paused there "
            "(a later --until, or none, continues them)"
        )
    console.print(
        f"done in {summary.wall_time_s / 60:.1f} min: {len(summary.completed)} run(s) finished now, "
        f"{len(summary.skipped)} already finished{stage}, {len(summary.failed)} failed",
        highlight=False,
    )
    store = ResultsStore(args.results_dir)
    for spec, error in summary.failed:
        log = store.log_file(*spec.key)
        where = f"log: {log}" if log is not None else "no log"
        # escape: an error's text ("[Errno 28] ...", a path "[/...") is not markup
        console.print(f"[red]FAILED[/red] {escape(f'{spec.name}: {error} ({where})')}", highlight=False)
    if summary.stopped:
        console.print(
            f"sb3-meso compare: stopped: {summary.stopped}; finished runs are kept, the runs in flight are left as "
            ".partial folders, which a rerun of the same command redoes once the folder can be written",
            highlight=False,
            markup=False,
        )
    if summary.failed or summary.stopped:
        sys.exit(1)


if __name__ == "__main__":
    main()
