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

Example::

    sb3-meso compare --algos meso sac td3 ppo --envs Pendulum-v1 --seeds 0 1 2 \\
        --n-timesteps 10000 --eval-freq 1000 --results-dir benchmarks/results/my-grid
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from multiprocessing import get_context
from multiprocessing.connection import wait
from typing import Any

import yaml
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from sb3_meso.experiments.runner import SPEC_KEYS, RunSpec, base_info, run_in_process, run_remote
from sb3_meso.experiments.store import LOG_FILE, RUN_FILE, ResultsFolderBusy, ResultsStore

DEFAULT_ALGOS = ("meso", "sac", "td3", "ppo")
DEFAULT_ENVS = ("Pendulum-v1",)
DEFAULT_EVAL_FREQ = 10_000
# Evaluations per run when --eval-freq is not given and its default exceeds a budget
EVALUATIONS_PER_SHORT_RUN = 20
ON_POLICY_ALGOS = frozenset({"ppo", "a2c", "trpo", "ars", "ppo_lstm"})
# Zoo hyperparameter-file keys that the zoo consumes itself (not constructor arguments)
ZOO_KEYS = frozenset(
    {
        "n_timesteps",
        "policy",
        "n_envs",
        "normalize",
        "normalize_kwargs",
        "frame_stack",
        "env_wrapper",
        "vec_env_wrapper",
        "callback",
        "env_kwargs",
        "monitor_kwargs",
        "noise_type",
        "noise_std",
    }
)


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


def parse_hyperparams(
    values: Sequence[str] | None, algos: Sequence[str], errors: list[str] | None = None
) -> dict[str, dict[str, Any]]:
    """
    Parse ``ALGO:KEY=VALUE`` hyperparameter overrides (the value is read as YAML, like the zoo's files).

    :param values: the option's items
    :param algos: the grid's algorithms
    :param errors: where to append what is wrong (default: raise ``SystemExit`` at the first)
    :return: ``{algo: {key: value}}``
    """
    result: dict[str, dict[str, Any]] = {algo: {} for algo in algos}
    for item in values or ():
        target, sep, value = item.partition("=")
        algo, colon, key = target.partition(":")
        message = None
        if not sep or not colon or algo not in result or not key:
            message = f"--hyperparams: {item!r} is not ALGO:KEY=VALUE with ALGO one of --algos {list(algos)}"
        else:
            try:
                result[algo][key] = yaml.safe_load(value)
            except yaml.YAMLError as error:
                first_line = str(error).splitlines()[0]
                message = f"--hyperparams: the value of {item!r} is not valid YAML ({first_line})"
        if message is not None:
            if errors is None:
                raise SystemExit(message)
            errors.append(message)
    return result


def parse_variants(
    values: Sequence[str] | None, algos: Sequence[str], errors: list[str] | None = None
) -> dict[str, tuple[str, dict[str, Any]]]:
    """
    Parse ``NAME=ALGO:KEY=VALUE`` items: a variant ``NAME`` of algorithm ``ALGO`` with one hyperparameter changed
    (repeat the item with the same ``NAME`` to change several). A variant runs besides ``--algos``, with the base
    algorithm's ``--hyperparams`` plus its own, and goes by ``NAME`` in the results folder and the report.

    :param values: the option's items
    :param algos: the grid's algorithms (a variant may not take one of their names)
    :param errors: where to append what is wrong (default: raise ``SystemExit`` at the first)
    :return: ``{name: (algo, {key: value})}``
    """
    result: dict[str, tuple[str, dict[str, Any]]] = {}
    for item in values or ():
        name, sep, rest = item.partition("=")
        if not sep or not name or name in algos or "/" in name:
            message = f"--variant: {item!r} is not NAME=ALGO:KEY=VALUE with a NAME other than --algos {list(algos)}"
        else:
            parsed = parse_hyperparams([rest], [rest.partition(":")[0]], errors=[])
            (algo, overrides), *_ = parsed.items()
            if not overrides:
                message = f"--variant: {item!r} is not NAME=ALGO:KEY=VALUE (the value must be valid YAML)"
            elif name in result and result[name][0] != algo:
                message = f"--variant: {name!r} is given as a variant of both {result[name][0]!r} and {algo!r}"
            else:
                result.setdefault(name, (algo, {}))[1].update(overrides)
                continue
        if errors is None:
            raise SystemExit(message)
        errors.append(message)
    return result


def _algorithm_classes() -> dict[str, type]:
    from rl_zoo3.utils import ALGOS

    from sb3_meso.zoo import register_meso_in_zoo

    register_meso_in_zoo()
    return dict(ALGOS)


