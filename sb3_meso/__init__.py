from sb3_meso.meso import MeSO
from sb3_meso.version import __version__

__all__ = ["MeSO", "__version__"]
