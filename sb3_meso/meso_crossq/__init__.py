from sb3_meso.meso_crossq.meso_crossq import MeSOCrossQ

__all__ = ["MeSOCrossQ"]
