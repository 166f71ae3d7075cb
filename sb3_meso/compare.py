"""
``sb3-meso compare``: train a grid of algorithms x environments x seeds with the paper's metrics.

Each run uses the hyperparameters the RL Zoo would use (``meso`` from our ``meso.yml``, every other algorithm from
the zoo's own file), goes through the zoo's ``ExperimentManager`` and records
:class:`~sb3_meso.callbacks.PaperMetricsCallback`'s measures. Runs execute in parallel worker processes (default:
one per core, torch threads split between them) or on a dask cluster (``--backend dask --scheduler-address``).

The grid is resumable: a run that finished (``run.json`` with ``status: ok``) is never redone, a run that was
interrupted (only its ``.partial`` folder exists) starts again from scratch, and a run that raised is recorded with
its error (``status: error``), reported at the end, and tried again by the next invocation.

Example::

    sb3-meso compare --algos meso sac td3 ppo --envs Pendulum-v1 --seeds 0 1 2 \\
        --n-timesteps 10000 --eval-freq 1000 --results-dir benchmarks/results/my-grid
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import yaml
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from sb3_meso._grid import (
    PARTIAL_SUFFIX,
    RunSpec,
    commit_run_dir,
    is_finished,
    run_dir,
    run_local,
    run_remote,
    settings_mismatch,
    write_files,
)

DEFAULT_ALGOS = ("meso", "sac", "td3", "ppo")
DEFAULT_ENVS = ("Pendulum-v1",)
ON_POLICY_ALGOS = frozenset({"ppo", "a2c", "trpo", "ars", "ppo_lstm"})


@dataclasses.dataclass
class GridSummary:
    """
    What one ``compare`` invocation did.

    :param skipped: runs already finished before this invocation (not redone)
    :param completed: runs that finished now
    :param failed: runs that raised, with their error message
    :param wall_time_s: wall time of the invocation
    """

    skipped: list[RunSpec] = dataclasses.field(default_factory=list)
    completed: list[RunSpec] = dataclasses.field(default_factory=list)
    failed: list[tuple[RunSpec, str]] = dataclasses.field(default_factory=list)
    wall_time_s: float = 0.0


def available_cores() -> int:
    """:return: the number of cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover (macOS, Windows)
        return os.cpu_count() or 1


def parse_per_env(values: Sequence[str] | None, envs: Sequence[str], default: int, option: str) -> dict[str, int]:
    """
    Parse ``N`` (every env) and ``ENV=N`` (one env) items.

    :param values: the option's items
    :param envs: the grid's environments
    :param default: the value for envs not given
    :param option: the option's name, for error messages
    :return: ``{env: value}``
    """
    result = dict.fromkeys(envs, default)
    for item in values or ():
        env, sep, number = item.rpartition("=")
        try:
            value = int(float(number))
        except ValueError:
            raise SystemExit(f"{option}: {item!r} is not N or ENV=N") from None
        if not sep:
            result = dict.fromkeys(envs, value)
        elif env not in result:
            raise SystemExit(f"{option}: {env!r} is not one of --envs {list(envs)}")
        else:
            result[env] = value
    return result


def parse_algo_seeds(values: Sequence[str] | None, algos: Sequence[str], seeds: Sequence[int]) -> dict[str, list[int]]:
    """
    Parse ``ALGO=S1,S2,...`` items that give one algorithm its own seeds.

    :param values: the option's items
    :param algos: the grid's algorithms
    :param seeds: the seeds of algorithms not given
    :return: ``{algo: seeds}``
    """
    result = {algo: list(seeds) for algo in algos}
    for item in values or ():
        algo, sep, seed_list = item.partition("=")
        if not sep or algo not in result:
            raise SystemExit(f"--algo-seeds: {item!r} is not ALGO=S1,S2,... with ALGO one of --algos {list(algos)}")
        try:
            result[algo] = [int(s) for s in seed_list.split(",") if s]
        except ValueError:
            raise SystemExit(f"--algo-seeds: {item!r} has a seed that is not an integer") from None
    return result


