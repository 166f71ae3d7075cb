"""Exact checkpoints: a run stopped and resumed ends with the numbers of the same run uninterrupted."""

import copy
import errno
import hashlib
import io
import json
import pickle
import shutil
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import cloudpickle
import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch as th
from checkpoint_forgery import (
    Payload,
    edit_manifest,
    entry,
    payload_node,
    plant_in_arrays,
    plant_in_model_zip,
    plant_in_state,
)
from conftest import RecordingLogger
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.vec_env import VecNormalize

from sb3_meso import MeSO, MeSOCrossQ, MeSOTQC
from sb3_meso import checkpoint as checkpoint_module
from sb3_meso.callbacks import ACTION_DIFFS_FILE, EVALUATIONS_FILE, PaperMetricsCallback
from sb3_meso.checkpoint import (
    RESUMES_FILE,
    CheckpointError,
    ExactCheckpointCallback,
    checkpoint_dirs,
    load_checkpoint,
    resume,
)
from sb3_meso.state_format import decode, encode

OFF_POLICY = dict(learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=[16, 16]), seed=0)
CASES = {
    "meso": (MeSO, dict(OFF_POLICY, compile_update=False)),
    "meso_compiled": (MeSO, dict(OFF_POLICY, compile_update=True)),
    "sac": (SAC, OFF_POLICY),
    "td3": (TD3, OFF_POLICY),
    "meso_tqc": (MeSOTQC, dict(OFF_POLICY, compile_update=False)),
    "tqc": (TQC, OFF_POLICY),
    "meso_crossq": (MeSOCrossQ, OFF_POLICY),
    "crossq": (CrossQ, OFF_POLICY),
    "ppo": (PPO, dict(n_steps=64, batch_size=32, n_epochs=2, policy_kwargs=dict(net_arch=[16, 16]), seed=0)),
}
TOTAL, FREQ = 400, 100


class Crash(BaseCallback):
    """Stops the process's run at an environment step, as a kill would (everything in memory is dropped after)."""

    def __init__(self, at_step: int):
        super().__init__()
        self.at_step = at_step

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.at_step:
            raise KeyboardInterrupt(f"killed at step {self.num_timesteps}")
        return True


def new_model(case: str, env_id: str, **extra):
    algo_class, kwargs = CASES[case]
    # A copy: SB3's constructors write into policy_kwargs
    return algo_class("MlpPolicy", new_env(env_id), **copy.deepcopy(kwargs), **extra)


def new_env(env_id: str):
    return make_vec_env(env_id, n_envs=1, seed=0)


def uninterrupted(case: str, env_id: str, tmp_path, total: int = TOTAL, **extra):
    model = new_model(case, env_id, **extra)
    model.set_logger(RecordingLogger())
    model.learn(total, callback=ExactCheckpointCallback(tmp_path / "uninterrupted", FREQ))
    return model


