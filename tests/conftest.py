import os

import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import ReplayBufferSamples

# Small networks on 2 cores: one torch thread per test process is fastest and keeps pytest-xdist workers apart.
th.set_num_threads(1)

# Each test's MeSO would otherwise compile its update (10-20 s on 2 cores): tests run the eager step unless they
# ask for the compiled one with compile_update=True. Set before any worker process starts, so the compare and
# zoo tests' subprocesses inherit it.
os.environ.setdefault("SB3_MESO_COMPILE_UPDATE", "0")


class RecordingLogger(Logger):
    """Keeps every value recorded under ``train/``, one entry per train() call."""

    def __init__(self) -> None:
        super().__init__(folder=None, output_formats=[])
        self.history: dict[str, list[float]] = {}

    def record(self, key, value, exclude=None) -> None:
        if key.startswith("train/"):
            self.history.setdefault(key[len("train/") :], []).append(value)
        super().record(key, value, exclude)


def assert_same_parameters(model_a, model_b) -> None:
    params_a, params_b = model_a.get_parameters(), model_b.get_parameters()
    assert params_a.keys() == params_b.keys()
    for name in params_a:
        for key, tensor in params_a[name].items():
            other = params_b[name][key]
            if isinstance(tensor, th.Tensor):
                assert th.equal(tensor, other), f"{name}.{key} differs"


def make_fixed_batch(obs_dim: int, action_dim: int, batch: int) -> ReplayBufferSamples:
    gen = th.Generator().manual_seed(7)
    return ReplayBufferSamples(
        observations=th.randn(batch, obs_dim, generator=gen),
        actions=th.rand(batch, action_dim, generator=gen) * 2 - 1,
        next_observations=th.randn(batch, obs_dim, generator=gen),
        dones=(th.rand(batch, 1, generator=gen) < 0.25).float(),
        rewards=th.randn(batch, 1, generator=gen),
    )