def parse_hyperparams(values: Sequence[str] | None, algos: Sequence[str]) -> dict[str, dict[str, Any]]:
    """
    Parse ``ALGO:KEY=VALUE`` hyperparameter overrides (the value is read as YAML, like the zoo's files).

    :param values: the option's items
    :param algos: the grid's algorithms
    :return: ``{algo: {key: value}}``
    """
    result: dict[str, dict[str, Any]] = {algo: {} for algo in algos}
    for item in values or ():
        target, sep, value = item.partition("=")
        algo, colon, key = target.partition(":")
        if not sep or not colon or algo not in result or not key:
            raise SystemExit(f"--hyperparams: {item!r} is not ALGO:KEY=VALUE with ALGO one of --algos {list(algos)}")
        result[algo][key] = yaml.safe_load(value)
    return result


def build_grid(
    algos: Sequence[str],
    envs: Sequence[str],
    seeds: dict[str, list[int]],
    n_timesteps: dict[str, int],
    eval_freq: dict[str, int],
    n_eval_episodes: int = 5,
    n_threads: int = 1,
    hyperparams: dict[str, dict[str, Any]] | None = None,
    save_model: bool = True,
    tensorboard: bool = False,
    device: str = "auto",
) -> list[RunSpec]:
    """
    The grid's runs, most expensive first (so the last runs of a parallel grid are short ones).

    :param algos: zoo algorithm names
    :param envs: environment ids
    :param seeds: seeds per algorithm
    :param n_timesteps: training budget per env (0 = the zoo's)
    :param eval_freq: evaluation interval per env, in env steps
    :param n_eval_episodes: episodes per evaluation
    :param n_threads: torch threads per run
    :param hyperparams: overrides per algorithm
    :param save_model: save each trained model
    :param tensorboard: write TensorBoard logs
    :param device: torch device
    :return: the runs
    """
    hyperparams = hyperparams or {}
    specs = [
        RunSpec(
            algo=algo,
            env_id=env,
            seed=seed,
            n_timesteps=n_timesteps[env],
            eval_freq=eval_freq[env],
            n_eval_episodes=n_eval_episodes,
            n_threads=n_threads,
            hyperparams=tuple(sorted(hyperparams.get(algo, {}).items())),
            save_model=save_model,
            tensorboard=tensorboard,
            device=device,
        )
        for env in envs
        for algo in algos
        for seed in seeds[algo]
    ]

    return sorted(specs, key=estimated_cost, reverse=True)


def estimated_cost(spec: RunSpec) -> float:
    """
    Relative cost of a run, to order the grid and estimate the time left.

    :param spec: the run
    :return: its budget, weighted by 4 for off-policy algorithms (one gradient step per env step)
    """
    steps = spec.n_timesteps or 1_000_000
    return steps * (1.0 if spec.algo in ON_POLICY_ALGOS else 4.0)