def interrupted(case: str, env_id: str, tmp_path, crashes: list[int], total: int = TOTAL, **extra):
    """The run, killed at each step of ``crashes`` and resumed from its checkpoint each time."""
    algo_class = CASES[case][0]
    save_path = tmp_path / "interrupted"
    model = new_model(case, env_id, **extra)
    model.set_logger(RecordingLogger())
    with pytest.raises(KeyboardInterrupt):
        model.learn(total, callback=[ExactCheckpointCallback(save_path, FREQ), Crash(crashes[0])])
    logged = []
    for next_crash in [*crashes[1:], None]:
        del model
        model, checkpoints = load_checkpoint(save_path, algo_class, new_env(env_id))
        model.set_logger(RecordingLogger())
        callbacks = [checkpoints] + ([Crash(next_crash)] if next_crash else [])
        remaining = model._total_timesteps - model.num_timesteps
        if next_crash:
            with pytest.raises(KeyboardInterrupt):
                model.learn(remaining, callback=callbacks, reset_num_timesteps=False)
        else:
            model.learn(remaining, callback=callbacks, reset_num_timesteps=False)
        logged.append(model.logger.history)
    # Each resume is recorded, with the steps the stopped attempt had run past its checkpoint (to 100 steps)
    # (off-policy: a checkpoint every FREQ steps; PPO: at the first rollout boundary after each multiple of FREQ)
    rollout = getattr(model, "n_steps", 1)
    for record, crash in zip(checkpoints.resumes, crashes, strict=True):
        assert crash - FREQ - rollout < record["from_step"] <= crash
        assert record["steps_run_again"] == max(0, 100 * (crash // 100) - record["from_step"])
    assert all(entry["exact"] for entry in checkpoints.resumes)
    return model, logged


def assert_same_run(model_a, model_b) -> None:
    assert model_a.num_timesteps == model_b.num_timesteps and model_a._n_updates == model_b._n_updates
    params_a, params_b = model_a.get_parameters(), model_b.get_parameters()
    assert params_a.keys() == params_b.keys()
    for name in params_a:
        flat_a = th.utils._pytree.tree_leaves(params_a[name])
        flat_b = th.utils._pytree.tree_leaves(params_b[name])
        for leaf_a, leaf_b in zip(flat_a, flat_b, strict=True):
            if isinstance(leaf_a, th.Tensor):
                assert th.equal(leaf_a, leaf_b), name
            else:
                assert leaf_a == leaf_b, name
    buffer_a, buffer_b = getattr(model_a, "replay_buffer", None), getattr(model_b, "replay_buffer", None)
    if buffer_a is not None:
        assert buffer_a.pos == buffer_b.pos and np.array_equal(buffer_a.observations, buffer_b.observations)
        assert np.array_equal(buffer_a.rewards, buffer_b.rewards) and np.array_equal(buffer_a.actions, buffer_b.actions)
    assert np.array_equal(model_a._last_obs, model_b._last_obs)


def assert_same_log_tail(full: dict[str, list[float]], resumed: dict[str, list[float]]) -> None:
    """The values the last resumed piece logged are the uninterrupted run's last ones, bit for bit."""
    assert resumed and set(resumed) <= set(full)
    for key, values in resumed.items():
        assert full[key][-len(values) :] == values, key


@pytest.mark.parametrize("case", list(CASES))
def test_killed_twice_and_resumed_equals_uninterrupted_pendulum(case, tmp_path):
    full = uninterrupted(case, "Pendulum-v1", tmp_path)
    resumed, logged = interrupted(case, "Pendulum-v1", tmp_path, crashes=[170, 290])
    assert_same_run(full, resumed)
    assert_same_log_tail(full.logger.history, logged[-1])


@pytest.mark.parametrize(
    "case", [case if case in ("meso", "sac") else pytest.param(case, marks=pytest.mark.slow) for case in CASES]
)
def test_killed_three_times_and_resumed_equals_uninterrupted_hopper(case, tmp_path):
    full = uninterrupted(case, "Hopper-v5", tmp_path)
    resumed, logged = interrupted(case, "Hopper-v5", tmp_path, crashes=[120, 260, 330])
    assert_same_run(full, resumed)
    assert_same_log_tail(full.logger.history, logged[-1])


def test_ornstein_uhlenbeck_noise_continues_its_process(tmp_path):
    noise = dict(action_noise=OrnsteinUhlenbeckActionNoise(np.zeros(1), 0.3 * np.ones(1)))
    full = uninterrupted("td3", "Pendulum-v1", tmp_path, **noise)
    noise = dict(action_noise=OrnsteinUhlenbeckActionNoise(np.zeros(1), 0.3 * np.ones(1)))
    resumed, _ = interrupted("td3", "Pendulum-v1", tmp_path, crashes=[230], **noise)
    assert_same_run(full, resumed)


def test_a_vec_normalize_run_resumes_exactly(tmp_path):
    """VecNormalize's running statistics and last observation and reward continue as uninterrupted."""

    def normalized_model():
        return MeSO("MlpPolicy", VecNormalize(new_env("Pendulum-v1")), **copy.deepcopy(CASES["meso"][1]))

    full = normalized_model()
    full.learn(TOTAL, callback=ExactCheckpointCallback(tmp_path / "uninterrupted", FREQ))
    with pytest.raises(KeyboardInterrupt):
        normalized_model().learn(TOTAL, callback=[ExactCheckpointCallback(tmp_path / "run", FREQ), Crash(250)])
    resumed = resume(tmp_path / "run", MeSO, VecNormalize(new_env("Pendulum-v1")))
    assert_same_run(full, resumed)
    for name in ("obs_rms", "ret_rms"):
        statistics_a, statistics_b = getattr(full.get_env(), name), getattr(resumed.get_env(), name)
        assert np.array_equal(statistics_a.mean, statistics_b.mean) and np.array_equal(statistics_a.var, statistics_b.var)


@pytest.mark.parametrize("case", ["ppo", "sac", "meso"])
def test_a_gsde_run_resumes_exactly(case, tmp_path):
    # The exploration matrices are drawn at a rollout's start, before its checkpoint: the resume draws them again
    gsde = dict(use_sde=True, sde_sample_freq=4)
    full = uninterrupted(case, "Pendulum-v1", tmp_path, **gsde)
    resumed, logged = interrupted(case, "Pendulum-v1", tmp_path, crashes=[170, 290], **gsde)
    assert_same_run(full, resumed)
    assert_same_log_tail(full.logger.history, logged[-1])


def test_resume_continues_to_the_original_budget(tmp_path):
    full = uninterrupted("meso", "Pendulum-v1", tmp_path)
    model = new_model("meso", "Pendulum-v1")
    with pytest.raises(KeyboardInterrupt):
        model.learn(TOTAL, callback=[ExactCheckpointCallback(tmp_path / "run", FREQ), Crash(250)])
    resumed = resume(tmp_path / "run", MeSO, new_env("Pendulum-v1"), FREQ)
    assert resumed.num_timesteps == TOTAL
    assert_same_run(full, resumed)
    # One complete checkpoint is kept: the latest
    assert [path.name for path in checkpoint_dirs(tmp_path / "run")] == ["checkpoint_400"]


@pytest.mark.parametrize("case", ["meso", "meso_compiled", "ppo"])
def test_a_run_paused_in_stages_equals_the_run_that_never_paused(case, tmp_path):
    """learn(400) paused at 150 and 290 and resumed each time is learn(400): the stages keep the 400-step schedule."""
    full = uninterrupted(case, "Pendulum-v1", tmp_path)
    algo_class = CASES[case][0]
    model = new_model(case, "Pendulum-v1")
    with pytest.raises(checkpoint_module.TrainingPaused) as paused:
        model.learn(TOTAL, callback=ExactCheckpointCallback(tmp_path / "run", FREQ, pause_at=150))
    # Off-policy: a rollout starts at every step; PPO's 64-step rollouts start at 192 first after 150
    first_stage = 150 if case != "ppo" else 192
    assert (paused.value.step, paused.value.total_timesteps, model.num_timesteps) == (first_stage, TOTAL, first_stage)
    assert [path.name for path in checkpoint_dirs(tmp_path / "run")] == [f"checkpoint_{first_stage}"]
    with pytest.raises(checkpoint_module.TrainingPaused) as paused:
        resume(tmp_path / "run", algo_class, new_env("Pendulum-v1"), pause_at=290)
    assert paused.value.step == (290 if case != "ppo" else 320)
    resumed = resume(tmp_path / "run", algo_class, new_env("Pendulum-v1"))
    assert resumed.num_timesteps == full.num_timesteps >= TOTAL
    assert_same_run(full, resumed)


def test_pause_at_must_be_a_step():
    with pytest.raises(ValueError, match="`pause_at` must be None or an int >= 1"):
        ExactCheckpointCallback("run", FREQ, pause_at=0)


def test_the_buffer_is_saved_in_chunks_of_new_rows(tmp_path):
    model = new_model("meso", "Pendulum-v1")
    model.learn(TOTAL, callback=ExactCheckpointCallback(tmp_path / "run", FREQ))
    chunks = sorted((tmp_path / "run" / "replay_buffer").iterdir())
    rows = [int(np.load(chunk)["rows"].size) for chunk in chunks]
    # The first checkpoint (step 0) holds no rows; each later one the 100 new rows and the row at ``pos``
    assert rows == [0, 101, 101, 101, 101]


def damage(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("target", ["model.zip", "state.json", "arrays.npz", "manifest.json", "chunk"])
def test_a_damaged_checkpoint_is_refused(tmp_path, target):
    model = new_model("meso", "Pendulum-v1")
    model.learn(200, callback=ExactCheckpointCallback(tmp_path / "run", FREQ))
    checkpoint = checkpoint_dirs(tmp_path / "run")[-1]
    path = sorted((tmp_path / "run" / "replay_buffer").iterdir())[-1] if target == "chunk" else checkpoint / target
    damage(path)
    with pytest.raises(CheckpointError, match=r"damaged|no readable manifest"):
        load_checkpoint(tmp_path / "run", MeSO, new_env("Pendulum-v1"))


def test_a_checkpoint_of_another_run_is_refused(tmp_path):
    model = new_model("meso", "Pendulum-v1")
    model.learn(150, callback=ExactCheckpointCallback(tmp_path / "run", FREQ))
    with pytest.raises(CheckpointError, match="of MeSO, not of SAC"):
        load_checkpoint(tmp_path / "run", SAC, new_env("Pendulum-v1"))
    with pytest.raises(CheckpointError, match="a run on"):
        load_checkpoint(tmp_path / "run", MeSO, new_env("MountainCarContinuous-v0"))
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "nothing", MeSO, new_env("Pendulum-v1"))


def run_script(*args: str) -> int:
    script = Path(__file__).with_name("checkpoint_run.py")
    return subprocess.run([sys.executable, str(script), *args], capture_output=True, timeout=300).returncode


def test_sigkilled_three_times_once_while_checkpointing_equals_uninterrupted(tmp_path):
    assert run_script(str(tmp_path / "full"), str(tmp_path / "full.pt")) == 0
    save_path, out = str(tmp_path / "killed"), str(tmp_path / "killed.pt")
    # Killed at step 150; while writing its second checkpoint after resuming (step 240); at step 333
    assert run_script(save_path, out, "--kill-at-step", "150") == -signal.SIGKILL
    assert run_script(save_path, out, "--kill-in-save", "3") == -signal.SIGKILL
    assert list(Path(save_path).glob("*.staging")), "the kill left a staging folder, which must not be used"
    assert run_script(save_path, out, "--kill-at-step", "333") == -signal.SIGKILL
    assert run_script(save_path, out) == 0
    full, killed = th.load(tmp_path / "full.pt", weights_only=False), th.load(out, weights_only=False)
    for name in full:
        for leaf_a, leaf_b in zip(
            th.utils._pytree.tree_leaves(full[name]), th.utils._pytree.tree_leaves(killed[name]), strict=True
        ):
            assert th.equal(leaf_a, leaf_b) if isinstance(leaf_a, th.Tensor) else leaf_a == leaf_b, name


def paper_metrics(results_dir) -> PaperMetricsCallback:
    return PaperMetricsCallback(
        make_vec_env("Pendulum-v1", n_envs=1, seed=1), eval_freq=90, n_eval_episodes=1, results_dir=results_dir
    )


def without_wall_time(path) -> pd.DataFrame:
    return pd.read_csv(path).drop(columns="wall_time_s")


def test_the_paper_measures_continue_as_uninterrupted(tmp_path):
    metrics = paper_metrics(tmp_path / "full")
    full = new_model("meso", "Pendulum-v1")
    full.learn(TOTAL, callback=[ExactCheckpointCallback(tmp_path / "u", FREQ, [metrics]), metrics])
    save_path, out = tmp_path / "killed", tmp_path / "resumed"
    metrics = paper_metrics(out)
    model = new_model("meso", "Pendulum-v1")
    with pytest.raises(KeyboardInterrupt):
        model.learn(TOTAL, callback=[ExactCheckpointCallback(save_path, FREQ, [metrics]), metrics, Crash(290)])
    killed_rows = pd.read_csv(out / EVALUATIONS_FILE)
    # The killed run wrote an evaluation (step 270) after its last checkpoint (step 200): the resumed run drops it
    assert killed_rows["timesteps"].tolist() == [0, 90, 180, 270]
    resumed = resume(save_path, MeSO, new_env("Pendulum-v1"), FREQ, callback=[paper_metrics(out)])
    assert_same_run(full, resumed)
    expected = without_wall_time(tmp_path / "full" / EVALUATIONS_FILE)
    pd.testing.assert_frame_equal(without_wall_time(out / EVALUATIONS_FILE), expected)
    assert (out / ACTION_DIFFS_FILE).read_bytes() == (tmp_path / "full" / ACTION_DIFFS_FILE).read_bytes()
    # The rows from before the checkpoint are the killed run's, wall times included
    kept = pd.read_csv(out / EVALUATIONS_FILE)[:3]
    pd.testing.assert_frame_equal(kept, killed_rows[:3])


def test_a_checkpoint_of_other_code_is_refused_unless_allowed(tmp_path, monkeypatch):
    full = uninterrupted("meso", "Pendulum-v1", tmp_path)
    model = new_model("meso", "Pendulum-v1")
    with pytest.raises(KeyboardInterrupt):
        model.learn(TOTAL, callback=[ExactCheckpointCallback(tmp_path / "run", FREQ), Crash(250)])
    versions = checkpoint_module._versions()
    other = {**versions, "sb3_meso_training_code": "0123456789abcdef"}
    monkeypatch.setattr(checkpoint_module, "_versions", lambda: other)
    with pytest.raises(CheckpointError, match=r"other code or library versions.*sb3_meso_training_code"):
        load_checkpoint(tmp_path / "run", MeSO, new_env("Pendulum-v1"))
    resumed = resume(tmp_path / "run", MeSO, new_env("Pendulum-v1"), FREQ, allow_version_change=True)
    # The code did not really change, so the numbers are the same; the record says the resume was not exact
    assert_same_run(full, resumed)
    (entry,) = json.loads((tmp_path / "run" / RESUMES_FILE).read_text())
    assert not entry["exact"]
    assert entry["versions_changed"] == {"sb3_meso_training_code": [versions["sb3_meso_training_code"], "0123456789abcdef"]}


@pytest.mark.parametrize("written, resumed", [("0", "1"), ("1", "0")])
def test_a_checkpoint_of_the_other_update_is_refused_unless_allowed(tmp_path, monkeypatch, written, resumed):
    # compile_update=None (the default) follows SB3_MESO_COMPILE_UPDATE in the process that loads the model, so a
    # checkpoint written eagerly would otherwise resume compiled, and the reverse; learning_starts beyond the
    # steps run: nothing trains, so nothing compiles
    monkeypatch.setenv("SB3_MESO_COMPILE_UPDATE", written)
    model = MeSO("MlpPolicy", new_env("Pendulum-v1"), **dict(OFF_POLICY, learning_starts=1000))
    assert model.uses_compiled_update == (written == "1")
    with pytest.raises(KeyboardInterrupt):
        model.learn(TOTAL, callback=[ExactCheckpointCallback(tmp_path / "run", FREQ), Crash(250)])
    monkeypatch.setenv("SB3_MESO_COMPILE_UPDATE", resumed)
    switch = {"compiled_update": [written == "1", resumed == "1"]}
    with pytest.raises(CheckpointError, match=r"other numeric switches.*compiled_update.*SB3_MESO_COMPILE_UPDATE"):
        load_checkpoint(tmp_path / "run", MeSO, new_env("Pendulum-v1"))
    assert not (tmp_path / "run" / RESUMES_FILE).exists()
    loaded, _ = load_checkpoint(tmp_path / "run", MeSO, new_env("Pendulum-v1"), allow_version_change=True)
    assert loaded.uses_compiled_update == (resumed == "1")
    (entry,) = json.loads((tmp_path / "run" / RESUMES_FILE).read_text())
    assert not entry["exact"] and entry["numerics_changed"] == switch


def test_a_resume_on_another_instruction_set_runs_on_and_is_recorded_as_not_exact(tmp_path, monkeypatch):
    from sb3_meso.common import numerics

    full = uninterrupted("meso", "Pendulum-v1", tmp_path)
    here = numerics.instruction_set(th.device("cpu"))
    monkeypatch.setattr(numerics, "instruction_set", lambda device: "OTHER")
    model = new_model("meso", "Pendulum-v1")
    with pytest.raises(KeyboardInterrupt):
        model.learn(TOTAL, callback=[ExactCheckpointCallback(tmp_path / "run", FREQ), Crash(250)])
    monkeypatch.undo()
    resumed = resume(tmp_path / "run", MeSO, new_env("Pendulum-v1"), FREQ)
    # Not another machine in truth, so the numbers are the same; the record says that they need not have been
    assert_same_run(full, resumed)
    (entry,) = json.loads((tmp_path / "run" / RESUMES_FILE).read_text())
    assert not entry["exact"]
    assert entry["numerics_changed"] == {"instruction_set": ["OTHER", here]}
    assert entry["versions_changed"] == {}


def test_a_full_disk_while_checkpointing_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    full = uninterrupted("meso", "Pendulum-v1", tmp_path)
    write = checkpoint_module.write_file
    state_writes = {"n": 0}

    def disk_full_at_the_third_state(path, data):
        if path.name == checkpoint_module.STATE_FILE:
            state_writes["n"] += 1
            if state_writes["n"] == 3:
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
        write(path, data)

    monkeypatch.setattr(checkpoint_module, "write_file", disk_full_at_the_third_state)
    model = new_model("meso", "Pendulum-v1")
    with pytest.raises(CheckpointError, match=r"at step 200 .*No space left on device.*checkpoint_100\) is intact"):
        model.learn(TOTAL, callback=ExactCheckpointCallback(tmp_path / "run", FREQ))
    monkeypatch.undo()
    assert [path.name for path in checkpoint_dirs(tmp_path / "run")] == ["checkpoint_100"]
    assert not list((tmp_path / "run").glob("**/*.staging"))
    assert_same_run(full, resume(tmp_path / "run", MeSO, new_env("Pendulum-v1"), FREQ))


def test_a_new_run_does_not_overwrite_the_checkpoints_of_another(tmp_path):
    model = new_model("meso", "Pendulum-v1")
    model.learn(150, callback=ExactCheckpointCallback(tmp_path / "run", FREQ))
    before = {path: path.read_bytes() for path in (tmp_path / "run").rglob("*") if path.is_file()}
    with pytest.raises(CheckpointError, match="holds the checkpoints of another run"):
        new_model("meso", "Pendulum-v1").learn(150, callback=ExactCheckpointCallback(tmp_path / "run", FREQ))
    assert {path: path.read_bytes() for path in (tmp_path / "run").rglob("*") if path.is_file()} == before


# --- issue 38: the manifest verified whole, links refused ----------------------------------------------------------


@pytest.fixture(scope="module")
def killed_at_550(tmp_path_factory) -> Path:
    """The checkpoints of a MeSO run killed at step 550 (its latest at step 500: chunks of steps 0, 100, ..., 500)."""
    save_path = tmp_path_factory.mktemp("killed") / "run"
    model = new_model("meso", "Pendulum-v1")
    with pytest.raises(KeyboardInterrupt):
        model.learn(TOTAL + 200, callback=[ExactCheckpointCallback(save_path, FREQ), Crash(550)])
    return save_path


@pytest.fixture
def killed_run(killed_at_550, tmp_path) -> Path:
    """A copy of :func:`killed_at_550`'s checkpoints, in its own folder (below ``tmp_path/outside``: a file there is
    outside the checkpoints)."""
    save_path = tmp_path / "inside" / "run"
    shutil.copytree(killed_at_550, save_path)
    (tmp_path / "outside").mkdir()
    return save_path


def set_pos(manifest, save_path):
    assert manifest["replay_buffer"]["pos"] == 500
    manifest["replay_buffer"]["pos"] = 400


def set_full(manifest, save_path):
    manifest["replay_buffer"]["full"] = True


def drop_a_chunk(manifest, save_path):
    chunks = manifest["replay_buffer"]["chunks"]
    dropped = chunks.pop(2)
    (save_path / "replay_buffer" / dropped["name"]).unlink()


def leave_out(name):
    def edit(manifest, save_path):
        del manifest["files"][name]

    return edit


def chunk_outside(manifest, save_path):
    """The last chunk's entry names ``../../x.npz``, a copy of it two folders up."""
    chunk = manifest["replay_buffer"]["chunks"][-1]
    shutil.copy(save_path / "replay_buffer" / chunk["name"], save_path.parent / "x.npz")
    chunk["name"] = "../../x.npz"


TAMPERING = {
    "pos 500 to 400": (set_pos, r"recorded at position 400 \(full: False\), its chunks add up to position 500"),
    "full true": (set_full, r"\(full: True\), its chunks add up to position 500 \(full: False\)"),
    "a chunk dropped with its file": (drop_a_chunk, r"holds 101 rows, not the 201 of the 200 steps since the chunk before it"),
    "state.json left out": (
        leave_out("state.json"),
        r"lists the files \['arrays.npz', 'model.zip'\].*missing: \['state.json'\]",
    ),
    "model.zip left out": (
        leave_out("model.zip"),
        r"lists the files \['arrays.npz', 'state.json'\].*missing: \['model.zip'\]",
    ),
    "chunk ../../x.npz": (chunk_outside, r"a chunk is named '../../x.npz', not chunk_<step>.npz"),
}


@pytest.mark.parametrize("rehash", [False, True], ids=["manifest edited", "manifest and its hash edited"])
@pytest.mark.parametrize("tampering", list(TAMPERING))
def test_an_edited_manifest_is_refused(killed_run, tampering, rehash):
    """
    Each edit the issue lists: alone, the manifest no longer matches the hash recorded beside the checkpoints; with
    the hash edited too, the manifest is refused for what it says (its files, its chunks, its buffer position).
    """
    edit, message = TAMPERING[tampering]
    edit_manifest(killed_run, edit, rehash)
    expected = message if rehash else "manifest.json is not the one recorded in .*manifests.json"
    with pytest.raises(CheckpointError, match=rf"checkpoint_500 is damaged: .*{expected}"):
        load_checkpoint(killed_run, MeSO, new_env("Pendulum-v1"))


def test_the_manifest_s_hash_is_recorded_for_the_latest_checkpoint_whenever_a_kill_comes(killed_run):
    """The record names the latest complete checkpoint only, and an unedited checkpoint resumes."""
    record = json.loads((killed_run / checkpoint_module.MANIFESTS_FILE).read_text())
    latest = checkpoint_dirs(killed_run)[-1]
    assert record == {latest.name: hashlib.sha256((latest / "manifest.json").read_bytes()).hexdigest()}
    model, _ = load_checkpoint(killed_run, MeSO, new_env("Pendulum-v1"))
    assert model.num_timesteps == 500 and model.replay_buffer.pos == 500


def keep_me(path: Path) -> Path:
    path.write_text("keep me")
    return path


def test_a_link_at_reached_is_refused_on_resume_and_its_target_untouched(killed_run, tmp_path):
    outside = keep_me(tmp_path / "outside" / "victim.txt")
    (killed_run / "reached").unlink()
    (killed_run / "reached").symlink_to(outside)
    with pytest.raises(CheckpointError, match=r"run/reached is a symbolic link \(to .*victim.txt\): checkpoints are not"):
        resume(killed_run, MeSO, new_env("Pendulum-v1"))
    assert outside.read_text() == "keep me" and (killed_run / "reached").is_symlink()


def test_a_link_at_replay_buffer_is_refused_on_resume_and_its_target_untouched(killed_run, tmp_path):
    outside = tmp_path / "outside" / "replay_buffer"
    shutil.move(killed_run / "replay_buffer", outside)
    keep_me(outside / "unrelated.txt")
    (killed_run / "replay_buffer").symlink_to(outside, target_is_directory=True)
    before = sorted(path.name for path in outside.iterdir())
    with pytest.raises(CheckpointError, match=r"run/replay_buffer is a symbolic link"):
        resume(killed_run, MeSO, new_env("Pendulum-v1"))
    assert sorted(path.name for path in outside.iterdir()) == before and (outside / "unrelated.txt").exists()


class PlantLink(BaseCallback):
    """At one step, put a link to ``outside`` at an entry of the checkpoint folder (an entry there moves to it)."""

    def __init__(self, save_path: Path, name: str, outside: Path, at_step: int):
        super().__init__()
        self.save_path, self.name, self.outside, self.at_step = save_path, name, outside, at_step

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at_step:
            if (self.save_path / self.name).exists():
                shutil.move(self.save_path / self.name, self.outside)
            (self.save_path / self.name).symlink_to(self.outside, target_is_directory=self.outside.is_dir())
        return True


def test_a_checkpoint_that_becomes_a_link_is_refused_as_a_link_not_as_a_failed_write(tmp_path):
    save_path, outside = tmp_path / "run", tmp_path / "outside_checkpoint"
    plant = PlantLink(save_path, "checkpoint_0", outside, at_step=50)
    with pytest.raises(CheckpointError) as refusal:
        new_model("meso", "Pendulum-v1").learn(TOTAL, callback=[ExactCheckpointCallback(save_path, FREQ), plant])
    assert "run/checkpoint_0 is a symbolic link" in str(refusal.value)
    assert "could not write the checkpoint" not in str(refusal.value)
    assert sorted(path.name for path in outside.iterdir()) == ["arrays.npz", "manifest.json", "model.zip", "state.json"]
    assert (save_path / "checkpoint_0").is_symlink() and not (save_path / "checkpoint_100").exists()


def test_a_link_planted_at_reached_during_a_run_is_not_written_through(tmp_path):
    save_path = tmp_path / "run"
    outside = keep_me(tmp_path / "victim.txt")
    plant = PlantLink(save_path, "reached", outside, at_step=50)
    with pytest.raises(CheckpointError, match=r"run/reached is a symbolic link"):
        new_model("meso", "Pendulum-v1").learn(TOTAL, callback=[ExactCheckpointCallback(save_path, FREQ), plant])
    assert outside.read_text() == "keep me"


# --- issue 38: loading a checkpoint runs no code from it -----------------------------------------------------------


def plant_in_a_wrapper(marker):
    """The payload among the attributes of the env's Monitor."""

    def plant(state):
        monitor = entry(state, "envs")[1]["dict"][1][1]["list"][0]["list"][0]
        assert entry(monitor, "class")[1] == "Monitor"
        entry(monitor, "attributes")[1]["dict"].append(["planted", payload_node(marker)])

    return plant


def plant_at(key, name="posix:system"):
    return lambda marker: lambda state: entry(state, key).__setitem__(1, payload_node(marker, name))


PLANTED = {
    "state.json": (plant_at("action_noise"), r"checkpoint_500/state.json .*names the named tuple 'posix:system'"),
    "a wrapper's state in state.json": (plant_in_a_wrapper, r"checkpoint_500/state.json .*'posix:system'"),
    # ``os.system`` through a module that imports os, as pickle's protocol 4 would resolve the dotted name
    "a dotted name through a listed module": (
        plant_at("rng", "stable_baselines3.common.utils:os.system"),
        r"names the named tuple 'stable_baselines3.common.utils:os.system', which this format never stores",
    ),
}


@pytest.mark.parametrize("where", list(PLANTED))
def test_a_payload_planted_in_the_state_is_refused_and_not_run(killed_run, tmp_path, where):
    """A node that would run a command were its class resolved, every hash made to match: refused, never resolved."""
    marker = tmp_path / "outside" / "ran"
    plant, message = PLANTED[where]
    plant_in_state(killed_run, plant(marker))
    with pytest.raises(CheckpointError, match=rf"{message}.*nothing it names was resolved or called"):
        resume(killed_run, MeSO, new_env("Pendulum-v1"))
    assert not marker.exists()


def test_a_pickle_planted_in_the_arrays_is_refused_and_not_run(killed_run, tmp_path):
    marker = tmp_path / "outside" / "ran"
    plant_in_arrays(killed_run, Payload(marker))
    with pytest.raises(CheckpointError, match=r"state.json is not a state this format writes \(Object arrays cannot"):
        resume(killed_run, MeSO, new_env("Pendulum-v1"))
    assert not marker.exists()


def test_a_payload_planted_in_the_model_zip_is_refused_and_not_run(killed_run, tmp_path):
    marker = tmp_path / "outside" / "ran"
    plant_in_model_zip(killed_run, "lr_schedule", Payload(marker))
    with pytest.raises(CheckpointError, match=r"model.zip's entry 'lr_schedule' is pickled \(SB3's cloudpickle\), which"):
        resume(killed_run, MeSO, new_env("Pendulum-v1"))
    assert not marker.exists()


def test_a_checkpoint_is_json_plain_arrays_and_weights_only_tensors(killed_run):
    """The state is JSON, its arrays plain; the model zip holds JSON and the tensors torch reads weights-only."""
    checkpoint = checkpoint_dirs(killed_run)[-1]
    assert sorted(path.name for path in checkpoint.iterdir()) == ["arrays.npz", "manifest.json", "model.zip", "state.json"]
    json.loads((checkpoint / "state.json").read_text())
    with np.load(checkpoint / "arrays.npz", allow_pickle=False) as arrays:
        assert all(not arrays[name].dtype.hasobject for name in arrays.files)
    with zipfile.ZipFile(checkpoint / "model.zip") as archive:
        data = json.loads(archive.read("data"))
        assert not [key for key, item in data.items() if isinstance(item, dict) and ":serialized:" in item]
        for name in archive.namelist():
            if name.endswith(".pth"):
                th.load(io.BytesIO(archive.read(name)), weights_only=True)


def closure_schedule(initial: float):
    """A learning-rate schedule that is code (a closure), which no checkpoint stores."""

    def schedule(progress_remaining: float) -> float:
        return initial * progress_remaining

    return schedule


def test_a_closure_schedule_is_not_stored_and_resumes_given(tmp_path):
    schedule = closure_schedule(1e-3)
    full = uninterrupted("meso", "Pendulum-v1", tmp_path, learning_rate=schedule)
    model = new_model("meso", "Pendulum-v1", learning_rate=schedule)
    with pytest.raises(KeyboardInterrupt):
        model.learn(TOTAL, callback=[ExactCheckpointCallback(tmp_path / "run", FREQ), Crash(250)])
    with pytest.raises(
        CheckpointError,
        match=r"model.zip does not store \['learning_rate', 'lr_schedule'\] \(the model's 'learning_rate' is a "
        r"function \(builtins:function: code, .*custom_objects=\{'learning_rate': \.\.\., 'lr_schedule': \.\.\.\}",
    ):
        load_checkpoint(tmp_path / "run", MeSO, new_env("Pendulum-v1"))
    given = dict(learning_rate=schedule, lr_schedule=schedule)
    assert_same_run(full, resume(tmp_path / "run", MeSO, new_env("Pendulum-v1"), custom_objects=given))
    # Exact only if the given objects are the run's, which no check sees: the record lists them
    (record,) = json.loads((tmp_path / "run" / RESUMES_FILE).read_text())
    assert record["exact"] and record["objects_given"] == ["learning_rate", "lr_schedule"]


def test_the_zoo_s_schedule_and_activation_resume_without_any_unpickling(tmp_path, monkeypatch):
    """``lin_7.3e-4`` and ``activation_fn=nn.ReLU`` in a hyperparameter file: listed classes; nothing is unpickled."""
    from rl_zoo3.utils import linear_schedule

    def zoo_model():
        zoo = dict(learning_rate=linear_schedule(7.3e-4), policy_kwargs=dict(net_arch=[16, 16], activation_fn=th.nn.ReLU))
        return SAC("MlpPolicy", new_env("Pendulum-v1"), **{**copy.deepcopy(OFF_POLICY), **zoo})

    full = zoo_model().learn(TOTAL, callback=ExactCheckpointCallback(tmp_path / "uninterrupted", FREQ))
    with pytest.raises(KeyboardInterrupt):
        zoo_model().learn(TOTAL, callback=[ExactCheckpointCallback(tmp_path / "run", FREQ), Crash(250)])

    def no_unpickling(*args, **kwargs):
        raise AssertionError("a resume unpickled something")

    for module, name in [(cloudpickle, "loads"), (pickle, "loads"), (pickle, "load"), (pickle, "Unpickler")]:
        monkeypatch.setattr(module, name, no_unpickling)
    assert_same_run(full, resume(tmp_path / "run", SAC, new_env("Pendulum-v1")))


def test_humanoid_s_simulator_state_is_restored_whole(tmp_path):
    """
    A MuJoCo env with contacts and a reward read from the simulator before its step (Humanoid's centre of mass):
    stored and read back into a fresh env, the next steps give the same observations and rewards bit for bit.
    """
    env, fresh = (make_vec_env("Humanoid-v5", n_envs=1, seed=0) for _ in range(2))
    env.reset()
    fresh.reset()
    actions = np.random.default_rng(0).uniform(-0.4, 0.4, size=(40, 1, env.action_space.shape[0])).astype(np.float32)
    for action in actions[:20]:
        env.step(action)
    arrays = {}
    node = json.loads(json.dumps(encode(checkpoint_module.envs_state(env), arrays, "the envs")))
    checkpoint_module.set_envs_state(fresh, decode(node, arrays))
    for action in actions[20:]:
        (obs, reward, *_), (fresh_obs, fresh_reward, *_) = env.step(action), fresh.step(action)
        assert obs.tobytes() == fresh_obs.tobytes() and reward.tobytes() == fresh_reward.tobytes()


class _Opaque:
    """A class the checkpoint format does not store (outside sb3_meso.state_format's lists)."""


class _WrapperWithOpaqueState(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.opaque = _Opaque()


def test_an_env_whose_state_the_format_cannot_store_is_refused_at_the_first_checkpoint(tmp_path):
    """Refused when the run starts, naming the wrapper and its attribute, rather than pickled or resumed inexactly."""
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0, wrapper_class=_WrapperWithOpaqueState)
    model = MeSO("MlpPolicy", env, compile_update=False, **OFF_POLICY)
    with pytest.raises(
        CheckpointError,
        match=r"the state of _WrapperWithOpaqueState\['attributes'\]\['opaque'\] is a test_checkpoint:_Opaque, which "
        r"this format does not store; an exact checkpoint stores numbers, .*a dict rather than an object of your own",
    ):
        model.learn(TOTAL, callback=ExactCheckpointCallback(tmp_path / "checkpoints", FREQ))
    assert model.num_timesteps == 0 and not checkpoint_dirs(tmp_path / "checkpoints")
