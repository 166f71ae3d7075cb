"""
The results folder of a grid: its layout, staging and atomic commit, the integrity record of each run, the lock,
and iteration over runs. ``sb3-meso compare`` writes through it and ``sb3-meso report`` reads through it.

Layout::

    <results>/.sb3-meso.lock                    held by the one compare process writing the folder
    <results>/<env>/<algo>/seed_<seed>/         a committed run: run.json, evaluations.csv, action_diffs.csv,
                                                log.txt, zoo/ (the zoo's own output)
    <results>/<env>/<algo>/seed_<seed>.partial  a run in flight, or one a crash interrupted (redone by a rerun)

A run is written into its ``.partial`` folder, its ``run.json`` (with the integrity record) is written last, and the
folder is renamed into place: a run folder without ``run.json`` never exists. The integrity record lists the size,
SHA-256 and row count of the run's CSV files and the last evaluation's timestep; a run counts as finished only when
its record matches the files on disk and its last evaluation reached the run's budget.
"""

from __future__ import annotations

import contextlib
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

from sb3_meso.callbacks import ACTION_DIFFS_FILE, EVALUATIONS_FILE

RUN_FILE = "run.json"
PARTIAL_SUFFIX = ".partial"
LOCK_FILE = ".sb3-meso.lock"
LOG_FILE = "log.txt"
# The files whose integrity each run records (the ones the report reads)
RECORDED_FILES = (EVALUATIONS_FILE, ACTION_DIFFS_FILE)


class ResultsFolderBusy(RuntimeError):
    """Another process holds the results folder's lock."""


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


def _file_record(path: Path) -> dict[str, Any]:
    data = path.read_bytes()
    # Data rows: lines after the header
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(), "rows": max(data.count(b"\n") - 1, 0)}


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


def _evaluation_timesteps(path: Path) -> list[int]:
    """The ``timesteps`` column of an ``evaluations.csv``; ``ValueError`` naming the file if it cannot be read."""
    lines = path.read_text().splitlines()
    if not lines:
        raise ValueError(f"{path.name}: empty file")
    header = lines[0].split(",")
    if "timesteps" not in header:
        raise ValueError(f"{path.name}: no 'timesteps' column")
    column = header.index("timesteps")
    try:
        return [int(float(line.split(",")[column])) for line in lines[1:] if line]
    except (ValueError, IndexError):
        raise ValueError(f"{path.name}: a row is cut or not numbers") from None


