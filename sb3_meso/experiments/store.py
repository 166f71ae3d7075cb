"""
The results folder of a grid: its layout, staging and atomic commit, the integrity record of each run, the lock,
and iteration over runs. ``sb3-meso compare`` writes through it and ``sb3-meso report`` reads through it.

Layout::

    <results>/.sb3-meso.lock                    held by the one compare process writing the folder
    <results>/<env>/<algo>/seed_<seed>/         a committed run: run.json, evaluations.csv, action_diffs.csv,
                                                log.txt, zoo/ (the zoo's own output)
    <results>/<env>/<algo>/seed_<seed>.partial  a run in flight, or one a stop interrupted (a rerun resumes it)

A committed run is finished (``status`` ``ok``), failed (``error``), or **paused** (``paused``): stopped at a stage
of its budget (``compare --until``) with its exact checkpoints in ``checkpoints/``, which a later invocation
continues from. A paused run's files are checked as a finished run's, against the step it paused at.

``<env>`` is the environment id with the ``/`` of a namespace written ``+`` (``ns/Env-v0`` is ``ns+Env-v0``, see
:func:`env_folder`), ``<algo>`` the algorithm's or variant's name. Nothing is written or deleted through a symbolic
link below ``<results>`` (:class:`ResultsFolderUnusable`).

A run is written into its ``.partial`` folder, its ``run.json`` (with the integrity record) is written last, and the
folder is renamed into place: a run folder without ``run.json`` never exists. The integrity record lists the size,
SHA-256 and row count of the run's CSV files and the last evaluation's timestep; a run counts as finished only when
its record matches the files on disk and its last evaluation reached the run's budget (a paused run's: its stage).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import itertools
import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from filelock import FileLock, Timeout

from sb3_meso.evaluation_files import ACTION_DIFFS_FILE, EVALUATIONS_FILE
from sb3_meso.files import links_below, write_file

RUN_FILE = "run.json"
PARTIAL_SUFFIX = ".partial"
LOCK_FILE = ".sb3-meso.lock"
LOG_FILE = "log.txt"
# A run's exact checkpoints, in its staging folder while it runs (sb3_meso.checkpoint); a finished run has none
CHECKPOINTS_DIR = "checkpoints"
# The files whose integrity each run records (the ones the report reads)
RECORDED_FILES = (EVALUATIONS_FILE, ACTION_DIFFS_FILE)
# What run.json records about the circumstances of one run rather than about its experiment (dotted: a key of a
# nested object). Runs that differ only here are one configuration; every other recorded key is a setting
# (StoredRun.settings). The numerics libraries' versions are circumstances: they can change the digits, not the
# experiment, while the algorithm's and the environments' packages (sb3_meso, SB3, the zoo, Gymnasium) are settings.
PER_RUN_KEYS = frozenset(
    {
        "seed",
        "spec.seed",
        "status",
        "error",
        "traceback",
        "exit_code",
        "log",
        "integrity",
        "host",
        "started_at",
        "finished_at",
        "wall_time_s",
        "n_threads",
        "device",
        "save_model",
        "tensorboard",
        "versions.python",
        "versions.torch",
        "versions.numpy",
        # the machine's instruction set: the same experiment on an AVX2 or an AVX-512 machine (the numeric switches
        # that are settings, compiled or eager, bf16, device, are the rest of "numerics")
        "numerics.instruction_set",
        # exact checkpoints change no number: how often a run took them, and whether it was resumed from one
        "checkpoint_freq",
        "checkpoint_dir",
        "resumed",
        "checkpoint_refused",
        # how far one invocation takes a run (compare --until): the stage, not the experiment, whose schedule is
        # the budget's
        "until",
        # what a run did, not what it was asked to do
        "trained_steps",
        "gradient_steps",
        "paused_at",
        "stages",
    }
)
# Settings that run.json did not record before they existed, with the value such runs had: a run written then is
# one configuration with a run written now
SETTING_DEFAULTS = {"variant": ""}
NOT_FOLLOWED = "a symbolic link (not followed: runs are read only from real folders and files in the results folder)"


def _link_refusal(path: Path) -> str:
    """Why ``path``, a symbolic link below the results folder, stops a write there."""
    return (
        f"{path} is a symbolic link (to {os.readlink(path)}): sb3-meso compare does not read, write or delete through "
        "links in a results folder; replace it by a real file or folder, or use another `results_dir`"
    )


class ResultsFolderBusy(RuntimeError):
    """Another process holds the results folder's lock."""


