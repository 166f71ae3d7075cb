"""
Running a grid (:func:`run_grid`): the finished runs skipped, the others on a backend, the progress shown.

- local: one spawned process per run on this machine, at most ``n_workers`` at a time; a
  process that dies is its run's failure alone;
- dask: each run on a worker of a ``distributed`` cluster, its files sent back and committed here. With a checkpoint
  folder that every worker shares, a run whose worker dies is resumed from its latest checkpoint by dask's rerun;
  without one, it fails, and dask's rerun of it is stopped.

Either way, the results folder goes through :mod:`sb3_meso.experiments.store`, under its lock; SIGINT or SIGTERM
stop the runs in flight, and a results folder that can no longer be written (a full disk) fails the run that found
it and stops the others.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import functools
import json
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, Task, TextColumn, TimeElapsedColumn
from rich.text import Text

from sb3_meso.experiments.arguments import GridError
from sb3_meso.experiments.cost import time_left
from sb3_meso.experiments.grid import duplicate_runs, estimated_cost
from sb3_meso.experiments.runner import (
    COMMITTED,
    base_info,
    expected_info,
    remove_stale_run_folders,
    run_in_process,
    run_remote,
)
from sb3_meso.experiments.spec import RunSpec
from sb3_meso.experiments.store import LOG_FILE, ResultsStore, StoredRun, differing_settings

# The runs' checkpoints on a LocalCluster, in the results folder (its workers share this machine's file system)
DASK_CHECKPOINTS_DIR = ".dask-checkpoints"


def _with_checkpoint_dir(spec: RunSpec, checkpoint_dir: str | os.PathLike | None) -> RunSpec:
    """The run with its checkpoints in its own folder under ``checkpoint_dir``, or with none if there is none."""
    if checkpoint_dir is None or spec.checkpoint_freq == 0:
        return dataclasses.replace(spec, checkpoint_freq=0)
    return dataclasses.replace(spec, checkpoint_dir=str(Path(checkpoint_dir).resolve() / spec.relative_dir()))


class BackendUnavailable(ImportError):
    """The backend asked for needs a package that is not installed."""


@dataclasses.dataclass
class GridSummary:
    """
    What one ``compare`` invocation did.

    :param skipped: runs already finished before this invocation (not redone)
    :param completed: runs that finished now
    :param failed: runs that raised, with their error message
    :param paused: runs that reached their stage now (``--until``) and were paused there
    :param at_stage: runs already paused at or past their stage before this invocation (not run on)
    :param wall_time_s: wall time of the invocation
    :param stopped: why the grid stopped before its end (the results folder could no longer be written), if it did
    """

    skipped: list[RunSpec] = dataclasses.field(default_factory=list)
    completed: list[RunSpec] = dataclasses.field(default_factory=list)
    failed: list[tuple[RunSpec, str]] = dataclasses.field(default_factory=list)
    paused: list[RunSpec] = dataclasses.field(default_factory=list)
    at_stage: list[RunSpec] = dataclasses.field(default_factory=list)
    wall_time_s: float = 0.0
    stopped: str | None = None


def available_cores() -> int:
    """:return: the number of cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover (macOS, Windows)
        return os.cpu_count() or 1


class _TimeLeftColumn(ProgressColumn):
    """The progress bar's time left: the reporter's estimate from the runs left and the rates measured so far."""

    def __init__(self, reporter: _Reporter):
        super().__init__()
        self.reporter = reporter

    def render(self, task: Task) -> Text:
        left = self.reporter.seconds_left()
        return Text("-:--:--" if left is None else str(datetime.timedelta(seconds=round(left))), style="progress.remaining")