def _check_env(env_id: str) -> str | None:
    import gymnasium as gym

    from sb3_meso.zoo import register_meso_in_zoo

    register_meso_in_zoo()
    try:
        gym.spec(env_id)
    except gym.error.Error as error:
        return f"--envs: {error}"
    return None


def validate_grid(
    algos: Sequence[str],
    envs: Sequence[str],
    hyperparams: dict[str, dict[str, Any]],
    variants: dict[str, tuple[str, dict[str, Any]]] | None = None,
) -> list[str]:
    """
    Everything wrong with a grid's algorithms, variants, environments and hyperparameter overrides, found before any
    run starts: unknown algorithms, unregistered environment ids (with the registry's "did you mean"), keys that the
    algorithm's constructor does not take, and MeSO values that MeSO's own checks refuse.

    :return: one message per problem (empty when the grid is valid)
    """
    errors = []
    classes = _algorithm_classes()
    variants = variants or {}
    for option, algo in [*(("--algos", a) for a in algos), *(("--variant", a) for a, _ in variants.values())]:
        if algo not in classes:
            errors.append(f"{option}: unknown algorithm {algo!r} (known: {', '.join(sorted(classes))})")
    errors += [error for env_id in envs if (error := _check_env(env_id)) is not None]
    variant_overrides = {name: (algo, {**hyperparams.get(algo, {}), **own}) for name, (algo, own) in variants.items()}
    for label, (algo, overrides) in {**{a: (a, o) for a, o in hyperparams.items()}, **variant_overrides}.items():
        if algo not in classes or not overrides:
            continue
        accepted = set(inspect.signature(classes[algo].__init__).parameters) - {"self", "env"}
        unknown = sorted(set(overrides) - accepted - ZOO_KEYS)
        if unknown:
            which = label if label == algo else f"{label} ({algo})"
            errors.append(f"--hyperparams: {which} does not take {', '.join(map(repr, unknown))}")
        check = getattr(classes[algo], "check_parameters", None)
        if check is not None:
            errors += [f"--hyperparams: {label}: {message}" for message in check(**overrides)]
    return sorted(set(errors), key=errors.index)


