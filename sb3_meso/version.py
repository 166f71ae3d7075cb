import hashlib
from functools import cache
from pathlib import Path

__version__ = "0.1.0"

# The package's modules that decide a number a run computes: the algorithms and their losses, the paper's measures,
# the exact checkpoints a run resumes from and their format, the zoo plumbing that builds a run and reads its spec,
# and the runner that trains it. A folder (ending in "/") stands for every module below it. Everything else (the report and its
# statistics, the grid's planning and scheduling, the results store, the command line, the names of the results
# files) only reads, presents, schedules or stores results: editing it changes no number, so runs written before and
# after the edit still pool, and checkpoints still resume.
TRAINING_CODE = (
    "callbacks.py",
    "checkpoint.py",
    "state_format.py",
    "train.py",
    "zoo.py",
    "common/",
    "meso/",
    "meso_crossq/",
    "meso_tqc/",
    "experiments/runner.py",
    "experiments/spec.py",
)


def is_training_code(name: str) -> bool:
    """Whether the module ``name`` (its path in the package, ``experiments/runner.py``) is in :data:`TRAINING_CODE`."""
    return any(name == entry or (entry.endswith("/") and name.startswith(entry)) for entry in TRAINING_CODE)


def code_digest(root: Path) -> str:
    """
    The SHA-256 (first 16 hex digits) of the training code (:data:`TRAINING_CODE`) of a package folder, file by file.

    :param root: the folder of an ``sb3_meso`` package
    :return: the digest
    """
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        name = path.relative_to(root).as_posix()
        if is_training_code(name):
            digest.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


@cache
def training_code_digest() -> str:
    """
    The digest of this package's training code (:func:`code_digest`): equal digests mean the same code computed the
    runs. ``run.json`` and each checkpoint record it, so that a run is never resumed, or pooled with others, across a
    change of the code that trains, even one that keeps the version number.

    :return: the digest
    """
    return code_digest(Path(__file__).parent)