class ResultsStore:
    """
    The results folder of a grid (see the module docstring for the layout).

    :param root: the folder
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    # --- layout -----------------------------------------------------------------------------------------

    def run_dir(self, env_id: str, algo: str, seed: int) -> Path:
        """:return: the folder of a committed run"""
        return self.root / env_id / algo / f"seed_{seed}"

    def staging_dir(self, env_id: str, algo: str, seed: int) -> Path:
        """:return: the folder a run is written into before it is committed"""
        final = self.run_dir(env_id, algo, seed)
        return final.with_name(final.name + PARTIAL_SUFFIX)

    # --- the lock ---------------------------------------------------------------------------------------

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """
        Hold the folder's lock: one writer at a time. Raises :class:`ResultsFolderBusy` at once if another process
        holds it. The operating system releases it if the holder dies, however it dies.
        """
        self.root.mkdir(parents=True, exist_ok=True)
        file_lock = FileLock(self.root / LOCK_FILE)
        try:
            file_lock.acquire(timeout=0)
        except Timeout:
            raise ResultsFolderBusy(
                f"{self.root} is in use by another `sb3-meso compare` (it holds {self.root / LOCK_FILE}); "
                "wait for it to finish, or use another --results-dir"
            ) from None
        try:
            yield
        finally:
            file_lock.release()

    # --- writing (under the lock) -----------------------------------------------------------------------

    def begin(self, env_id: str, algo: str, seed: int) -> Path:
        """Empty the run's staging folder (a crashed attempt's leftovers) and return it, created."""
        staging = self.staging_dir(env_id, algo, seed)
        if staging.exists():
            shutil.rmtree(staging)
        staging.mkdir(parents=True)
        return staging

    def discard_staging(self, env_id: str, algo: str, seed: int) -> None:
        """Remove a run's staging folder, if any."""
        staging = self.staging_dir(env_id, algo, seed)
        if staging.exists():
            shutil.rmtree(staging)

    def commit(self, env_id: str, algo: str, seed: int, info: dict[str, Any]) -> dict[str, Any]:
        """
        Write ``run.json`` (``info`` plus the integrity record) into the staging folder, last, then rename the folder
        into place, replacing an earlier failed attempt.

        :return: the ``run.json`` written
        """
        staging = self.staging_dir(env_id, algo, seed)
        info = {**info, "integrity": self.integrity_record(staging)}
        _write_json_atomic(staging / RUN_FILE, info)
        final = self.run_dir(env_id, algo, seed)
        if final.exists():
            shutil.rmtree(final)
        os.replace(staging, final)
        return info

    def record_failure(self, env_id: str, algo: str, seed: int, info: dict[str, Any]) -> dict[str, Any]:
        """Commit a run that died without writing its ``run.json`` (its log, if any, stays with it)."""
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
        """:return: the committed run, checked, or ``None`` if there is none"""
        path = self.run_dir(env_id, algo, seed)
        return self._read(path) if path.is_dir() else None

    def runs(self) -> Iterator[StoredRun]:
        """Every committed run of the folder, checked, in a stable order (staging folders are not runs)."""
        for path in sorted(self.root.glob("*/*/seed_*")):
            if path.is_dir() and not path.name.endswith(PARTIAL_SUFFIX):
                yield self._read(path)

    @staticmethod
    def _read(path: Path) -> StoredRun:
        try:
            info = json.loads((path / RUN_FILE).read_text())
            if not isinstance(info, dict):
                raise ValueError("not a JSON object")
        except OSError:
            return StoredRun(path, None, [f"{RUN_FILE}: missing or unreadable"])
        except ValueError as error:
            return StoredRun(path, None, [f"{RUN_FILE}: not valid JSON ({error})"])
        if info.get("status") != "ok":
            return StoredRun(path, info)
        return StoredRun(path, info, ResultsStore.problems(path, info))

    @staticmethod
    def problems(path: Path, info: dict[str, Any]) -> list[str]:
        """
        Why a finished run's files cannot be used: they differ from its integrity record, cannot be read, repeat
        an evaluation, or stop before the budget. Runs written before sb3-meso recorded integrity are checked for
        the rest.
        """
        found = []
        record = info.get("integrity")
        if record is not None:
            for name, expected in record.get("files", {}).items():
                file = path / name
                if not file.is_file():
                    found.append(f"{name}: missing")
                elif _file_record(file) != expected:
                    actual = _file_record(file)
                    found.append(
                        f"{name}: differs from its integrity record ({actual['rows']} rows, {actual['bytes']} bytes; "
                        f"recorded {expected['rows']} rows, {expected['bytes']} bytes)"
                    )
        try:
            timesteps = _evaluation_timesteps(path / EVALUATIONS_FILE)
        except OSError:
            return [*found, f"{EVALUATIONS_FILE}: missing or unreadable"]
        except ValueError as error:
            return [*found, str(error)]
        budget = info.get("n_timesteps")
        if not timesteps:
            found.append(f"{EVALUATIONS_FILE}: no evaluation")
        elif any(later <= earlier for earlier, later in itertools.pairwise(timesteps)):
            found.append(f"{EVALUATIONS_FILE}: evaluations repeat or go back in time (duplicate rows)")
        elif budget is not None and timesteps[-1] < int(budget):
            found.append(f"{EVALUATIONS_FILE}: last evaluation at step {timesteps[-1]}, before the budget {budget}")
        return found
