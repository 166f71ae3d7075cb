from sb3_meso.common.mixin import TrainingDivergedError
from sb3_meso.meso import MeSO
from sb3_meso.meso_crossq import MeSOCrossQ
from sb3_meso.meso_tqc import MeSOTQC
from sb3_meso.version import __version__

__all__ = ["MeSO", "MeSOCrossQ", "MeSOTQC", "TrainingDivergedError", "__version__"]
