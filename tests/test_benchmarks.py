"""Smoke tests: each benchmark script runs end to end for a few steps and prints its figures."""

import runpy
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def run_script(name: str, argv: list[str], monkeypatch) -> None:
    monkeypatch.setattr(sys, "argv", [name, *argv])
    runpy.run_path(str(BENCHMARKS / name), run_name="__main__")


def test_step_time_smoke(monkeypatch, capsys):
    run_script("step_time.py", ["--steps", "2", "--rounds", "1", "--warmup", "1", "--batch-sizes", "32"], monkeypatch)
    out = capsys.readouterr().out
    for variant in ("SB3 SAC", "MeSO (SB3 layout)", "MeSO (ensemble, autograd)", "MeSO (fast path)"):
        line = next(line for line in out.splitlines() if line.startswith("HalfCheetah-v5") and variant in line)
        ms, ratio = (float(x) for x in line.split()[-2:])
        assert ms > 0 and ratio > 0
    assert "torch thread" in out


def test_step_time_net_arch(monkeypatch, capsys):
    argv = ["--steps", "2", "--rounds", "1", "--warmup", "1", "--batch-sizes", "8", "--net-arch", "8", "8"]
    run_script("step_time.py", argv, monkeypatch)
    out = capsys.readouterr().out
    assert "hidden layers [8, 8]" in out
    assert sum(line.startswith("HalfCheetah-v5") for line in out.splitlines()) == 4
    prepare = runpy.run_path(str(BENCHMARKS / "step_time.py"))["prepare"]
    for name in ("SB3 SAC", "MeSO (SB3 layout)", "MeSO (fast path)"):
        model = prepare(name, "Pendulum-v1", 8, [8, 8])
        assert model.actor.latent_pi[0].out_features == 8, name
        assert model.policy.net_arch == [8, 8]
    assert not prepare("MeSO (SB3 layout)", "Pendulum-v1", 8).policy_kwargs.get("net_arch")


def test_step_time_profile(monkeypatch, capsys):
    argv = ["--steps", "1", "--rounds", "1", "--warmup", "1", "--batch-sizes", "16", "--profile"]
    run_script("step_time.py", argv, monkeypatch)
    out = capsys.readouterr().out
    assert "== MeSO (fast path)" in out and "Self CPU" in out


@pytest.mark.parametrize("clock", ["wall", "cpu"])
def test_step_time_clocks(monkeypatch, capsys, clock):
    argv = ["--steps", "1", "--rounds", "1", "--warmup", "1", "--batch-sizes", "16", "--clock", clock]
    run_script("step_time.py", argv, monkeypatch)
    assert f"median {clock}-clock" in capsys.readouterr().out


def test_learn_time_smoke(monkeypatch, capsys):
    run_script("learn_time.py", ["--env", "Pendulum-v1", "--timesteps", "120", "--learning-starts", "60"], monkeypatch)
    out = capsys.readouterr().out
    assert "SB3 SAC" in out and "x SB3 SAC's speed" in out and "MeSO (fast path)" in out
