"""MeSO uses SAC's actor-critic policies unchanged: the algorithm differs only in its losses."""

from stable_baselines3.sac.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, SACPolicy

__all__ = ["CnnPolicy", "MlpPolicy", "MultiInputPolicy", "SACPolicy"]
