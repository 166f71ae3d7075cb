"""A wrapper that makes an environment return a NaN reward once: the divergence tests use it (and pass it to the zoo)."""

import gymnasium as gym


class NaNRewardOnce(gym.Wrapper):
    """The reward of the ``at_step``-th step (counted over the wrapper's life, across episodes) is NaN."""

    def __init__(self, env: gym.Env, at_step: int = 150):
        super().__init__(env)
        self.at_step = at_step
        self.steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, float("nan") if self.steps == self.at_step else reward, terminated, truncated, info
