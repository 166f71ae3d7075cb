"""Smoke tests: each benchmark script runs end to end for a few steps and prints its figures."""

import csv
import runpy
import sys
from pathlib import Path

import pytest
import torch as th

from sb3_meso import MeSO

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
# The eager variants: the compiled ones are timed once, in test_step_time_smoke (compilation takes seconds).
EAGER = ["SB3 SAC", "MeSO (SB3 layout, eager)", "MeSO (ensemble, eager)"]


def run_script(name: str, argv: list[str], monkeypatch) -> None:
    monkeypatch.setattr(sys, "argv", [name, *argv])
    runpy.run_path(str(BENCHMARKS / name), run_name="__main__")


def variant_lines(out: str, env_id: str = "HalfCheetah-v5") -> dict[str, list[float]]:
    lines = {}
    for line in out.splitlines():
        if line.startswith(env_id):
            name = line[len(env_id) :].split(maxsplit=1)[1].rsplit(maxsplit=3)[0]
            lines[name] = [float(x) for x in line.split()[-3:]]
    return lines


def test_step_time_smoke(monkeypatch, capsys):
    run_script("step_time.py", ["--steps", "2", "--rounds", "1", "--warmup", "1", "--batch-sizes", "32"], monkeypatch)
    out = capsys.readouterr().out
    runs = variant_lines(out)
    assert list(runs) == runpy.run_path(str(BENCHMARKS / "step_time.py"))["DEFAULT_VARIANTS"]
    for name, (ms, ratio, first_step_s) in runs.items():
        assert ms > 0 and ratio > 0 and first_step_s > 0, name
    assert runs["SB3 SAC"][1] == 1.0
    # The compiled variants' first step includes the compilation
    assert runs["MeSO (ensemble, compiled)"][2] > 10 * runs["MeSO (ensemble, eager)"][2]
    assert "torch thread" in out


def test_step_time_family_against_parents(monkeypatch, capsys):
    family = ["sb3-contrib TQC", "MeSOTQC (eager)", "sb3-contrib CrossQ", "MeSOCrossQ (eager)"]
    argv = ["--steps", "2", "--rounds", "1", "--warmup", "1", "--batch-sizes", "8", "--net-arch", "8", "8"]
    run_script("step_time.py", [*argv, "--variants", *family], monkeypatch)
    runs = variant_lines(capsys.readouterr().out)
    assert list(runs) == family and runs["sb3-contrib TQC"][1] == 1.0
    assert all(ms > 0 for ms, _, _ in runs.values())


def test_step_time_net_arch(monkeypatch, capsys):
    argv = ["--steps", "2", "--rounds", "1", "--warmup", "1", "--batch-sizes", "8", "--net-arch", "8", "8"]
    argv += ["--variants", *EAGER]
    run_script("step_time.py", argv, monkeypatch)
    out = capsys.readouterr().out
    assert "hidden layers [8, 8]" in out
    assert list(variant_lines(out)) == EAGER
    prepare = runpy.run_path(str(BENCHMARKS / "step_time.py"))["prepare"]
    for name in EAGER:
        model = prepare(name, "Pendulum-v1", 8, [8, 8])
        assert model.actor.latent_pi[0].out_features == 8, name
        assert model.policy.net_arch == [8, 8]
    assert not prepare("MeSO (SB3 layout, eager)", "Pendulum-v1", 8).policy_kwargs.get("net_arch")


def test_step_time_profile(monkeypatch, capsys):
    argv = ["--steps", "1", "--rounds", "1", "--warmup", "1", "--batch-sizes", "16", "--profile", "--variants", *EAGER[::2]]
    run_script("step_time.py", argv, monkeypatch)
    out = capsys.readouterr().out
    assert "== SB3 SAC" in out and "== MeSO (ensemble, eager)" in out and "Self CPU" in out


@pytest.mark.parametrize("clock", ["wall", "cpu"])
def test_step_time_clocks(monkeypatch, capsys, clock):
    argv = ["--steps", "1", "--rounds", "1", "--warmup", "1", "--batch-sizes", "16", "--clock", clock, "--variants", *EAGER]
    run_script("step_time.py", argv, monkeypatch)
    assert f"median {clock}-clock" in capsys.readouterr().out


def test_learn_time_smoke(monkeypatch, capsys):
    argv = ["--env", "Pendulum-v1", "--timesteps", "120", "--learning-starts", "60"]
    run_script("learn_time.py", [*argv, "--algos", "SB3 SAC", "MeSO (SB3 layout, eager)"], monkeypatch)
    out = capsys.readouterr().out
    assert "SB3 SAC" in out and "x SB3 SAC's speed" in out and "MeSO (SB3 layout, eager)" in out
    # Eager steps compile nothing: their first train() call is not much slower than the others
    compile_seconds = [float(line.split("compilation")[1].split()[0]) for line in out.splitlines() if "compilation" in line]
    assert len(compile_seconds) == 2 and all(seconds < 1.0 for seconds in compile_seconds)


def test_bf16_gradients_writes_the_errors(monkeypatch, capsys, tmp_path):
    out_csv = tmp_path / "gradient_errors.csv"
    argv = ["--env", "Pendulum-v1", "--n-timesteps", "300", "--learning-starts", "100", "--batch-size", "32"]
    run_script("bf16_gradients.py", [*argv, "--points", "150", "300", "--out", str(out_csv)], monkeypatch)
    rows = list(csv.DictReader(out_csv.open()))
    precisions = runpy.run_path(str(BENCHMARKS / "bf16_gradients.py"))["PRECISIONS"]
    assert [(int(row["timesteps"]), row["network"], row["precision"]) for row in rows] == [
        (point, network, precision) for point in (150, 300) for precision in precisions for network in ("critic", "actor")
    ]
    for row in rows:
        # float32 against float64: rounding-level, yet not zero (the reference really is another computation)
        if row["precision"] == "fp32":
            assert 0 < float(row["relative_error"]) < 1e-4, row
        assert float(row["gradient_norm_float64"]) > 0
        assert abs(float(row["loss"]) - float(row["loss_float64"])) <= 1e-4 * max(1.0, abs(float(row["loss_float64"])))
    assert "only the fp32 errors" in capsys.readouterr().out or "bf16" in precisions


def test_bf16_gradients_measuring_leaves_the_run_unchanged():
    script = runpy.run_path(str(BENCHMARKS / "bf16_gradients.py"))
    parameters = []
    for callback in (None, script["GradientErrorsAt"]([120, 200], 32)):
        model = MeSO("MlpPolicy", "Pendulum-v1", learning_starts=100, batch_size=32, seed=3, compile_update=False)
        model.learn(200, callback=callback)
        parameters.append(th.nn.utils.parameters_to_vector(model.policy.parameters()))
    assert len(callback.rows) == 2 * 2 * len(script["PRECISIONS"])
    assert th.equal(parameters[0], parameters[1])


def test_bf16_gradients_refuses_points_before_training(monkeypatch):
    with pytest.raises(SystemExit):
        run_script("bf16_gradients.py", ["--n-timesteps", "300", "--learning-starts", "100", "--points", "50"], monkeypatch)


@pytest.mark.parametrize("script", sorted(path.name for path in (Path(__file__).parent.parent / "benchmarks").glob("*.py")))
def test_every_benchmark_script_imports(script):
    """A script whose imports moved under it fails here, not when a user reruns a committed table."""
    path = Path(__file__).parent.parent / "benchmarks" / script
    runpy.run_path(str(path), run_name="not_main")
