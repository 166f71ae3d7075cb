"""
Running a grid (:func:`run_grid`): the finished runs skipped, the others on a backend, the progress shown.

- local: one spawned process per run on this machine, at most ``n_workers`` at a time; a
  process that dies is its run's failure alone, and SIGINT or SIGTERM stop the runs in flight;
- dask: each run on a worker of a ``distributed`` cluster, its files sent back and committed here.

Either way, the results folder goes through :mod:`sb3_meso.experiments.store`, under its lock.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import threading
import time
from collections.abc import Sequence
from multiprocessing import get_context
from multiprocessing.connection import wait
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from sb3_meso.experiments.grid import GridError, estimated_cost
from sb3_meso.experiments.runner import SPEC_KEYS, RunSpec, base_info, run_in_process, run_remote
from sb3_meso.experiments.store import LOG_FILE, RUN_FILE, ResultsStore


class BackendUnavailable(ImportError):
    """The backend asked for needs a package that is not installed."""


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


def _record(summary: GridSummary, reporter: _Reporter, spec: RunSpec, info: dict[str, Any]) -> None:
    if info.get("status") == "ok":
        summary.completed.append(spec)
    else:
        summary.failed.append((spec, str(info.get("error"))))
    reporter.finished(spec, info)


def _describe_exit(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        name = signal.Signals(-exitcode).name
        cause = " (the out-of-memory killer sends it)" if name == "SIGKILL" else ""
        return f"killed by {name}{cause}"
    return f"exited with code {exitcode} before committing its results"


def _outcome(store: ResultsStore, spec: RunSpec, exitcode: int | None, started: float) -> dict[str, Any]:
    """
    What became of a run whose process has ended: the ``run.json`` it committed (even if it died just after), or a
    failure record of its death, committed with whatever log it left.
    """
    staging = store.staging_dir(*spec.key)
    stored = store.read(*spec.key)
    committed = not staging.exists() and stored is not None and stored.info is not None
    if committed and (stored.path / RUN_FILE).stat().st_mtime >= started:
        return stored.info
    error = f"the run's process {_describe_exit(exitcode)}"
    info = {**base_info(spec), "error": error, "exit_code": exitcode}
    if (staging / LOG_FILE).exists():
        info["log"] = LOG_FILE
    return store.record_failure(*spec.key, info)


def _raise_keyboard_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"received {signal.Signals(signum).name}")


def _run_processes(
    todo: Sequence[RunSpec], store: ResultsStore, n_workers: int, summary: GridSummary, reporter: _Reporter
) -> None:
    """
    One process per run, at most ``n_workers`` at a time. A process that dies is its run's failure alone; on
    SIGINT or SIGTERM the runs in flight are stopped, leaving their ``.partial`` folders for a rerun to redo.
    """
    # spawn: fresh interpreters, no forked torch/OpenMP state
    context = get_context("spawn")
    pending = list(todo)
    running: dict[Any, tuple[Any, RunSpec, float]] = {}
    # SIGTERM stops the grid as Ctrl-C does (signal handlers can only be set from the main thread)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous_handler = signal.signal(signal.SIGTERM, _raise_keyboard_interrupt) if in_main_thread else None
    try:
        while pending or running:
            while pending and len(running) < n_workers:
                spec = pending.pop(0)
                process = context.Process(
                    target=run_in_process, args=(spec, str(store.root), os.getpid()), name=f"sb3-meso {spec.name}"
                )
                started = time.time()
                process.start()
                running[process.sentinel] = (process, spec, started)
            for sentinel in wait(list(running)):
                process, spec, started = running.pop(sentinel)
                process.join()
                _record(summary, reporter, spec, _outcome(store, spec, process.exitcode, started))
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous_handler)
        for process, _, _ in running.values():
            process.terminate()
        for process, _, _ in running.values():
            process.join(timeout=10)
            if process.is_alive():
                process.kill()
                process.join()


def _settings_mismatch(store: ResultsStore, spec: RunSpec) -> dict[str, tuple[Any, Any]]:
    """Settings of a finished run that differ from ``spec`` (a grid must not mix budgets or hyperparameters)."""
    stored = store.read(*spec.key)
    recorded = (stored.info or {}).get("spec") if stored is not None and stored.ok else None
    if recorded is None:
        return {}
    asked = json.loads(json.dumps({key: getattr(spec, key) for key in SPEC_KEYS}))
    return {key: (recorded.get(key), asked[key]) for key in SPEC_KEYS if recorded.get(key) != asked[key]}


def run_grid(
    specs: Sequence[RunSpec],
    results_dir: str | os.PathLike,
    n_workers: int | None = None,
    backend: str = "local",
    scheduler_address: str | None = None,
    console: Console | None = None,
) -> GridSummary:
    """
    Run every unfinished run of a grid, holding the results folder's lock throughout.

    :param specs: the runs (see :func:`~sb3_meso.experiments.grid.build_grid`)
    :param results_dir: the results folder (created)
    :param n_workers: parallel runs for the local backend (default: one per core)
    :param backend: ``"local"`` (a process per run on this machine) or ``"dask"`` (a ``distributed`` cluster)
    :param scheduler_address: address of the dask scheduler (``tcp://host:8786``); with ``backend="dask"`` and no
        address, a ``LocalCluster`` is started for the grid
    :param console: where progress goes (default: stdout)
    :return: what was skipped, completed and failed
    :raises ResultsFolderBusy: another process holds the results folder
    :raises GridError: the results folder holds finished runs of the grid with other settings (nothing was run)
    :raises BackendUnavailable: ``backend="dask"`` without ``distributed`` installed
    """
    if backend not in ("local", "dask"):
        raise ValueError(f"backend must be 'local' or 'dask', got {backend!r}")
    start = time.perf_counter()
    store = ResultsStore(results_dir)
    console = console or Console()
    summary = GridSummary()
    with store.lock():
        mismatched = {spec.name: diff for spec in specs if (diff := _settings_mismatch(store, spec))}
        if mismatched:
            details = "; ".join(f"{name}: {diff}" for name, diff in sorted(mismatched.items()))
            raise GridError(
                f"{results_dir} holds finished runs with other settings ({{setting: (recorded, asked)}}): {details}. "
                "Use another --results-dir, or delete those runs to redo them."
            )
        todo = []
        for spec in specs:
            stored = store.read(*spec.key)
            if stored is not None and stored.ok:
                summary.skipped.append(spec)
                continue
            if stored is not None and stored.problems:
                console.print(f"redoing {spec.name}: {'; '.join(stored.problems)}", highlight=False)
            store.discard_staging(*spec.key)
            todo.append(spec)
        with _Reporter(todo, len(summary.skipped), console) as reporter:
            if todo and backend == "local":
                _run_processes(todo, store, min(n_workers or available_cores(), len(todo)), summary, reporter)
            elif todo:
                _run_dask(todo, store, scheduler_address, n_workers, summary, reporter)
    summary.wall_time_s = time.perf_counter() - start
    return summary


def _run_dask(
    todo: Sequence[RunSpec],
    store: ResultsStore,
    scheduler_address: str | None,
    n_workers: int | None,
    summary: GridSummary,
    reporter: _Reporter,
) -> None:
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_as_completed
    except ImportError as e:  # pragma: no cover
        raise BackendUnavailable("--backend dask needs dask.distributed: pip install 'sb3-meso[dask]'") from e

    cluster = None
    if scheduler_address is None:
        cluster = LocalCluster(n_workers=n_workers or available_cores(), threads_per_worker=1, processes=True)
    try:
        with Client(scheduler_address or cluster) as client:
            # pure=False: a rerun of the same spec must train again; retries=0: a crash is reported, not hidden
            futures = {
                client.submit(run_remote, spec, key=f"sb3-meso-{spec.name}-{time.time_ns()}", pure=False): spec
                for spec in todo
            }
            for future in dask_as_completed(list(futures)):
                spec = futures[future]
                try:
                    info, files = future.result()
                    store.write_files(*spec.key, files)
                    info = store.commit(*spec.key, info)
                except Exception as error:  # the worker died, or its files could not be stored
                    failure = {**base_info(spec), "error": f"{type(error).__name__}: {error}"}
                    info = store.record_failure(*spec.key, failure)
                _record(summary, reporter, spec, info)
    finally:
        if cluster is not None:
            cluster.close()