class ResultsFolderUnusable(OSError):
    """
    The results folder cannot be written where a run needs it: it is a file, read-only, below a file, or a path in
    it is a symbolic link (which a replace or delete would follow out of the folder).
    """


# Written for the "/" of a namespaced environment id: not a character of Gymnasium's ids, so the id can be read back
ENV_NAMESPACE_SEPARATOR = "+"


def env_folder(env_id: str) -> str:
    """
    The folder name of an environment in the layout: its id, with a namespace's ``/`` written
    :data:`ENV_NAMESPACE_SEPARATOR`, so that ``ns/Env-v0`` is one folder like every other id.

    :param env_id: a Gymnasium environment id
    :return: one path component
    :raises ValueError: the id cannot be one folder (empty, ``.``, ``..``, or a ``\\`` or NUL in it)
    """
    name = env_id.replace("/", ENV_NAMESPACE_SEPARATOR)
    if name in ("", ".", "..") or "\\" in name or "\0" in name:
        raise ValueError(f"environment id {env_id!r} cannot be a folder of the results layout")
    return name


@dataclass
class StoredRun:
    """
    One committed run as found on disk.

    :param path: the run's folder
    :param info: the content of its ``run.json`` (``None`` if unreadable)
    :param problems: why the run cannot be used (empty when it can)
    """

    path: Path
    info: dict[str, Any] | None
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """A finished run whose files match its integrity record and reach its budget."""
        return not self.problems and self.info is not None and self.info.get("status") == "ok"

    @property
    def paused(self) -> bool:
        """A paused run whose files match its integrity record and reach the step it paused at."""
        return not self.problems and self.info is not None and self.info.get("status") == "paused"

    @property
    def reached(self) -> int | None:
        """The step a usable run reached: a finished run's budget, a paused run's stage (``None`` otherwise)."""
        if self.ok:
            return int(self.info["n_timesteps"])  # type: ignore[index]
        return int(self.info["paused_at"]) if self.paused else None  # type: ignore[index]

    @property
    def settings(self) -> dict[str, str]:
        """
        The run's configuration as its ``run.json`` records it: every key but :data:`PER_RUN_KEYS`, nested objects
        flattened to dotted keys (``hyperparams.beta``), each value as JSON text. Runs of one cell (environment and
        algorithm) are one experiment only when these are equal.
        """
        return _flat_settings({**SETTING_DEFAULTS, **(self.info or {})}, "")


def differing_settings(*settings: dict[str, str]) -> list[str]:
    """
    The rule that a cell holds one configuration, in one place: the keys whose values are not the same in all of
    ``settings`` (:attr:`StoredRun.settings` of runs, or of runs asked for); a key that some lack differs.

    :return: the keys, sorted (empty when the settings are one configuration)
    """
    keys = sorted(set().union(*settings))
    return [key for key in keys if len({one.get(key) for one in settings}) > 1]


def _file_record(path: Path) -> dict[str, Any]:
    data = path.read_bytes()
    # Data rows: lines after the header
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(), "rows": max(data.count(b"\n") - 1, 0)}


def _csv_rows(path: Path) -> list[list[str]]:
    """
    The rows of a CSV file a run wrote, header first, split at commas (its fields are numbers).

    :raises ValueError: naming the file, when it is empty or a row is cut: the writer ends every row with a line
        end and writes every field, so a file cut anywhere shows, even without an integrity record
    """
    if not path.is_file():  # a FIFO in a crafted folder would block the read forever
        raise FileNotFoundError(errno.ENOENT, "missing or not a file", str(path))
    text = path.read_text()
    rows = [line.split(",") for line in text.splitlines() if line]
    if not rows:
        raise ValueError(f"{path.name}: empty file")
    if not text.endswith("\n"):
        raise ValueError(f"{path.name}: the last row is cut (no line end)")
    for number, row in enumerate(rows[1:], start=1):
        if len(row) != len(rows[0]):
            raise ValueError(f"{path.name}: row {number} has {len(row)} fields, the header {len(rows[0])}")
    return rows


