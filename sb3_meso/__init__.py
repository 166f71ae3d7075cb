"""
MeSO for Stable-Baselines3: ``from sb3_meso import MeSO`` (and ``MeSOTQC``, ``MeSOCrossQ``).

The algorithm classes are imported on first use (module-level ``__getattr__``): ``import sb3_meso`` and
``sb3_meso.version`` load no torch, so ``sb3-meso --help`` and ``--version`` answer at once.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sb3_meso.version import __version__

if TYPE_CHECKING:
    from sb3_meso.common.diagnostics import TrainingDivergedError
    from sb3_meso.meso import MeSO
    from sb3_meso.meso_crossq import MeSOCrossQ
    from sb3_meso.meso_tqc import MeSOTQC

# name: the module that defines it, imported when the name is first looked up
_LAZY = {
    "MeSO": "sb3_meso.meso",
    "MeSOCrossQ": "sb3_meso.meso_crossq",
    "MeSOTQC": "sb3_meso.meso_tqc",
    "TrainingDivergedError": "sb3_meso.common.diagnostics",
}

__all__ = ["MeSO", "MeSOCrossQ", "MeSOTQC", "TrainingDivergedError", "__version__"]


def __getattr__(name: str) -> Any:
    """Import ``MeSO``, ``MeSOTQC``, ``MeSOCrossQ`` or ``TrainingDivergedError`` on first use."""
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value  # later look-ups find it without this function
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
