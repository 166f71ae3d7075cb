from sb3_meso.meso.meso import MeSO
from sb3_meso.meso.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["CnnPolicy", "MeSO", "MlpPolicy", "MultiInputPolicy"]