class _Reporter:
    """
    Grid progress: a rich progress bar (runs done, elapsed, time left) and one line per finished run. The time left
    is :func:`~sb3_meso.experiments.cost.time_left`'s, from the runs not finished and the seconds per unit of
    :func:`~sb3_meso.experiments.grid.estimated_cost` that the finished runs took.
    """

    def __init__(self, todo: Sequence[RunSpec], n_done_before: int, n_at_stage: int, console: Console, n_workers: int):
        self.console = console
        self.total = len(todo)
        self.n_workers = n_workers
        self.pending = list(todo)
        # id(run): (run, when it started); by id, since a run's hyperparameters may hold lists, which do not hash
        self.running: dict[int, tuple[RunSpec, float]] = {}
        self.finished_runs: list[tuple[str, float, float]] = []
        # the progress bar's refresh thread reads what the main thread records
        self.lock = threading.Lock()
        self.start = time.perf_counter()
        self.done = 0
        self.progress = Progress(
            TextColumn("[bold]grid"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("runs"),
            TimeElapsedColumn(),
            TextColumn("left"),
            _TimeLeftColumn(self),
            console=console,
        )
        self.task = self.progress.add_task("grid", total=self.total)
        if n_done_before:
            console.print(f"{n_done_before} run(s) already finished: not redone")
        if n_at_stage:
            console.print(f"{n_at_stage} run(s) already paused at their stage: not run on")

    def __enter__(self) -> _Reporter:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.__exit__(*exc)

    def started(self, spec: RunSpec) -> None:
        """A run has started (the local backend says when; a dask run stays pending until it ends)."""
        with self.lock:
            self.pending.remove(spec)
            self.running[id(spec)] = (spec, time.perf_counter())

    def seconds_left(self) -> float | None:
        """The time the runs not finished still take (``None``: no run has finished, so no rate is measured)."""
        now = time.perf_counter()
        with self.lock:
            return time_left(
                [(spec.label, estimated_cost(spec)) for spec in self.pending],
                [(spec.label, estimated_cost(spec), now - started) for spec, started in self.running.values()],
                list(self.finished_runs),
                self.n_workers,
            )

    def finished(self, spec: RunSpec, info: dict[str, Any]) -> None:
        self.done += 1
        took = info.get("wall_time_s")
        with self.lock:
            if self.running.pop(id(spec), None) is None:  # a run that ended without a start being said (dask)
                self.pending.remove(spec)
            # a failed run's time says nothing of how long the others take
            if info.get("status") in ("ok", "paused") and took:
                self.finished_runs.append((spec.label, estimated_cost(spec), float(took)))
        self.progress.advance(self.task)
        elapsed = time.perf_counter() - self.start
        left = self.seconds_left()
        # escape: an error's text ("[Errno 28] ...", a path "[/...") is not markup
        error = escape(str(info.get("error", "")))
        status = {"ok": "[green]ok[/green]", "paused": f"[cyan]paused at step {info.get('paused_at')}[/cyan]"}.get(
            str(info.get("status")), f"[red]FAILED[/red] {error}"
        )
        left_text = "time left not measured yet" if left is None else f"about {left / 60:.1f} min left"
        self.console.print(
            f"[{self.done}/{self.total}] {escape(spec.name)}: {status} ({info.get('wall_time_s', 0.0):.0f}s); "
            f"elapsed {elapsed / 60:.1f} min, {left_text}",
            highlight=False,
        )


def _record(summary: GridSummary, reporter: _Reporter, spec: RunSpec, info: dict[str, Any]) -> None:
    if info.get("status") == "ok":
        summary.completed.append(spec)
    elif info.get("status") == "paused":
        summary.paused.append(spec)
    else:
        summary.failed.append((spec, str(info.get("error"))))
    reporter.finished(spec, info)


def _finish(summary: GridSummary, reporter: _Reporter, spec: RunSpec, outcome: Callable[[], dict[str, Any]]) -> bool:
    """
    Record what became of a run (``outcome`` commits it, or its failure). Where the results folder cannot be written
    (a full disk, a folder made read-only), the run counts as failed with the reason and the grid is to stop: the
    runs after it would meet the same folder.

    :return: whether the grid may go on
    """
    try:
        info = outcome()
    except OSError as error:
        _record(summary, reporter, spec, {"status": "error", "error": f"its results could not be written: {error}"})
        summary.stopped = f"the results folder cannot be written ({error})"
        return False
    _record(summary, reporter, spec, info)
    return True


def _describe_exit(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        name = signal.Signals(-exitcode).name
        cause = " (by the out-of-memory killer, say, or by hand)" if name == "SIGKILL" else ""
        return f"killed by {name}{cause}"
    return f"exited with code {exitcode}"


def _outcome(store: ResultsStore, spec: RunSpec, exitcode: int | None, report: str | None) -> dict[str, Any]:
    """
    What became of a run whose process has ended: the ``run.json`` it committed, if it said so (``report`` is
    ``COMMITTED``), exited with 0 and its files verify; otherwise a failure record (committed with whatever log it
    left) that says why, replacing anything of the run's: a run whose process dies is never counted as finished.

    :param report: what the process sent before it ended (see :func:`~sb3_meso.experiments.runner.run_in_process`),
        ``None`` if nothing
    """
    if report == COMMITTED and exitcode == 0:
        stored = store.read(*spec.key)
        if stored is not None and stored.info is not None and not stored.problems:
            return stored.info
        error = f"its committed files do not verify: {'; '.join(stored.problems) if stored else 'they are gone'}"
    elif report:
        error = f"the run's process {report}"
    else:
        when = "after" if report == COMMITTED else "before"
        error = f"the run's process {_describe_exit(exitcode)} {when} committing its results"
    staging = store.staging_dir(*spec.key)
    info = {**base_info(spec), "error": error, "exit_code": exitcode}
    if (staging / LOG_FILE).exists():
        info["log"] = LOG_FILE
    return store.record_failure(*spec.key, info)


def _received(connection: Connection) -> str | None:
    """What a worker sent before it ended, or ``None`` if nothing whole (it died first, or while sending)."""
    try:
        return connection.recv() if connection.poll() else None
    except (EOFError, OSError, ValueError):
        return None
    finally:
        connection.close()


def _run_processes(
    todo: Sequence[RunSpec], store: ResultsStore, n_workers: int, summary: GridSummary, reporter: _Reporter
) -> None:
    """
    One process per run, at most ``n_workers`` at a time. A process that dies is its run's failure alone; on
    SIGINT or SIGTERM, or once the results folder cannot be written, the runs in flight are stopped, leaving their
    ``.partial`` folders for a rerun to redo.
    """
    # spawn: fresh interpreters, no forked torch/OpenMP state
    context = get_context("spawn")
    pending = list(todo)
    running: dict[Any, tuple[Any, RunSpec, Connection]] = {}
    try:
        while pending or running:
            while pending and len(running) < n_workers:
                spec = pending.pop(0)
                receiver, sender = context.Pipe(duplex=False)
                process = context.Process(
                    target=run_in_process,
                    args=(spec, str(store.root), os.getpid(), sender),
                    name=f"sb3-meso {spec.name}",
                )
                process.start()
                reporter.started(spec)
                sender.close()  # the worker's end: if it dies, the parent reads the end of the pipe
                running[process.sentinel] = (process, spec, receiver)
            for sentinel in wait(list(running)):
                process, spec, receiver = running.pop(sentinel)
                process.join()
                report = _received(receiver)
                if not _finish(summary, reporter, spec, functools.partial(_outcome, store, spec, process.exitcode, report)):
                    return
    finally:
        for process, _, _ in running.values():
            process.terminate()
        for process, _, _ in running.values():
            process.join(timeout=10)
            if process.is_alive():
                process.kill()
                process.join()


def _readable(text: str) -> str:
    """A setting's value (JSON text) as a person reads it: a string without its quotes."""
    try:
        value = json.loads(text)
    except ValueError:
        return text
    return value if isinstance(value, str) else text


def _setting_name(key: str) -> str:
    """How a message names a setting: its key (``hyperparams.beta``), a package's version by the package's name."""
    if key == "versions.sb3_meso_training_code":
        return "training code"
    return key.removeprefix("versions.")


def _listed(items: list[str]) -> str:
    """``a``, ``a and b``, ``a, b and c``."""
    return items[0] if len(items) == 1 else f"{', '.join(items[:-1])} and {items[-1]}"


def _differences(recorded: dict[str, str], asked: dict[str, str], have: str, ask: str) -> str:
    """
    In words, the settings whose values (JSON text) differ, or that one side lacks: ``"the finished runs have
    n_timesteps 3000, this grid asks for 4000"``. A key that only repeats another one's difference (the spec's
    ``spec.n_timesteps``, an override's ``hyperparams_overrides.beta`` beside the ``hyperparams.beta`` it sets) is
    left out.

    :param recorded: the settings there are
    :param asked: the settings asked for
    :param have: who has ``recorded``, e.g. ``"the finished runs have"``
    :param ask: who asks for ``asked``, e.g. ``"this grid asks for"``
    :return: the sentence, or ``""`` when nothing differs
    """
    keys = differing_settings(recorded, asked)
    plain = {key for key in keys if not key.startswith(("spec.", "hyperparams_overrides."))}
    repeats = {
        key for key in keys if key.startswith("spec.") and (key.removeprefix("spec.") in plain or key == "spec.hyperparams")
    }
    repeats |= {
        key for key in keys if key.startswith("hyperparams_overrides.") and f"hyperparams.{key.split('.', 1)[1]}" in plain
    }
    keys = [key for key in keys if key not in repeats]
    if not keys:
        return ""

    def values(settings: dict[str, str], named: bool) -> str:
        return _listed(
            [
                (f"{_setting_name(key)} " if named else "") + _readable(settings[key]) if key in settings else f"no {key}"
                for key in keys
            ]
        )

    if len(keys) == 1 and keys[0] in asked:
        return f"{have} {values(recorded, True)}, {ask} {values(asked, False)}"
    return f"{have} {values(recorded, True)}; {ask} {values(asked, True)}"


def _cell_conflicts(store: ResultsStore, specs: Sequence[RunSpec]) -> list[str]:
    """
    Why runs of the grid would join a cell (env x algorithm or variant) of another configuration: the finished runs
    of the folder in that cell, whatever their seed, were recorded with other settings, hyperparameters (from the
    overrides or an edited hyperparameter file) or package versions than the grid asks for; or the grid itself asks
    for two configurations in one cell. Settings are what the report compares before it pools runs
    (:attr:`~sb3_meso.experiments.store.StoredRun.settings`), so that what compare accepts in a cell, the report
    pools.

    :return: one message per cell (empty when every cell holds one configuration)
    """
    asked: dict[Path, tuple[str, dict[str, str]]] = {}
    conflicts: dict[tuple[str, str], list[str]] = {}
    for spec in specs:
        cell_dir = store.run_dir(*spec.key).parent
        wanted = StoredRun(store.run_dir(*spec.key), expected_info(spec)).settings
        if cell_dir not in asked:
            asked[cell_dir] = (f"{spec.label}/{spec.env_id}", wanted)
        elif differences := _differences(asked[cell_dir][1], wanted, "its first run in the grid has", "this one asks for"):
            conflicts.setdefault((asked[cell_dir][0], differences), []).append(f"seed {spec.seed} of the grid")
    for stored in store.runs():
        # A paused run counts: continuing it under other settings would start it over, losing its checkpoints
        if (stored.ok or stored.paused) and stored.info is not None and stored.path.parent in asked:
            cell, wanted = asked[stored.path.parent]
            if differences := _differences(stored.settings, wanted, "the finished runs have", "this grid asks for"):
                conflicts.setdefault((cell, differences), []).append(stored.path.name)
    return [f"{cell} ({', '.join(runs)}): {differences}" for (cell, differences), runs in conflicts.items()]


@contextlib.contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    """SIGTERM stops the grid as Ctrl-C does, with a ``KeyboardInterrupt`` naming it (from the main thread only)."""

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    if threading.current_thread() is not threading.main_thread():  # signal handlers can only be set from there
        yield
        return
    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_grid(
    specs: Sequence[RunSpec],
    results_dir: str | os.PathLike,
    n_workers: int | None = None,
    backend: str = "local",
    scheduler_address: str | None = None,
    console: Console | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
) -> GridSummary:
    """
    Run every unfinished run of a grid, holding the results folder's lock throughout.

    :param specs: the runs (see :func:`~sb3_meso.experiments.grid.build_grid`)
    :param results_dir: the results folder (created)
    :param n_workers: parallel runs (default: one per core)
    :param backend: ``"local"`` (a process per run on this machine) or ``"dask"`` (a ``distributed`` cluster)
    :param scheduler_address: address of the dask scheduler (``tcp://host:8786``); with ``backend="dask"`` and no
        address, a ``LocalCluster`` is started for the grid
    :param console: where progress goes (default: stdout)
    :param checkpoint_dir: dask: the folder, shared by every worker, of the runs' checkpoints (a run's own under
        it, in the layout of the results folder); default with a ``LocalCluster``: :data:`DASK_CHECKPOINTS_DIR` in
        the results folder; with a scheduler address and none given, the runs take no checkpoints
    :return: what was skipped, completed and failed
    :raises ResultsFolderBusy: another process holds the results folder
    :raises ResultsFolderUnusable: the results folder cannot be written where the grid's runs go (nothing was run)
    :raises GridError: two runs of the grid share a folder, or runs would join finished runs of their cell recorded
        with other settings (nothing was run)
    :raises BackendUnavailable: ``backend="dask"`` without ``distributed`` installed
    :raises KeyboardInterrupt: on SIGINT or SIGTERM (the runs in flight are stopped first)
    """
    if backend not in ("local", "dask"):
        raise ValueError(f"backend must be 'local' or 'dask', got {backend!r}")
    if n_workers is not None and n_workers < 1:
        raise GridError(f"`n_workers` must be at least 1, got {n_workers}")
    if duplicates := duplicate_runs(specs):
        raise GridError("; ".join(duplicates))
    start = time.perf_counter()
    store = ResultsStore(results_dir)
    console = console or Console()
    summary = GridSummary()
    with store.lock():
        for spec in specs:
            store.check_writable(*spec.key)
        if conflicts := _cell_conflicts(store, specs):
            raise GridError(
                f"{results_dir} holds finished runs with other settings than this grid's in the same cell (env x "
                f"algorithm or variant), and the runs of a cell are pooled, so they must share one configuration: "
                f"{'; '.join(conflicts)}. To train the new settings, give them a new results folder (`results_dir`) "
                "or a name of their own (`variants` NAME=ALGO:KEY=VALUE); to redo those runs with them, delete the runs."
            )
        todo = []
        for spec in specs:
            stored = store.read(*spec.key)
            if stored is not None and stored.ok:
                summary.skipped.append(spec)
                continue
            if stored is not None and stored.paused and spec.until and (stored.reached or 0) >= spec.until:
                summary.at_stage.append(spec)
                continue
            if stored is not None and stored.problems:
                console.print(f"redoing {spec.name}: {'; '.join(stored.problems)}", highlight=False)
            # A local run's staging folder may hold the checkpoints of an attempt that a stop of compare left:
            # the run's worker takes them from there (ResultsStore.begin). A dask run checkpoints elsewhere.
            if backend != "local":
                store.discard_staging(*spec.key)
            todo.append(spec)
        if backend == "dask":
            if checkpoint_dir is None and scheduler_address is None:
                checkpoint_dir = store.root / DASK_CHECKPOINTS_DIR
                for spec in todo:
                    # In the results folder, as the runs' own: no link on the way to a run's checkpoints, nor in them
                    store.check_checkpoint_folder(checkpoint_dir / spec.relative_dir())
            todo = [_with_checkpoint_dir(spec, checkpoint_dir) for spec in todo]
        n_workers = n_workers or available_cores()
        reporter = _Reporter(todo, len(summary.skipped), len(summary.at_stage), console, n_workers)
        with _sigterm_interrupts(), reporter:
            if todo and backend == "local":
                _run_processes(todo, store, min(n_workers, len(todo)), summary, reporter)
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
        raise BackendUnavailable(
            "`backend` dask needs dask.distributed: pip install '.[dask]' in a clone of this repository"
        ) from e

    def outcome(future: Any, spec: RunSpec) -> dict[str, Any]:
        """Commit a finished task's run, or its failure (``OSError`` if neither can be written)."""
        try:
            info, files = future.result()
            store.write_files(*spec.key, files)
            return store.commit(*spec.key, info)
        except Exception as error:  # the run's worker died (RunRetried), or its files could not be stored
            return store.record_failure(*spec.key, {**base_info(spec), "error": f"{type(error).__name__}: {error}"})

    cluster = None
    if scheduler_address is None:
        cluster = LocalCluster(n_workers=n_workers or available_cores(), threads_per_worker=1, processes=True)
    try:
        with Client(scheduler_address or cluster) as client:
            # pure=False: a rerun of the same spec must train again (the task itself refuses dask's reruns)
            futures = {
                client.submit(run_remote, spec, key=f"sb3-meso-{spec.name}-{time.time_ns()}", pure=False): spec
                for spec in todo
            }
            for future in dask_as_completed(list(futures)):
                if not _finish(summary, reporter, futures[future], functools.partial(outcome, future, futures[future])):
                    break
            # a worker killed mid-run left its temporary folder; the workers of this cluster remove such folders
            with contextlib.suppress(Exception):
                client.run(remove_stale_run_folders)
    finally:
        if cluster is not None:
            cluster.close()
            # our own workers are gone now, and so are the runs they were stopped in
            remove_stale_run_folders()
