"""
MeSO on CUDA. The checks marked ``cuda`` need a GPU and are skipped without one; ``benchmarks/gpu_check.sh`` runs them
on a GPU machine. The others hold everywhere: what the default is on CUDA, and that the check script starts.
"""

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch as th

import sb3_meso.common.compilation as compilation
from sb3_meso import MeSO

REPO = Path(__file__).resolve().parents[1]
needs_gpu = pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA GPU")
SMALL = dict(learning_starts=20, batch_size=16, policy_kwargs=dict(net_arch=[32, 32]), seed=0)


def test_the_default_on_cuda_is_the_eager_step(monkeypatch):
    monkeypatch.setenv("SB3_MESO_COMPILE_UPDATE", "1")
    assert compilation.compile_requested(None, th.device("cpu"))
    assert not compilation.compile_requested(None, th.device("cuda"))


def test_compiling_on_cuda_is_an_opt_in_that_warns():
    with pytest.warns(UserWarning, match=r"compile_update=True on cuda is unmeasured: .* CUDA graphs"):
        assert compilation.compile_requested(True, th.device("cuda"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert compilation.compile_requested(True, th.device("cpu"))
        assert not compilation.compile_requested(False, th.device("cuda"))


def test_gpu_check_starts_and_says_when_there_is_no_gpu(tmp_path):
    if th.cuda.is_available():
        pytest.skip("a GPU is here: benchmarks/gpu_check.sh would run the whole check")
    result = subprocess.run(
        ["bash", str(REPO / "benchmarks" / "gpu_check.sh"), str(tmp_path)],
        env={**os.environ, "PYTHON": sys.executable},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 3, result.stdout + result.stderr
    assert "no CUDA GPU" in result.stdout
    assert list(tmp_path.iterdir()) == []


def train_on(device: str, monkeypatch, compiled: str) -> MeSO:
    """Three gradient steps on a fixed replay stream: eager, compiled (CUDA graphs) or compiled without graphs."""
    if compiled == "no-graphs":
        monkeypatch.setattr(compilation, "compile_loss", lambda loss, device: th.compile(loss, dynamic=False))
    with warnings.catch_warnings():
        # compile_update=True on CUDA warns that it is unmeasured: this is the measurement
        warnings.simplefilter("ignore", UserWarning)
        model = MeSO("MlpPolicy", "Pendulum-v1", device=device, compile_update=compiled != "eager", **SMALL)
    th.manual_seed(0)
    model.learn(23)
    return model


@pytest.mark.cuda
@needs_gpu
@pytest.mark.parametrize("compiled", ["graphs", "no-graphs"])
def test_compiled_equals_eager_on_cuda(monkeypatch, compiled):
    eager = train_on("cuda", monkeypatch, "eager")
    compiled_model = train_on("cuda", monkeypatch, compiled)
    assert compiled_model.uses_compiled_update
    for (name, param), other in zip(eager.policy.named_parameters(), compiled_model.policy.parameters(), strict=True):
        assert th.allclose(param, other, rtol=1e-4, atol=1e-5), name


@pytest.mark.cuda
@needs_gpu
def test_save_on_cuda_load_on_cpu_and_back(tmp_path):
    model = MeSO("MlpPolicy", "Pendulum-v1", device="cuda", **SMALL)
    model.learn(40)
    model.save(tmp_path / "model")
    on_cpu = MeSO.load(tmp_path / "model", device="cpu")
    obs = np.zeros((1, 3), dtype=np.float32)
    assert np.allclose(on_cpu.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0], atol=1e-5)
    on_cpu.save(tmp_path / "from_cpu")
    back = MeSO.load(tmp_path / "from_cpu", device="cuda")
    assert back.device.type == "cuda"
    assert np.allclose(back.predict(obs, deterministic=True)[0], on_cpu.predict(obs, deterministic=True)[0], atol=1e-5)