def eval_freq_per_env(
    values: Sequence[str] | None, envs: Sequence[str], n_timesteps: dict[str, int], console: Console | None = None
) -> dict[str, int]:
    """
    ``--eval-freq`` per env. Where the option is not given and its default exceeds a budget, an interval that gives
    about ``EVALUATIONS_PER_SHORT_RUN`` evaluations is used instead, so short grids still draw curves; where a given
    interval exceeds a budget, a warning says that only the final evaluation will be made.
    """
    eval_freq = parse_per_env(values, envs, DEFAULT_EVAL_FREQ, "--eval-freq")
    for env in envs:
        budget = n_timesteps[env]
        if not budget or eval_freq[env] <= budget:
            continue
        if values:
            message = f"--eval-freq {eval_freq[env]} exceeds the {budget}-step budget of {env}: only the final evaluation"
        else:
            eval_freq[env] = max(1, budget // EVALUATIONS_PER_SHORT_RUN)
            message = (
                f"the default --eval-freq {DEFAULT_EVAL_FREQ} exceeds the {budget}-step budget of {env}: "
                f"evaluating every {eval_freq[env]} steps instead"
            )
        (console or Console(stderr=True)).print(f"[yellow]warning[/yellow]: {message}", highlight=False, soft_wrap=True)
    return eval_freq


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
    variants: dict[str, tuple[str, dict[str, Any]]] | None = None,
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
    :param variants: ``{name: (algo, hyperparameter overrides)}`` (see :func:`parse_variants`), run with the base
        algorithm's overrides plus their own, and the seeds ``seeds[name]`` (default: the base algorithm's)
    :return: the runs
    """
    hyperparams = hyperparams or {}
    cells = [(algo, "", hyperparams.get(algo, {}), seeds[algo]) for algo in algos]
    cells += [
        (algo, name, {**hyperparams.get(algo, {}), **own}, seeds.get(name, seeds.get(algo, [])))
        for name, (algo, own) in (variants or {}).items()
    ]
    specs = [
        RunSpec(
            algo=algo,
            env_id=env,
            seed=seed,
            n_timesteps=n_timesteps[env],
            eval_freq=eval_freq[env],
            n_eval_episodes=n_eval_episodes,
            n_threads=n_threads,
            hyperparams=tuple(sorted(overrides.items())),
            save_model=save_model,
            tensorboard=tensorboard,
            device=device,
            variant=variant,
        )
        for env in envs
        for algo, variant, overrides, cell_seeds in cells
        for seed in cell_seeds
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

    :param specs: the runs (see :func:`build_grid`)
    :param results_dir: the results folder (created)
    :param n_workers: parallel runs for the local backend (default: one per core)
    :param backend: ``"local"`` (a process per run on this machine) or ``"dask"`` (a ``distributed`` cluster)
    :param scheduler_address: address of the dask scheduler (``tcp://host:8786``); with ``backend="dask"`` and no
        address, a ``LocalCluster`` is started for the grid
    :param console: where progress goes (default: stdout)
    :return: what was skipped, completed and failed
    :raises ResultsFolderBusy: another process holds the results folder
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
            raise SystemExit(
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
        raise SystemExit("--backend dask needs dask.distributed: pip install 'sb3-meso[dask]'") from e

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
        "--eval-freq",
        nargs="+",
        metavar="N|ENV=N",
        help=f"evaluation interval in env steps (default: {DEFAULT_EVAL_FREQ}, or about {EVALUATIONS_PER_SHORT_RUN} "
        "evaluations where that exceeds the budget)",
    )
    parser.add_argument("--n-eval-episodes", type=int, default=5, help="episodes per evaluation (default: %(default)s)")
    parser.add_argument(
        "--hyperparams",
        nargs="+",
        metavar="ALGO:KEY=VALUE",
        help="override a zoo hyperparameter for one algorithm, e.g. td3:learning_starts=1000 (value read as YAML)",
    )
    parser.add_argument(
        "--variant",
        nargs="+",
        metavar="NAME=ALGO:KEY=VALUE",
        help="also run a variant NAME of ALGO with KEY changed, e.g. meso-pathwise=meso:forward_kl_gradient=pathwise "
        "(repeat with the same NAME to change several keys); it has ALGO's --hyperparams plus its own",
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
    Entry point of ``sb3-meso compare`` / ``python -m sb3_meso.experiments.compare``; exits with status 1 if a run
    failed, 2 if the arguments are wrong (before any run), 130 if interrupted.

    :param argv: command-line arguments (default: ``sys.argv[1:]``)
    """
    args = make_parser().parse_args(argv)
    # soft_wrap: lines are not cut at 80 columns when the output goes to a file (a grid's log)
    console = Console(soft_wrap=True)
    errors: list[str] = []
    hyperparams = parse_hyperparams(args.hyperparams, args.algos, errors)
    variants = parse_variants(args.variant, args.algos, errors)
    errors += validate_grid(args.algos, args.envs, hyperparams, variants)
    if errors:
        console.print("sb3-meso compare: nothing was run; fix these first:", highlight=False)
        for error in errors:
            console.print(f"  - {error}", highlight=False, markup=False, soft_wrap=True)
        sys.exit(2)
    cores = available_cores()
    n_workers = args.n_workers or cores
    n_threads = args.n_threads or max(1, cores // n_workers)
    n_timesteps = parse_per_env(args.n_timesteps, args.envs, 0, "--n-timesteps")
    specs = build_grid(
        algos=args.algos,
        envs=args.envs,
        seeds=parse_algo_seeds(args.algo_seeds, [*args.algos, *variants], args.seeds),
        n_timesteps=n_timesteps,
        eval_freq=eval_freq_per_env(args.eval_freq, args.envs, n_timesteps),
        n_eval_episodes=args.n_eval_episodes,
        n_threads=n_threads,
        hyperparams=hyperparams,
        save_model=not args.no_save_models,
        tensorboard=args.tensorboard,
        device=args.device,
        variants=variants,
    )
    console.print(
        f"{len(specs)} runs ({len(args.algos) + len(variants)} algos and variants x {len(args.envs)} envs x seeds), "
        f"backend {args.backend}, "
        f"{n_workers} workers x {n_threads} torch threads, results in {args.results_dir}",
        highlight=False,
    )
    try:
        summary = run_grid(specs, args.results_dir, n_workers, args.backend, args.scheduler_address, console)
    except ResultsFolderBusy as error:
        console.print(f"sb3-meso compare: {error}", highlight=False, markup=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt as interrupt:
        console.print(
            f"sb3-meso compare: interrupted ({interrupt or 'SIGINT'}); finished runs are kept, the runs in flight are "
            "left as .partial folders, which a rerun of the same command redoes",
            highlight=False,
        )
        sys.exit(130)
    console.print(
        f"done in {summary.wall_time_s / 60:.1f} min: {len(summary.completed)} run(s) finished now, "
        f"{len(summary.skipped)} already finished, {len(summary.failed)} failed",
        highlight=False,
    )
    store = ResultsStore(args.results_dir)
    for spec, error in summary.failed:
        log = store.run_dir(*spec.key) / LOG_FILE
        console.print(f"[red]FAILED[/red] {spec.name}: {error} (log: {log})")
    if summary.failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
