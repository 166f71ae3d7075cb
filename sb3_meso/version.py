import hashlib
from functools import cache
from pathlib import Path

__version__ = "0.1.0"

# The package's modules that only read, present, schedule or store results: changing them changes no number a run
# computes. Every other module (the algorithms, the metrics, the zoo plumbing, the runner, the checkpoints) is
# training code.
NOT_TRAINING_CODE = frozenset(
    {
        "cli.py",
        "enjoy.py",
        "version.py",
        "experiments/__init__.py",
        "experiments/backends.py",
        "experiments/compare.py",
        "experiments/grid.py",
        "experiments/report.py",
        "experiments/store.py",
    }
)


@cache
def training_code_digest() -> str:
    """
    The SHA-256 (first 16 hex digits) of the package's training code, file by file: equal digests mean the same
    code computed the runs. ``run.json`` and each checkpoint record it, so that a run is never resumed, or pooled
    with others, across a change of the code that trains, even one that keeps the version number.

    :return: the digest
    """
    root = Path(__file__).parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        name = path.relative_to(root).as_posix()
        if name not in NOT_TRAINING_CODE:
            digest.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]
