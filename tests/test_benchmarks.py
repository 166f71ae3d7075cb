"""Smoke tests: each benchmark script runs end to end for a few steps and prints its figures."""

import csv
import re
import runpy
import sys
from pathlib import Path

import pytest
import torch as th

from sb3_meso import MeSO

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
# The eager variants: the compiled ones are timed once, in test_step_time_smoke (compilation takes seconds).
EAGER = ["SB3 SAC", "MeSO (SB3 layout, eager)", "MeSO (ensemble, eager)"]


# A line of learn_time.py's table: "MeSO (SB3 layout, eager)    812.3 steps/s  0.951x SB3 SAC's speed ..."
LEARN_TIME_LINE = re.compile(r"^(?P<name>.+?)\s+(?P<fps>\d+\.\d) steps/s\s+(?P<ratio>\d+\.\d+)x SB3 SAC's speed")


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


def assert_ratios_match(runs: dict[str, list[float]], baseline: str) -> None:
    """Each printed ratio is its printed ms/step over the baseline's, to the rounding of the printed figures."""
    base_ms = runs[baseline][0]
    for name, (ms, ratio, _) in runs.items():
        # ms/step is printed to 0.005, the ratio to 0.0005
        tolerance = (0.005 / ms + 0.005 / base_ms) * (ms / base_ms) + 0.0005
        assert abs(ratio - ms / base_ms) <= tolerance, (name, ms, base_ms, ratio)


def recorded_update_paths(monkeypatch) -> dict[int, list[bool]]:
    """Per MeSO model, in the order they first train: whether each of its ``train`` calls ran the compiled update."""
    paths: dict[int, list[bool]] = {}
    train = MeSO.train

    def recording_train(self, *args, **kwargs):
        paths.setdefault(id(self), []).append(self.uses_compiled_update)
        return train(self, *args, **kwargs)

    monkeypatch.setattr(MeSO, "train", recording_train)
    return paths


def test_step_time_smoke(monkeypatch, capsys):
    paths = recorded_update_paths(monkeypatch)
    run_script("step_time.py", ["--steps", "2", "--rounds", "1", "--warmup", "1", "--batch-sizes", "32"], monkeypatch)
    out = capsys.readouterr().out
    runs = variant_lines(out)
    assert list(runs) == runpy.run_path(str(BENCHMARKS / "step_time.py"))["DEFAULT_VARIANTS"]
    assert runs["SB3 SAC"][1] == 1.0
    assert_ratios_match(runs, "SB3 SAC")
    # Each MeSO variant timed the update it is named for (the compiled ones through torch.compile), in every call:
    # its first step, the warm-up step and the 2 timed ones
    meso = [name for name in runs if name.startswith("MeSO")]
    assert list(paths.values()) == [["compiled" in name] * 4 for name in meso] and any("compiled" in name for name in meso)
    assert "torch thread" in out


def test_step_time_family_against_parents(monkeypatch, capsys):
    family = ["sb3-contrib TQC", "MeSOTQC (eager)", "sb3-contrib CrossQ", "MeSOCrossQ (eager)"]
    argv = ["--steps", "2", "--rounds", "1", "--warmup", "1", "--batch-sizes", "8", "--net-arch", "8", "8"]
    run_script("step_time.py", [*argv, "--variants", *family], monkeypatch)
    runs = variant_lines(capsys.readouterr().out)
    assert list(runs) == family and runs["sb3-contrib TQC"][1] == 1.0
    assert_ratios_match(runs, "sb3-contrib TQC")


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
    paths = recorded_update_paths(monkeypatch)
    argv = ["--env", "Pendulum-v1", "--timesteps", "120", "--learning-starts", "60"]
    run_script("learn_time.py", [*argv, "--algos", "SB3 SAC", "MeSO (SB3 layout, eager)"], monkeypatch)
    lines = [LEARN_TIME_LINE.match(line) for line in capsys.readouterr().out.splitlines() if "steps/s" in line]
    assert [line["name"] for line in lines] == ["SB3 SAC", "MeSO (SB3 layout, eager)"]
    # The eager variant trained once per step after learning_starts (120 - 60), every time without torch.compile
    assert list(paths.values()) == [[False] * 60]
    # Each ratio is its printed speed over SAC's, to the rounding of the figures (0.05 steps/s, 0.0005)
    sac_fps = float(lines[0]["fps"])
    for line in lines:
        fps, ratio = float(line["fps"]), float(line["ratio"])
        assert abs(ratio - fps / sac_fps) <= (0.05 / fps + 0.05 / sac_fps) * (fps / sac_fps) + 0.0005, line[0]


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
