"""
Fixed anchors for normalising returns across tasks: per task, the random policy's return (0) and a published
reference score (1), so that an aggregate score does not depend on which algorithms a grid holds.

The reference is the RL Baselines3 Zoo's published score of SB3's SAC with the zoo's tuned hyperparameters
(``benchmark.md`` of DLR-RM/rl-baselines3-zoo, commit 0088472b8cb622732bdbc4aa3d0d0abde86c67ed: one trained agent,
deterministic policy, mean episode return over about 150000 evaluation steps). The zoo ran the MuJoCo tasks'
``-v3`` versions, not the ``-v5`` the grids run: the rewards are defined alike, so the score is a fixed yardstick,
not a target the ``-v5`` task must reach. The random policy's return is measured here by
``benchmarks/random_scores.py`` (uniform random actions, episodes seeded 0, 1, ...; gymnasium 1.4, MuJoCo 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ZOO_BENCHMARK = "RL Baselines3 Zoo benchmark.md (commit 0088472), SAC"


@dataclass(frozen=True)
class ReferenceScore:
    """
    :param random: the random policy's mean return (``benchmarks/random_scores.py``)
    :param random_episodes: over how many episodes
    :param reference: the reference score
    :param source: where the reference comes from: the zoo's table, the env and budget it ran
    """

    random: float
    random_episodes: int
    reference: float
    source: str


# The tasks the paper and the committed grids run; a task not listed has no fixed scale, and the report says so
REFERENCE_SCORES: dict[str, ReferenceScore] = {
    "Pendulum-v1": ReferenceScore(-1207.555, 100, -156.995, f"{ZOO_BENCHMARK}, Pendulum-v1, 20k steps"),
    "InvertedPendulum-v5": ReferenceScore(
        5.230, 100, 1000.0, "the task's largest return (1 a step for its 1000-step limit); the zoo lists no SAC score"
    ),
    "Hopper-v5": ReferenceScore(16.669, 100, 2325.547, f"{ZOO_BENCHMARK}, Hopper-v3, 1M steps"),
    "HalfCheetah-v5": ReferenceScore(-279.710, 100, 9535.451, f"{ZOO_BENCHMARK}, HalfCheetah-v3, 1M steps"),
    "Walker2d-v5": ReferenceScore(1.770, 100, 3863.203, f"{ZOO_BENCHMARK}, Walker2d-v3, 1M steps"),
    "Ant-v5": ReferenceScore(-45.662, 100, 4615.791, f"{ZOO_BENCHMARK}, Ant-v3, 1M steps"),
    "Humanoid-v5": ReferenceScore(112.599, 100, 6232.287, f"{ZOO_BENCHMARK}, Humanoid-v3, 2M steps"),
    "Swimmer-v5": ReferenceScore(0.803, 100, 345.568, f"{ZOO_BENCHMARK}, Swimmer-v3, 1M steps"),
}


def random_policy_return(env_id: str, episodes: int) -> float:
    """
    The mean return of uniform random actions over ``episodes`` episodes (episode ``i`` reset with seed ``i``, the
    action space seeded 0).
    """
    import gymnasium as gym

    env = gym.make(env_id)
    env.action_space.seed(0)
    returns = []
    for episode in range(episodes):
        env.reset(seed=episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))