class _Reporter:
    """Grid progress: a rich progress bar (runs done, elapsed, time left) and one line per finished run."""

    def __init__(self, todo: Sequence[RunSpec], n_done_before: int, console: Console):
        self.console = console
        self.total = len(todo)
        self.cost_left = sum(estimated_cost(spec) for spec in todo)
        self.cost_done = 0.0
        self.start = time.perf_counter()
        self.done = 0
        self.progress = Progress(
            TextColumn("[bold]grid"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("runs"),
            TimeElapsedColumn(),
            TextColumn("left"),
            TimeRemainingColumn(),
            console=console,
        )
        self.task = self.progress.add_task("grid", total=self.total)
        if n_done_before:
            console.print(f"{n_done_before} run(s) already finished: not redone")

    def __enter__(self) -> _Reporter:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.__exit__(*exc)

    def finished(self, spec: RunSpec, info: dict[str, Any]) -> None:
        self.done += 1
        self.progress.advance(self.task)
        elapsed = time.perf_counter() - self.start
        # time left from the cost of the runs left (the grid runs the expensive ones first)
        self.cost_done += estimated_cost(spec)
        self.cost_left -= estimated_cost(spec)
        left = elapsed / self.cost_done * max(self.cost_left, 0.0)
        status = "[green]ok[/green]" if info.get("status") == "ok" else f"[red]FAILED[/red] {info.get('error', '')}"
        self.console.print(
            f"[{self.done}/{self.total}] {spec.name}: {status} ({info.get('wall_time_s', 0.0):.0f}s); "
            f"elapsed {elapsed / 60:.1f} min, about {left / 60:.1f} min left",
            highlight=False,
        )


def _clean_partial(results_dir: Path, spec: RunSpec) -> None:
    partial = run_dir(results_dir, spec)
    partial = partial.with_name(partial.name + PARTIAL_SUFFIX)
    if partial.exists():
        shutil.rmtree(partial)


def _run_futures(
    submit: Callable[[RunSpec], Future],
    specs: Iterable[RunSpec],
    on_result: Callable[[RunSpec, Any], dict[str, Any]],
    summary: GridSummary,
    reporter: _Reporter,
    as_completed_fn: Callable[[Iterable[Future]], Iterable[Future]] = as_completed,
) -> None:
    futures = {submit(spec): spec for spec in specs}
    for future in as_completed_fn(list(futures)):
        spec = futures[future]
        try:
            info = on_result(spec, future.result())
        except Exception as e:  # the worker process itself died, or the result could not be stored
            info = {"status": "error", "error": f"{type(e).__name__}: {e}"}
        if info.get("status") == "ok":
            summary.completed.append(spec)
        else:
            summary.failed.append((spec, str(info.get("error"))))
        reporter.finished(spec, info)


def run_grid(
    specs: Sequence[RunSpec],
    results_dir: str | os.PathLike,
    n_workers: int | None = None,
    backend: str = "local",
    scheduler_address: str | None = None,
    console: Console | None = None,
) -> GridSummary:
    """
    Run every unfinished run of a grid.

    :param specs: the runs (see :func:`build_grid`)
    :param results_dir: the results folder (created)
    :param n_workers: parallel worker processes for the local backend (default: one per core)
    :param backend: ``"local"`` (a process pool on this machine) or ``"dask"`` (a ``distributed`` cluster)
    :param scheduler_address: address of the dask scheduler (``tcp://host:8786``); with ``backend="dask"`` and no
        address, a ``LocalCluster`` is started for the grid
    :param console: where progress goes (default: stdout)
    :return: what was skipped, completed and failed
    """
    start = time.perf_counter()
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    console = console or Console()
    summary = GridSummary()
    mismatched = {spec.name: settings_mismatch(results_dir, spec) for spec in specs}
    mismatched = {name: diff for name, diff in mismatched.items() if diff}
    if mismatched:
        details = "; ".join(f"{name}: {diff}" for name, diff in sorted(mismatched.items()))
        raise SystemExit(
            f"{results_dir} holds finished runs with other settings ({{setting: (recorded, asked)}}): {details}. "
            "Use another --results-dir, or delete those runs to redo them."
        )
    todo = []
    for spec in specs:
        if is_finished(results_dir, spec):
            summary.skipped.append(spec)
        else:
            _clean_partial(results_dir, spec)
            todo.append(spec)

    with _Reporter(todo, len(summary.skipped), console) as reporter:
        if not todo:
            pass
        elif backend == "local":
            n_workers = n_workers or available_cores()
            # spawn: fresh interpreters (no forked torch/OpenMP state); workers are reused between runs.
            with ProcessPoolExecutor(max_workers=min(n_workers, len(todo)), mp_context=get_context("spawn")) as pool:
                try:
                    _run_futures(
                        lambda spec: pool.submit(run_local, spec, str(results_dir)),
                        todo,
                        lambda spec, info: info,
                        summary,
                        reporter,
                    )
                except BaseException:
                    pool.shutdown(wait=False, cancel_futures=True)
                    raise
        elif backend == "dask":
            _run_dask(todo, results_dir, scheduler_address, n_workers, summary, reporter)
        else:
            raise ValueError(f"backend must be 'local' or 'dask', got {backend!r}")
    summary.wall_time_s = time.perf_counter() - start
    return summary


def _run_dask(
    todo: Sequence[RunSpec],
    results_dir: Path,
    scheduler_address: str | None,
    n_workers: int | None,
    summary: GridSummary,
    reporter: _Reporter,
) -> None:
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_as_completed
    except ImportError as e:  # pragma: no cover
        raise SystemExit("--backend dask needs dask.distributed: pip install 'sb3-meso[dask]'") from e

    def store(spec: RunSpec, result: tuple[dict[str, Any], dict[str, bytes]]) -> dict[str, Any]:
        info, files = result
        final = run_dir(results_dir, spec)
        staging = final.with_name(final.name + PARTIAL_SUFFIX)
        if staging.exists():
            shutil.rmtree(staging)
        write_files(files, staging)
        commit_run_dir(staging, final)
        return info

    cluster = None
    if scheduler_address is None:
        cluster = LocalCluster(n_workers=n_workers or available_cores(), threads_per_worker=1, processes=True)
    try:
        with Client(scheduler_address or cluster) as client:
            _run_futures(
                # pure=False: a rerun of the same spec must train again; retries=0: a crash is reported, not hidden
                lambda spec: client.submit(run_remote, spec, key=f"sb3-meso-{spec.name}-{time.time_ns()}", pure=False),
                todo,
                store,
                summary,
                reporter,
                as_completed_fn=dask_as_completed,
            )
    finally:
        if cluster is not None:
            cluster.close()


def make_parser() -> argparse.ArgumentParser:
    """:return: the command-line parser of ``sb3-meso compare``."""
    parser = argparse.ArgumentParser(
        prog="sb3-meso compare",
        description="Train algorithms x envs x seeds with the zoo's hyperparameters and record the paper's metrics.",
    )
    parser.add_argument("--algos", nargs="+", default=list(DEFAULT_ALGOS), help="zoo algorithm names (default: %(default)s)")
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
    parser.add_argument("--eval-freq", nargs="+", metavar="N|ENV=N", help="evaluation interval in env steps (default: 10000)")
    parser.add_argument("--n-eval-episodes", type=int, default=5, help="episodes per evaluation (default: %(default)s)")
    parser.add_argument(
        "--hyperparams",
        nargs="+",
        metavar="ALGO:KEY=VALUE",
        help="override a zoo hyperparameter for one algorithm, e.g. td3:learning_starts=1000 (value read as YAML)",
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
    return parser


def main(argv: list[str] | None = None) -> None:
    """
    Entry point of ``sb3-meso compare`` / ``python -m sb3_meso.compare``; exits with status 1 if a run failed.

    :param argv: command-line arguments (default: ``sys.argv[1:]``)
    """
    args = make_parser().parse_args(argv)
    cores = available_cores()
    n_workers = args.n_workers or cores
    n_threads = args.n_threads or max(1, cores // n_workers)
    specs = build_grid(
        algos=args.algos,
        envs=args.envs,
        seeds=parse_algo_seeds(args.algo_seeds, args.algos, args.seeds),
        n_timesteps=parse_per_env(args.n_timesteps, args.envs, 0, "--n-timesteps"),
        eval_freq=parse_per_env(args.eval_freq, args.envs, 10_000, "--eval-freq"),
        n_eval_episodes=args.n_eval_episodes,
        n_threads=n_threads,
        hyperparams=parse_hyperparams(args.hyperparams, args.algos),
        save_model=not args.no_save_models,
        tensorboard=args.tensorboard,
        device=args.device,
    )
    console = Console()
    console.print(
        f"{len(specs)} runs ({len(args.algos)} algos x {len(args.envs)} envs x seeds), backend {args.backend}, "
        f"{n_workers} workers x {n_threads} torch threads, results in {args.results_dir}",
        highlight=False,
    )
    summary = run_grid(specs, args.results_dir, n_workers, args.backend, args.scheduler_address, console)
    console.print(
        f"done in {summary.wall_time_s / 60:.1f} min: {len(summary.completed)} run(s) finished now, "
        f"{len(summary.skipped)} already finished, {len(summary.failed)} failed",
        highlight=False,
    )
    for spec, error in summary.failed:
        console.print(f"[red]FAILED[/red] {spec.name}: {error} (see {run_dir(args.results_dir, spec) / 'log.txt'})")
    if summary.failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
