from sb3_meso.meso_tqc.meso_tqc import MeSOTQC

__all__ = ["MeSOTQC"]