def _cut_rows(path: Path) -> list[str]:
    """:return: why the CSV file ``path`` cannot be read whole (see :func:`_csv_rows`), empty when it can"""
    try:
        _csv_rows(path)
    except OSError:
        return [f"{path.name}: unreadable or not a file"]
    except ValueError as error:
        return [str(error)]
    return []


def _evaluation_timesteps(path: Path) -> list[int]:
    """The ``timesteps`` column of an ``evaluations.csv``; ``ValueError`` naming the file if it cannot be read."""
    header, *rows = _csv_rows(path)
    if "timesteps" not in header:
        raise ValueError(f"{path.name}: no 'timesteps' column")
    column = header.index("timesteps")
    try:
        return [int(float(row[column])) for row in rows]
    except (ValueError, OverflowError):
        raise ValueError(f"{path.name}: a timestep is not a number") from None


def _flat_settings(info: dict[str, Any], prefix: str) -> dict[str, str]:
    """``info`` without :data:`PER_RUN_KEYS`, nested objects as dotted keys, values as JSON text (see ``settings``)."""
    flat = {}
    for key, value in info.items():
        dotted = f"{prefix}{key}"
        if dotted in PER_RUN_KEYS:
            continue
        if isinstance(value, dict):
            flat.update(_flat_settings(value, f"{dotted}."))
        else:
            flat[dotted] = json.dumps(value, sort_keys=True, default=str)
    return flat


def _is_number(value: Any) -> bool:
    # JSON's true and false are not numbers, although Python's bool is an int
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_file_name(name: Any) -> bool:
    """Whether ``name`` names a file directly inside a folder: no separator, not ``.``, ``..``, empty or with NUL."""
    return isinstance(name, str) and name not in ("", ".", "..") and not any(c in name for c in "/\\\0")


def _is_file_record(record: Any) -> bool:
    """Whether ``record`` has the shape of :func:`_file_record`'s result."""
    return (
        isinstance(record, dict)
        and set(record) == {"bytes", "sha256", "rows"}
        and _is_number(record["bytes"])
        and _is_number(record["rows"])
        and isinstance(record["sha256"], str)
    )


def _field_problems(info: dict[str, Any]) -> list[str]:
    """
    What a finished or paused run's ``run.json`` lacks of the fields a reader relies on: the budget, the wall time,
    and a paused run's stage.
    """
    found = []
    if info.get("status") == "paused":
        stage = info.get("paused_at")
        if type(stage) is not int or stage < 1:
            found.append(f"{RUN_FILE}: a paused run whose paused_at is {stage!r:.40}, not a step")
    budget = info.get("n_timesteps")
    if budget is None:
        # Without it (and without an integrity record, in old runs) a run cut after any evaluation would pass
        found.append(f"{RUN_FILE}: no n_timesteps (the budget), so the run cannot be checked for completeness")
    elif type(budget) is not int or budget < 1:
        found.append(f"{RUN_FILE}: n_timesteps is {budget!r:.40}, not a number of steps")
    wall_time = info.get("wall_time_s")
    if not _is_number(wall_time):
        found.append(f"{RUN_FILE}: wall_time_s is {'missing' if wall_time is None else repr(wall_time)[:40]}")
    return found


def _readable_record(path: Path) -> dict[str, Any] | None:
    """:func:`_file_record` of ``path``, or ``None`` if it cannot be read."""
    try:
        return _file_record(path)
    except OSError:
        return None


def _integrity_problems(path: Path, record: Any) -> list[str]:
    """Why a run's files do not match its integrity record, or why the record itself cannot be used."""
    files = record.get("files") if isinstance(record, dict) else None
    if not isinstance(files, dict):
        return [f"{RUN_FILE}: the integrity record is {record!r:.60}, not {{'files': {{name: record}}}}"]
    # A file the report reads must be vouched for: a record that leaves one out would let any content through
    found = [f"{name}: not in the integrity record" for name in RECORDED_FILES if name not in files and (path / name).exists()]
    for name, expected in files.items():
        if not _is_file_name(name):
            # Read it and a crafted record would make the report read any file of the machine
            found.append(f"{RUN_FILE}: the integrity record names {name!r:.60}, not a file of the run folder")
            continue
        file = path / name
        if not _is_file_record(expected):
            found.append(f"{RUN_FILE}: the integrity record of {name} is {expected!r:.60}, not a file record")
        elif file.is_symlink():
            found.append(f"{name}: {NOT_FOLLOWED}")
        elif not file.is_file():
            found.append(f"{name}: missing")
        elif (actual := _readable_record(file)) is None:
            found.append(f"{name}: unreadable")
        elif actual != expected:
            found.append(
                f"{name}: differs from its integrity record ({actual['rows']} rows, {actual['bytes']} bytes; "
                f"recorded {expected['rows']} rows, {expected['bytes']} bytes)"
            )
    return found


class ResultsStore:
    """
    The results folder of a grid (see the module docstring for the layout).

    :param root: the folder
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    # --- layout -----------------------------------------------------------------------------------------

    def run_dir(self, env_id: str, algo: str, seed: int) -> Path:
        """
        :return: the folder of a committed run
        :raises ValueError: ``env_id`` or ``algo`` cannot be one folder of the layout
        """
        if algo in ("", ".", "..") or "/" in algo or "\\" in algo or "\0" in algo:
            raise ValueError(f"algorithm or variant name {algo!r} cannot be a folder of the results layout")
        return self.root / env_folder(env_id) / algo / f"seed_{int(seed)}"

    def staging_dir(self, env_id: str, algo: str, seed: int) -> Path:
        """:return: the folder a run is written into before it is committed"""
        final = self.run_dir(env_id, algo, seed)
        return final.with_name(final.name + PARTIAL_SUFFIX)

    def parked_checkpoints_dir(self, env_id: str, algo: str, seed: int) -> Path:
        """
        :return: where :meth:`begin` parks a stopped attempt's checkpoints while it empties the staging folder (a
            hidden name beside it: no run of the layout)
        """
        staging = self.staging_dir(env_id, algo, seed)
        return staging.with_name(f".{staging.name}.{CHECKPOINTS_DIR}")

    def log_file(self, env_id: str, algo: str, seed: int) -> Path | None:
        """
        :return: the run's latest ``log.txt`` where it is: in its staging folder when the run could not be committed
            (its ``run.json`` could not be written, say; the committed folder may hold an earlier attempt's), else in
            its committed folder; ``None`` if it has none
        """
        return next(
            (
                folder / LOG_FILE
                for folder in (self.staging_dir(env_id, algo, seed), self.run_dir(env_id, algo, seed))
                if (folder / LOG_FILE).is_file()
            ),
            None,
        )

    def check_writable(self, env_id: str, algo: str, seed: int) -> None:
        """
        Refuse to write a run where a write or delete could leave the results folder, or could not happen: a
        symbolic link below the root on the way to the run's folders or to its checkpoint folders (in the run's
        folder, its staging folder, and parked beside it), or anywhere inside those checkpoint folders (a resume
        would read through it, a replace or delete would follow it), or an existing folder on that way that is not
        a writable folder. A link is named, never deleted.

        :raises ResultsFolderUnusable: with the path and why
        """
        run, staging = self.run_dir(env_id, algo, seed), self.staging_dir(env_id, algo, seed)
        for target in (run, staging):
            self._check_way(target, f"the run {algo}/{env_id}/{seed} cannot be written")
        for checkpoints in (self.parked_checkpoints_dir(env_id, algo, seed), staging / CHECKPOINTS_DIR, run / CHECKPOINTS_DIR):
            self.check_checkpoint_folder(checkpoints)

    def check_checkpoint_folder(self, folder: Path) -> None:
        """
        Refuse a folder of exact checkpoints below the root that a link leads to, or that holds a link anywhere
        (``reached``, ``replay_buffer``, a checkpoint or a file of one): a resume would read through it, and the
        next checkpoint would write or delete through it.

        :param folder: the checkpoint folder, below the root (it need not exist)
        :raises ResultsFolderUnusable: naming the link
        """
        self._check_way(folder, f"the checkpoints in {folder} cannot be written")
        links = links_below(folder) if folder.is_dir() else []
        if links:
            raise ResultsFolderUnusable(_link_refusal(links[0]))

    def _check_way(self, target: Path, cannot: str) -> None:
        """Refuse a link, or an existing entry that is not a writable folder, from below the root down to ``target``."""
        path = self.root
        for part in target.relative_to(self.root).parts:
            path = path / part
            if path.is_symlink():
                raise ResultsFolderUnusable(_link_refusal(path))
            if path.exists() and not (path.is_dir() and os.access(path, os.W_OK | os.X_OK)):
                why = "is not a folder" if not path.is_dir() else "is not writable"
                raise ResultsFolderUnusable(f"{path} {why}: {cannot}")

    # --- the lock ---------------------------------------------------------------------------------------

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """
        Hold the folder's lock: one writer at a time. Raises :class:`ResultsFolderBusy` at once if another process
        holds it. The operating system releases it if the holder dies, however it dies.
        """
        lock_path = self.root / LOCK_FILE
        try:
            if self.root.exists() and not self.root.is_dir():
                raise ResultsFolderUnusable("it is not a folder")
            self.root.mkdir(parents=True, exist_ok=True)
            if lock_path.is_symlink():  # older filelock versions open (and truncate) a link's target
                raise ResultsFolderUnusable(f"{lock_path} is a symbolic link")
            if not os.access(self.root, os.W_OK | os.X_OK):
                raise PermissionError(f"{self.root} is not writable")
            file_lock = FileLock(lock_path)
            file_lock.acquire(timeout=0)
        except Timeout:
            raise ResultsFolderBusy(
                f"{self.root} is in use by another `sb3-meso compare` (it holds {lock_path}); "
                "wait for it to finish, or use another `results_dir`"
            ) from None
        except OSError as error:
            # A file, a path below a file, a read-only folder: one line, not a traceback
            reason = error if isinstance(error, ResultsFolderUnusable) or not error.strerror else error.strerror
            raise ResultsFolderUnusable(
                f"{self.root} cannot be used as a results folder ({reason}); use another `results_dir`"
            ) from None
        try:
            yield
        finally:
            file_lock.release()

    # --- writing (under the lock) -----------------------------------------------------------------------

    def begin(self, env_id: str, algo: str, seed: int) -> Path:
        """
        Empty the run's staging folder (a crashed attempt's leftovers) and return it, created. The exact checkpoints
        of a stopped attempt, left in the staging folder by a kill of ``compare`` or in the run's failure record by
        a kill of the run, move into it first, so that the run resumes from them.
        """
        from sb3_meso.checkpoint import checkpoint_dirs

        self.check_writable(env_id, algo, seed)
        staging = self.staging_dir(env_id, algo, seed)
        failed = self.run_dir(env_id, algo, seed)
        # Parked beside the staging folder while it is emptied; a kill between the moves leaves them there, and the
        # next attempt takes them from there
        parked = self.parked_checkpoints_dir(env_id, algo, seed)
        sources = [parked, staging / CHECKPOINTS_DIR, failed / CHECKPOINTS_DIR]
        kept = next((source for source in sources if checkpoint_dirs(source)), None)
        if kept != parked:
            if parked.exists():
                shutil.rmtree(parked)
            if kept is not None:
                os.replace(kept, parked)
        if staging.exists():
            shutil.rmtree(staging)
        staging.mkdir(parents=True)
        if kept is not None:
            os.replace(parked, staging / CHECKPOINTS_DIR)
        return staging

    def discard_staging(self, env_id: str, algo: str, seed: int) -> None:
        """Remove a run's staging folder, if any."""
        self.check_writable(env_id, algo, seed)
        staging = self.staging_dir(env_id, algo, seed)
        if staging.exists():
            shutil.rmtree(staging)

    def commit(self, env_id: str, algo: str, seed: int, info: dict[str, Any]) -> dict[str, Any]:
        """
        Write ``run.json`` (``info`` plus the integrity record) into the staging folder, last, then rename the folder
        into place, replacing an earlier failed attempt.

        :return: the ``run.json`` written
        """
        self.check_writable(env_id, algo, seed)
        staging = self.staging_dir(env_id, algo, seed)
        info = {**info, "integrity": self.integrity_record(staging)}
        write_file(staging / RUN_FILE, json.dumps(info, indent=2, sort_keys=True, default=str).encode())
        final = self.run_dir(env_id, algo, seed)
        if final.exists():
            shutil.rmtree(final)
        os.replace(staging, final)
        return info

    def record_failure(self, env_id: str, algo: str, seed: int, info: dict[str, Any]) -> dict[str, Any]:
        """Commit a run that died without writing its ``run.json`` (its log, if any, stays with it)."""
        self.check_writable(env_id, algo, seed)
        staging = self.staging_dir(env_id, algo, seed)
        staging.mkdir(parents=True, exist_ok=True)
        return self.commit(env_id, algo, seed, {**info, "status": "error"})

    def write_files(self, env_id: str, algo: str, seed: int, files: dict[str, bytes]) -> Path:
        """
        Write a run's files (from a remote worker) into its staging folder, refusing any path that would land
        outside it.

        :param files: ``{path relative to the run folder: bytes}``
        :return: the staging folder
        """
        staging = self.begin(env_id, algo, seed).resolve()
        for relative, data in files.items():
            path = (staging / relative).resolve()
            if staging not in path.parents:
                raise ValueError(f"refusing to write {relative!r}: it is outside the run folder {staging}")
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        return staging

    @staticmethod
    def integrity_record(run_path: Path) -> dict[str, Any]:
        """Size, SHA-256 and row count of the run's recorded files, and the last evaluation's timestep."""
        record: dict[str, Any] = {"files": {}}
        for name in RECORDED_FILES:
            if (run_path / name).is_file():
                record["files"][name] = _file_record(run_path / name)
        with contextlib.suppress(OSError, ValueError):
            timesteps = _evaluation_timesteps(run_path / EVALUATIONS_FILE)
            record["final_timestep"] = timesteps[-1] if timesteps else None
        return record

    # --- reading ----------------------------------------------------------------------------------------

    def read(self, env_id: str, algo: str, seed: int) -> StoredRun | None:
        """
        :return: the committed run, checked, or ``None`` if there is none; one reached through a symbolic link
            below the root is returned damaged, unread
        """
        path = self.run_dir(env_id, algo, seed)
        if any(self.root in link.parents and link.is_symlink() for link in (path, *path.parents)):
            return StoredRun(path, None, [f"on the way to it, {NOT_FOLLOWED}"])
        return self._read(path) if path.is_dir() else None

    def runs(self) -> Iterator[StoredRun]:
        """
        Every run folder of the layout, checked, in a stable order (staging folders are not runs). Nothing is read
        through a symbolic link: a link where a layout folder belongs, and a ``seed_*`` entry that is a link or not
        a folder, are yielded as damaged runs. A folder whose ``run.json`` describes another run (a copy such as
        ``seed_0.bak``, or a moved run) is damaged too (see :meth:`_read`).
        """
        yield from self._walk(self.root, depth=2)

    def _walk(self, folder: Path, depth: int) -> Iterator[StoredRun]:
        """
        The runs below ``folder``: its ``seed_*`` entries at ``depth`` 0, else those of its real subfolders.

        :param folder: a folder of the layout
        :param depth: how many layout levels lie between ``folder`` and its runs' folders
        """
        try:
            entries = sorted(folder.iterdir())
        except OSError as error:
            yield StoredRun(folder, None, [f"cannot be listed ({error.strerror or error})"])
            return
        for entry in entries:
            if depth > 0:
                # Files beside the layout's folders (report.md, the lock) are no runs; a link to a folder may hold some
                if entry.is_symlink() and entry.is_dir():
                    yield StoredRun(entry, None, [NOT_FOLLOWED])
                elif not entry.is_symlink() and entry.is_dir():
                    yield from self._walk(entry, depth - 1)
            elif entry.name.startswith("seed_") and not entry.name.endswith(PARTIAL_SUFFIX):
                if entry.is_symlink():
                    yield StoredRun(entry, None, [NOT_FOLLOWED])
                elif not entry.is_dir():
                    yield StoredRun(entry, None, ["not a folder"])
                else:
                    yield self._read(entry)

    def _read(self, path: Path) -> StoredRun:
        """The run in ``path``, a real folder of the layout, checked (:meth:`problems` when it finished)."""
        run_file = path / RUN_FILE
        if run_file.is_symlink():
            return StoredRun(path, None, [f"{RUN_FILE}: {NOT_FOLLOWED}"])
        try:
            if not run_file.is_file():  # a FIFO would block the read forever
                raise FileNotFoundError(run_file)
            info = json.loads(run_file.read_text())
            if not isinstance(info, dict):
                raise ValueError("not a JSON object")
        except OSError:
            return StoredRun(path, None, [f"{RUN_FILE}: missing or unreadable"])
        except ValueError as error:
            return StoredRun(path, None, [f"{RUN_FILE}: not valid JSON ({error})"])
        found = self._layout_problems(path, info)
        if not found and info.get("status") in ("ok", "paused"):
            found = self.problems(path, info)
        return StoredRun(path, info, found)

    def _layout_problems(self, path: Path, info: dict[str, Any]) -> list[str]:
        """
        Why ``run.json`` does not describe the run whose folder holds it: its environment, algorithm (or variant)
        and seed must name exactly this folder. A copy (``seed_0.bak``, ``cp -r seed_0 seed_7``) or a run moved to
        another algorithm's folder does not, and counting it would count one run twice or under a wrong name.
        """
        env_id, algo, variant, seed = (info.get(key) for key in ("env_id", "algo", "variant", "seed"))
        label = variant or algo
        names = (env_id, algo, label)
        if not (all(isinstance(name, str) for name in names) and variant in (None, "", label) and type(seed) is int):
            return [f"{RUN_FILE}: env_id, algo, variant or seed is missing or of the wrong type"]
        try:
            recorded = self.run_dir(env_id, label, seed)
        except ValueError as error:
            return [f"{RUN_FILE}: {error}"]
        if recorded != path:
            return [
                f"{RUN_FILE} describes the run {label}/{env_id}/{seed}, whose folder is "
                f"{recorded.relative_to(self.root)}, not this one (a copy, or a run moved)"
            ]
        return []

    @staticmethod
    def problems(path: Path, info: dict[str, Any]) -> list[str]:
        """
        Why a finished (or paused) run cannot be used: its ``run.json`` lacks its budget or wall time, its integrity
        record is malformed or names a file outside the run folder, its files are symbolic links, differ from the
        record, cannot be read, cut a row, repeat an evaluation, or stop before the budget (a paused run's: before
        the step it paused at). Runs written before sb3-meso recorded integrity are checked for the rest.

        :param path: the run's folder
        :param info: its ``run.json``
        :return: the problems, empty when the run can be used
        """
        found = _field_problems(info)
        links = [f"{name}: {NOT_FOLLOWED}" for name in RECORDED_FILES if (path / name).is_symlink()]
        if links:
            return [*found, *links]
        record = info.get("integrity")
        if record is not None:
            found += _integrity_problems(path, record)
        if (path / ACTION_DIFFS_FILE).exists():
            found += _cut_rows(path / ACTION_DIFFS_FILE)
        try:
            timesteps = _evaluation_timesteps(path / EVALUATIONS_FILE)
        except OSError:
            return [*found, f"{EVALUATIONS_FILE}: missing or unreadable"]
        except ValueError as error:
            return [*found, str(error)]
        paused = info.get("status") == "paused"
        reached = info.get("paused_at") if paused else info.get("n_timesteps")
        if not timesteps:
            found.append(f"{EVALUATIONS_FILE}: no evaluation")
        elif any(later <= earlier for earlier, later in itertools.pairwise(timesteps)):
            found.append(f"{EVALUATIONS_FILE}: evaluations repeat or go back in time (duplicate rows)")
        elif type(reached) is int and timesteps[-1] < reached and not paused:
            found.append(f"{EVALUATIONS_FILE}: last evaluation at step {timesteps[-1]}, before the budget {reached}")
        elif type(reached) is int and timesteps[-1] > reached and paused:
            found.append(f"{EVALUATIONS_FILE}: an evaluation at step {timesteps[-1]}, past the step {reached} it paused at")
        return found
