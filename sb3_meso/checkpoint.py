"""
Exact checkpoints: stop a training run at any moment and resume it to the same numbers.

SB3's ``save``/``load`` keeps a model's parameters and optimizers, but not the rest of a run: the replay buffer
(``save_replay_buffer`` writes all of it each time), the random generators (``load`` re-seeds them), the
environments' own state (``learn`` resets them) or the values logged but not yet written. A run continued from
``save``/``load`` therefore follows another trajectory than the uninterrupted run. A checkpoint written by
:class:`ExactCheckpointCallback` holds all of it, and :func:`resume` continues ``learn`` from it, bit for bit:

- the model zip (SB3's ``save``: parameters, optimizers, ``log_ent_coef``, target networks, the counters,
  ``_last_obs``, ``ep_info_buffer``, the schedule progress);
- the replay buffer, **incrementally**: each checkpoint writes only the rows added since the previous one (a chunk),
  and a full snapshot replaces the chain once the chunks add up to twice the buffer;
- every random generator training draws from: Python's, NumPy's global, torch's (CPU and CUDA), each space's and
  each environment's;
- each environment's state, wrapper by wrapper (``TimeLimit``'s and ``Monitor``'s counters, a MuJoCo env's
  ``MjData`` copied with ``mj_copyData``), and the ``VecEnv`` layers' (``VecNormalize``'s statistics);
- the action noise (``learn`` would reset it) and the logger's values not yet written.

A checkpoint is taken at the start of a rollout, after the previous rollout's gradient steps: the one moment at
which ``learn``'s loop can be entered again without skipping or repeating anything. Each is written to a staging
folder, every file fsynced, then renamed into place; only then is the previous checkpoint removed. Its
``manifest.json`` records every file's size and SHA-256, the package versions and what the run is (algorithm,
envs), and :func:`resume` refuses a checkpoint that does not match.

**Stages of one run.** ``ExactCheckpointCallback(..., pause_at=N)`` pauses the run at the first rollout start at or
after step ``N``: it writes a checkpoint there and raises :class:`TrainingPaused` out of ``learn``. The run keeps the
schedule of its whole budget (``learn(1_000_000)`` paused at 200000 has the learning rate, ``alpha'`` and progress of
the 1M run), and ``resume(..., pause_at=M)`` continues it, to the next stage or to its end, with the numbers of the
run that never paused.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import io
import json
import os
import pickle
import random
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import StateDependentNoiseDistribution
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_meso.common.numerics import INSTRUCTION_SET, SWITCHES, numerics

CHECKPOINT_FORMAT = 3
MANIFEST_FILE = "manifest.json"
MODEL_FILE = "model.zip"
STATE_FILE = "state.pkl"
CHUNKS_DIR = "replay_buffer"
# Beside the checkpoints: every resume of the run so far, and the last step the run is known to have reached
RESUMES_FILE = "resumes.json"
REACHED_FILE = "reached"
# Environment steps between two writes of REACHED_FILE: a resume counts the steps run again to this precision
REACHED_EVERY = 100
_PREFIX = "checkpoint_"
_STAGING_SUFFIX = ".staging"

# Layer attributes that are not state of the run: the inner layer (saved on its own), constants rebuilt by the
# constructor, and resources. Spaces are restored through their generators only, so that the objects shared between
# layers (and with the model) stay shared.
_NOT_STATE = frozenset(
    {
        "env",
        "envs",
        "venv",
        "model",
        "mujoco_renderer",
        "results_writer",
        "spec",
        "_cached_spec",
        "metadata",
        "_metadata",
        "action_space",
        "observation_space",
        "_action_space",
        "_observation_space",
        "single_action_space",
        "single_observation_space",
    }
)
_SPACES = ("action_space", "observation_space", "_action_space", "_observation_space")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: incomplete, damaged, or of another run or version."""


class TrainingPaused(Exception):
    """
    Raised out of ``learn`` by :class:`ExactCheckpointCallback` with ``pause_at``, once the run's checkpoint at the
    pause is written: the run is paused, neither finished nor failed, and :func:`resume` continues it.

    :param step: the step of the checkpoint the run paused at
    :param total_timesteps: the run's budget, which its schedules follow
    :param save_path: the folder of its checkpoints
    """

    def __init__(self, step: int, total_timesteps: int, save_path: Path):
        super().__init__(
            f"paused at step {step} of {total_timesteps}, with an exact checkpoint in {save_path}: resume() continues it"
        )
        self.step = step
        self.total_timesteps = total_timesteps
        self.save_path = save_path


# --- files --------------------------------------------------------------------------------------------------------


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _fsync_dir(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _write_durably(path: Path, data: bytes) -> None:
    """``data`` into ``path`` through a staging file, fsynced, renamed into place."""
    staging = path.with_name(path.name + _STAGING_SUFFIX)
    with open(staging, "wb") as file:
        file.write(data)
        file.flush()
        os.fsync(file.fileno())
    os.replace(staging, path)


def _file_record(path: Path) -> dict[str, Any]:
    return {"bytes": path.stat().st_size, "sha256": _sha256(path)}


def _versions() -> dict[str, str]:
    """The versions whose code decides a run's numbers (gymnasium's: the envs' dynamics)."""
    import gymnasium
    import stable_baselines3

    from sb3_meso.version import __version__, training_code_digest

    return {
        "sb3_meso": __version__,
        "sb3_meso_training_code": training_code_digest(),
        "stable_baselines3": stable_baselines3.__version__,
        "torch": th.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": np.__version__,
    }


def _identity(model: BaseAlgorithm) -> dict[str, Any]:
    """What a checkpoint belongs to: the algorithm, the envs, the library versions and the numeric switches."""
    env = model.get_env()
    env_ids = [getattr(spec, "id", None) for spec in (env.get_attr("spec") if env is not None else [])]
    return {
        "algorithm": type(model).__name__,
        "env_ids": env_ids,
        "n_envs": model.n_envs,
        "versions": _versions(),
        "numerics": numerics(model),
    }


def _numerics_changes(saved: dict[str, Any], model: BaseAlgorithm) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    How the numeric switches the loaded ``model`` runs under differ from the checkpoint's ``saved`` ones.

    :return: the switches (:data:`~sb3_meso.common.numerics.SWITCHES`) that differ, and the instruction set if it
        differs, each as ``{name: [checkpoint's, this process's]}``
    """
    now = numerics(model)
    changed = {name: [saved.get(name), now[name]] for name in SWITCHES if saved.get(name) != now[name]}
    moved = {name: [saved.get(name), now[name]] for name in (INSTRUCTION_SET,) if saved.get(name) != now[name]}
    return changed, moved


# --- random generators --------------------------------------------------------------------------------------------


def _rng_states() -> dict[str, Any]:
    return {"python": random.getstate(), "numpy": np.random.get_state(), **_torch_rng_states()}


def _set_rng_states(states: dict[str, Any]) -> None:
    if "python" in states:
        random.setstate(states["python"])
        np.random.set_state(states["numpy"])
    th.set_rng_state(states["torch"])
    if "torch_cuda" in states and th.cuda.is_available():
        th.cuda.set_rng_state_all(states["torch_cuda"])


# --- gSDE ---------------------------------------------------------------------------------------------------------


def _noise_owner(model: BaseAlgorithm) -> Any:
    """What ``collect_rollouts`` calls ``reset_noise`` on (off-policy: the actor; on-policy: the policy), if gSDE."""
    owner = getattr(model, "actor", None) or model.policy
    return owner if getattr(model, "use_sde", False) else None


def _record_draws(model: BaseAlgorithm) -> None:
    """
    Keep torch's generator states from just before each gSDE draw of the exploration matrices, on the distribution:
    the draw at a rollout's start comes before the checkpoint, so a resume makes it again from the state before it.
    """
    owner = _noise_owner(model)
    distribution = getattr(owner, "action_dist", None)
    if not isinstance(distribution, StateDependentNoiseDistribution) or hasattr(distribution, "rng_before_draw"):
        return
    sample_weights = distribution.sample_weights

    def sample_weights_recorded(log_std: th.Tensor, batch_size: int = 1) -> None:
        distribution.rng_before_draw = _torch_rng_states()
        sample_weights(log_std, batch_size)

    distribution.rng_before_draw = None
    distribution.sample_weights = sample_weights_recorded


def _torch_rng_states() -> dict[str, Any]:
    states = {"torch": th.get_rng_state()}
    if th.cuda.is_available():
        states["torch_cuda"] = th.cuda.get_rng_state_all()
    return states


# --- environments -------------------------------------------------------------------------------------------------


def _vec_layers(env: VecEnv) -> list[Any]:
    """The VecEnv wrappers from the outside in, then the VecEnv itself."""
    layers = [env]
    while isinstance(layers[-1], VecEnvWrapper):
        layers.append(layers[-1].venv)
    return layers


def _env_layers(env: Any) -> list[Any]:
    """A gym env's wrappers from the outside in, then the unwrapped env."""
    layers = [env]
    while hasattr(layers[-1], "env"):
        layers.append(layers[-1].env)
    return layers


def _layer_state(layer: Any) -> dict[str, Any]:
    state = {key: value for key, value in vars(layer).items() if key not in _NOT_STATE}
    spaces = {name: getattr(vars(layer)[name], "_np_random", None) for name in _SPACES if vars(layer).get(name) is not None}
    try:
        return {"class": type(layer).__qualname__, "attributes": pickle.dumps(state), "space_generators": spaces}
    except Exception as error:
        raise CheckpointError(
            f"the state of {type(layer).__qualname__} cannot be saved ({type(error).__name__}: {error})"
        ) from error


def _set_layer_state(layer: Any, saved: dict[str, Any]) -> None:
    if type(layer).__qualname__ != saved["class"]:
        raise CheckpointError(f"the env to resume has a {type(layer).__qualname__} where the checkpoint has {saved['class']}")
    attributes = pickle.loads(saved["attributes"])
    mj_data = attributes.pop("data", None)
    if mj_data is not None and type(mj_data).__module__.startswith("mujoco"):
        import mujoco

        # The simulator's state goes into the env's own MjData, which its model and renderer point to
        mujoco.mj_copyData(layer.data, layer.model, mj_data)
    elif mj_data is not None:
        attributes["data"] = mj_data
    vars(layer).update(attributes)
    for name, generator in saved["space_generators"].items():
        vars(layer)[name]._np_random = generator


def envs_state(env: VecEnv) -> dict[str, Any]:
    """The state of a ``DummyVecEnv`` (and its VecEnv wrappers) and of each env in it, wrapper by wrapper."""
    layers = _vec_layers(env)
    if not isinstance(layers[-1], DummyVecEnv):
        raise CheckpointError(
            f"exact checkpoints need a DummyVecEnv (its envs live in this process), not {type(layers[-1]).__name__}"
        )
    return {
        "vec_layers": [_layer_state(layer) for layer in layers],
        "envs": [[_layer_state(layer) for layer in _env_layers(sub_env)] for sub_env in layers[-1].envs],
    }


def set_envs_state(env: VecEnv, saved: dict[str, Any]) -> None:
    """Put ``env``, built as the saved one, into the state :func:`envs_state` saved."""
    layers = _vec_layers(env)
    if len(layers) != len(saved["vec_layers"]) or len(getattr(layers[-1], "envs", [])) != len(saved["envs"]):
        raise CheckpointError("the env to resume is not built as the checkpointed one (other wrappers or number of envs)")
    for layer, layer_saved in zip(layers, saved["vec_layers"], strict=True):
        _set_layer_state(layer, layer_saved)
    for sub_env, sub_saved in zip(layers[-1].envs, saved["envs"], strict=True):
        sub_layers = _env_layers(sub_env)
        if len(sub_layers) != len(sub_saved):
            raise CheckpointError("the env to resume is not wrapped as the checkpointed one")
        for layer, layer_saved in zip(sub_layers, sub_saved, strict=True):
            _set_layer_state(layer, layer_saved)


# --- replay buffer ------------------------------------------------------------------------------------------------


def _row_arrays(buffer: ReplayBuffer) -> dict[str, np.ndarray]:
    """The buffer's arrays indexed by position, by name (``observations/key`` for a Dict buffer)."""
    arrays = {}
    for name, value in vars(buffer).items():
        if isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == buffer.buffer_size:
            arrays[name] = value
        elif isinstance(value, dict):
            arrays.update({f"{name}/{key}": array for key, array in value.items() if isinstance(array, np.ndarray)})
    return arrays


def _check_buffer(buffer: ReplayBuffer) -> None:
    """SB3's replay buffers whose whole state is their rows, ``pos`` and ``full`` (HER's has episode bookkeeping)."""
    if type(buffer).__module__ != "stable_baselines3.common.buffers" or not isinstance(buffer, ReplayBuffer):
        raise CheckpointError(
            f"exact checkpoints of a {type(buffer).__name__} are not supported (ReplayBuffer, DictReplayBuffer and "
            "NStepReplayBuffer are)"
        )


def _buffer_chunk(buffer: ReplayBuffer, rows: np.ndarray) -> bytes:
    """The rows ``rows`` of every array of the buffer, as an ``.npz`` file."""
    content = io.BytesIO()
    np.savez(content, rows=rows, **{name: array[rows] for name, array in _row_arrays(buffer).items()})
    return content.getvalue()


def _apply_buffer_chunk(buffer: ReplayBuffer, path: Path) -> None:
    arrays = _row_arrays(buffer)
    with np.load(path) as chunk:
        rows = chunk["rows"]
        for name, array in arrays.items():
            array[rows] = chunk[name]


# --- checkpoints --------------------------------------------------------------------------------------------------


def checkpoint_dirs(save_path: str | os.PathLike) -> list[Path]:
    """The complete checkpoints under ``save_path``, oldest first (staging folders are not checkpoints)."""
    root = Path(save_path)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith(_PREFIX) and p.name[len(_PREFIX) :].isdigit()]
    return sorted(found, key=lambda p: int(p.name[len(_PREFIX) :]))


def _latest_checkpoint(save_path: str | os.PathLike) -> Path:
    checkpoints = checkpoint_dirs(save_path)
    if not checkpoints:
        raise CheckpointError(f"no checkpoint under {save_path}")
    return checkpoints[-1]


def _verified_manifest(checkpoint: Path) -> dict[str, Any]:
    """The checkpoint's manifest, after every file it names was found with its recorded size and hash."""
    try:
        manifest = json.loads((checkpoint / MANIFEST_FILE).read_text())
        files = {checkpoint / name: record for name, record in manifest["files"].items()}
        files |= {checkpoint.parent / CHUNKS_DIR / chunk["name"]: chunk for chunk in manifest["replay_buffer"]["chunks"]}
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise CheckpointError(f"{checkpoint} has no readable manifest ({type(error).__name__}: {error})") from error
    for path, record in files.items():
        if not path.is_file() or _file_record(path) != {"bytes": record["bytes"], "sha256": record["sha256"]}:
            raise CheckpointError(f"{checkpoint} is damaged: {path.name} is missing or differs from its record")
    if manifest.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{checkpoint} has checkpoint format {manifest.get('format')}, not {CHECKPOINT_FORMAT}")
    return manifest


class ExactCheckpointCallback(BaseCallback):
    """
    Write an exact checkpoint of the run under ``save_path`` every ``checkpoint_freq`` environment steps (at the
    first rollout start at or after each multiple); :func:`resume` continues from the latest one.

    :param save_path: the folder of the checkpoints (one complete checkpoint is kept, plus the replay buffer's chunks)
    :param checkpoint_freq: environment steps between checkpoints
    :param callbacks_with_state: the run's other callbacks whose state is part of the run (they have
        ``checkpoint_state()`` and ``restore_checkpoint_state(state)``, as
        :class:`~sb3_meso.callbacks.PaperMetricsCallback`), saved with each checkpoint
    :param verbose: 1 to print a line per checkpoint
    :param pause_at: pause the run at the first rollout start at or after this step, below its budget: write a
        checkpoint there and raise :class:`TrainingPaused` (``None``: run to the budget)
    """

    def __init__(
        self,
        save_path: str | os.PathLike,
        checkpoint_freq: int,
        callbacks_with_state: Sequence[BaseCallback] = (),
        verbose: int = 0,
        pause_at: int | None = None,
    ):
        super().__init__(verbose)
        if pause_at is not None and (isinstance(pause_at, bool) or not isinstance(pause_at, int) or pause_at < 1):
            raise ValueError(f"`pause_at` must be None or an int >= 1, got {pause_at!r}")
        self.pause_at = pause_at
        self.callbacks_with_state = list(callbacks_with_state)
        if isinstance(checkpoint_freq, bool) or not isinstance(checkpoint_freq, int) or checkpoint_freq < 1:
            raise ValueError(f"`checkpoint_freq` must be an int >= 1, got {checkpoint_freq!r}")
        self.save_path = Path(save_path)
        self.checkpoint_freq = checkpoint_freq
        # The replay buffer's chain of chunks, and where the last checkpoint left it
        self._chunks: list[dict[str, Any]] = []
        self._saved_timesteps: int | None = None
        self._saved_pos = 0
        # What resume() hands over for the first rollout: the logger's unwritten values, the action noise
        self._pending_restore: dict[str, Any] | None = None
        # For a resumed gSDE run: torch's generators before the checkpointed rollout's draw, and all at the checkpoint
        self._pending_draw: tuple[dict[str, Any], dict[str, Any]] | None = None
        #: Every resume of the run so far (``at``, ``from_step``, ``steps_run_again``, ``exact``,
        #: ``versions_changed``), oldest first; kept in ``resumes.json`` beside the checkpoints
        self.resumes: list[dict[str, Any]] = []

    def _on_training_start(self) -> None:
        _record_draws(self.model)
        if self._saved_timesteps is None and checkpoint_dirs(self.save_path):
            # A new run would replace them with its own: the run they belong to could no longer be resumed
            raise CheckpointError(
                f"{self.save_path} holds the checkpoints of another run: continue that run with resume() or "
                "load_checkpoint(), or give this one another folder"
            )
        if self._pending_restore is not None:
            logger_values = self._pending_restore["logger"]
            self.model.logger.name_to_value.update(logger_values["values"])
            self.model.logger.name_to_count.update(logger_values["counts"])
            self.model.logger.name_to_excluded.update(logger_values["excluded"])
            # learn() resets the noise (an Ornstein-Uhlenbeck process would restart); the run's own state goes back
            self.model.action_noise = self._pending_restore["action_noise"]
            self._pending_restore = None

    def _on_rollout_start(self) -> None:
        if self._pending_draw is not None:
            # The resumed rollout drew its gSDE matrices from the generators as load left them; the run drew them
            # from the state before its draw: draw again from there, then every generator is as at the checkpoint
            rng_before_draw, rng = self._pending_draw
            self._pending_draw = None
            _set_rng_states(rng_before_draw)
            _noise_owner(self.model).reset_noise(self.model.get_env().num_envs)
            _set_rng_states(rng)
        freq = self.checkpoint_freq
        if self._saved_timesteps is None or self.num_timesteps // freq > self._saved_timesteps // freq:
            self.save()
        if self.pause_at is not None and self.pause_at <= self.num_timesteps < self.model._total_timesteps:
            if self._saved_timesteps != self.num_timesteps:
                self.save()
            # Out of learn() at once: the model stays as checkpointed, and no callback runs past the pause
            raise TrainingPaused(self.num_timesteps, self.model._total_timesteps, self.save_path)

    def _on_step(self) -> bool:
        # Where the run got to, for the next resume to say how many steps it runs again (a kill leaves no other trace)
        if self.num_timesteps % REACHED_EVERY < self.model.n_envs and self.save_path.is_dir():
            (self.save_path / REACHED_FILE).write_text(str(self.num_timesteps))
        return True

    def _on_training_end(self) -> None:
        # The finished run, so that it can be continued past its budget. Only when the budget was reached: the zoo
        # also calls on_training_end after an interruption, in the middle of a rollout, where no checkpoint is exact.
        if self.num_timesteps >= self.model._total_timesteps and self.num_timesteps != self._saved_timesteps:
            self.save()

    def save(self) -> Path:
        """
        Write a checkpoint of the run now (at a rollout start), then remove the previous one.

        :raise CheckpointError: the checkpoint could not be written (a full disk, say); the previous one is intact
        """
        chain = (list(self._chunks), self._saved_pos)
        try:
            return self._save()
        except OSError as error:
            self._chunks, self._saved_pos = chain
            for leftover in [*self.save_path.glob(f"*{_STAGING_SUFFIX}"), *self.save_path.glob(f"*/*{_STAGING_SUFFIX}")]:
                with contextlib.suppress(OSError):
                    shutil.rmtree(leftover) if leftover.is_dir() else leftover.unlink()
            previous = checkpoint_dirs(self.save_path)
            kept = f"the previous checkpoint ({previous[-1]}) is intact" if previous else "there is no earlier checkpoint"
            raise CheckpointError(
                f"could not write the checkpoint at step {self.num_timesteps} into {self.save_path} "
                f"({type(error).__name__}: {error}); {kept}"
            ) from error

    def _save(self) -> Path:
        model = self.model
        self.save_path.mkdir(parents=True, exist_ok=True)
        chunks_dir = self.save_path / CHUNKS_DIR
        chunks_dir.mkdir(exist_ok=True)
        for leftover in self.save_path.glob(f"*{_STAGING_SUFFIX}"):
            shutil.rmtree(leftover) if leftover.is_dir() else leftover.unlink()

        buffer_meta = None
        buffer = getattr(model, "replay_buffer", None)
        if buffer is not None:
            buffer_meta = self._save_buffer_chunk(buffer, chunks_dir)

        final = self.save_path / f"{_PREFIX}{model.num_timesteps}"
        staging = final.with_name(final.name + _STAGING_SUFFIX)
        staging.mkdir()
        model.save(staging / MODEL_FILE)
        with open(staging / MODEL_FILE, "rb+") as file:
            os.fsync(file.fileno())
        logger = model.logger
        state = {
            "rng": _rng_states(),
            "envs": envs_state(model.get_env()),
            "action_noise": model.action_noise,
            "rng_before_draw": getattr(getattr(_noise_owner(model), "action_dist", None), "rng_before_draw", None),
            "callbacks": [callback.checkpoint_state() for callback in self.callbacks_with_state],
            "logger": {
                "values": dict(logger.name_to_value),
                "counts": dict(logger.name_to_count),
                "excluded": dict(logger.name_to_excluded),
            },
        }
        _write_durably(staging / STATE_FILE, pickle.dumps(state))
        manifest = {
            "format": CHECKPOINT_FORMAT,
            "num_timesteps": model.num_timesteps,
            "total_timesteps": model._total_timesteps,
            "checkpoint_freq": self.checkpoint_freq,
            "identity": _identity(model),
            "files": {name: _file_record(staging / name) for name in (MODEL_FILE, STATE_FILE)},
            "replay_buffer": buffer_meta or {"chunks": []},
        }
        _write_durably(staging / MANIFEST_FILE, json.dumps(manifest, indent=1).encode())
        _fsync_dir(staging)
        os.replace(staging, final)
        _fsync_dir(self.save_path)
        # Only now that the new checkpoint is complete: the previous ones, and the chunks no checkpoint needs
        for old in checkpoint_dirs(self.save_path):
            if old != final:
                shutil.rmtree(old)
        needed = {chunk["name"] for chunk in self._chunks}
        for chunk_file in chunks_dir.iterdir():
            if chunk_file.name not in needed:
                chunk_file.unlink()
        self._saved_timesteps = model.num_timesteps
        if self.verbose:
            print(f"checkpoint at step {model.num_timesteps}: {final}")
        return final

    def _save_buffer_chunk(self, buffer: ReplayBuffer, chunks_dir: Path) -> dict[str, Any]:
        """Write the rows added since the previous checkpoint (or all of them) as a new chunk of the chain."""
        _check_buffer(buffer)
        size = buffer.buffer_size
        filled = size if buffer.full else buffer.pos
        added = (self.model.num_timesteps - (self._saved_timesteps or 0)) // self.model.n_envs
        chain_rows = sum(chunk["rows"] for chunk in self._chunks)
        if self._saved_timesteps is None or added >= size or chain_rows + added > 2 * size:
            # A snapshot of the filled rows starts a new chain
            rows = np.arange(filled)
            self._chunks = []
        else:
            # The rows from the previous position to the current one, included: a memory-optimised buffer writes
            # the next observation into the row at ``pos``
            rows = (self._saved_pos + np.arange(added + 1)) % size
        # Named by the checkpoint's step, which no other checkpoint of the run has
        path = chunks_dir / f"chunk_{self.model.num_timesteps:012d}.npz"
        _write_durably(path, _buffer_chunk(buffer, rows))
        self._chunks.append({"name": path.name, "rows": len(rows), **_file_record(path)})
        self._saved_pos = buffer.pos
        return {"chunks": list(self._chunks), "pos": buffer.pos, "full": buffer.full}


def load_checkpoint(
    save_path: str | os.PathLike,
    algorithm_class: type[BaseAlgorithm],
    env: VecEnv,
    allow_version_change: bool = False,
    callbacks_with_state: Sequence[BaseCallback] = (),
    **load_kwargs: Any,
) -> tuple[BaseAlgorithm, ExactCheckpointCallback]:
    """
    The run of the latest checkpoint under ``save_path``, as it was when the checkpoint was written: the model with
    its replay buffer and every random generator, and ``env`` (built as the run's env was, e.g. by the same
    ``make_vec_env`` call) in the state the run's env had.

    :param save_path: the checkpoint folder that :class:`ExactCheckpointCallback` writes
    :param algorithm_class: the model's class (``MeSO``, ``SAC``, ...)
    :param env: a fresh VecEnv built as the run's
    :param allow_version_change: resume although the package's training code, a library version or a numeric
        switch (compiled or eager update, bf16, device: :mod:`sb3_meso.common.numerics`) differs from the
        checkpoint's (the numbers may then differ from an uninterrupted run; the resume is recorded as not exact).
        A resume on another instruction set (an AVX2 machine after an AVX-512 one) is allowed and recorded as not
        exact
    :param callbacks_with_state: fresh instances of the callbacks the run checkpointed the state of, in the same
        order (see :class:`ExactCheckpointCallback`); they continue from it
    :param load_kwargs: passed to ``algorithm_class.load``
    :return: the model, and the checkpoint callback to pass to ``learn`` (it continues the same checkpoint chain, at
        the run's ``checkpoint_freq`` unless it is set anew)
    :raise CheckpointError: no usable checkpoint, or one of another run or version
    """
    checkpoint = _latest_checkpoint(save_path)
    manifest = _verified_manifest(checkpoint)
    identity = manifest["identity"]
    if identity["algorithm"] != algorithm_class.__name__:
        raise CheckpointError(f"{checkpoint} is a checkpoint of {identity['algorithm']}, not of {algorithm_class.__name__}")
    env_ids = [getattr(spec, "id", None) for spec in env.get_attr("spec")]
    if env_ids != identity["env_ids"]:
        raise CheckpointError(f"{checkpoint} is a run on {identity['env_ids']}, not on the env given ({env_ids})")
    changed = {
        name: [saved, _versions().get(name)] for name, saved in identity["versions"].items() if _versions().get(name) != saved
    }
    if changed and not allow_version_change:
        raise CheckpointError(
            f"{checkpoint} was written by other code or library versions ({changed}: checkpoint's, this process's); "
            "pass allow_version_change=True to resume anyway (the run then records that it was not exact)"
        )
    # force_reset=False: the run goes on from its last observation, as uninterrupted (SB3's default resets the env)
    model = algorithm_class.load(checkpoint / MODEL_FILE, env=env, force_reset=False, **load_kwargs)
    switched, moved = _numerics_changes(identity["numerics"], model)
    if switched and not allow_version_change:
        raise CheckpointError(
            f"{checkpoint} was written by a run under other numeric switches ({switched}: checkpoint's, this "
            "process's); load it as the run ran (compile_update, or the SB3_MESO_COMPILE_UPDATE environment "
            "variable, bf16_matmul, device), or pass allow_version_change=True to resume anyway (the run then "
            "records that it was not exact)"
        )
    # The model's spaces are the env's, as in the run (load unpickles copies): the warm-up draws of
    # ``action_space.sample()`` advance the env's generator, as they did
    model.action_space = model.get_env().action_space
    model.observation_space = model.get_env().observation_space
    with open(checkpoint / STATE_FILE, "rb") as file:
        state = pickle.load(file)

    if len(callbacks_with_state) != len(state["callbacks"]):
        raise CheckpointError(
            f"{checkpoint} holds the state of {len(state['callbacks'])} callback(s), {len(callbacks_with_state)} given"
        )
    for stateful, callback_state in zip(callbacks_with_state, state["callbacks"], strict=True):
        stateful.restore_checkpoint_state(callback_state)
    callback = ExactCheckpointCallback(save_path, manifest["checkpoint_freq"], callbacks_with_state)
    buffer_meta = manifest["replay_buffer"]
    buffer = getattr(model, "replay_buffer", None)
    if buffer is not None:
        _check_buffer(buffer)
        for chunk in buffer_meta["chunks"]:
            _apply_buffer_chunk(buffer, Path(save_path) / CHUNKS_DIR / chunk["name"])
        buffer.pos, buffer.full = buffer_meta["pos"], buffer_meta["full"]
        callback._chunks = list(buffer_meta["chunks"])
        callback._saved_pos = buffer.pos
    callback._saved_timesteps = manifest["num_timesteps"]
    callback.resumes = _record_resume(Path(save_path), manifest["num_timesteps"], changed, {**switched, **moved})
    callback._pending_restore = {"logger": state["logger"], "action_noise": state["action_noise"]}
    if state["rng_before_draw"] is not None:
        callback._pending_draw = (state["rng_before_draw"], state["rng"])
    set_envs_state(model.get_env(), state["envs"])
    # Last: nothing after this may draw a random number before learn() continues
    _set_rng_states(state["rng"])
    return model, callback


def _record_resume(
    save_path: Path, from_step: int, versions_changed: dict[str, Any], numerics_changed: dict[str, Any]
) -> list[dict[str, Any]]:
    """
    Add this resume to the run's ``resumes.json`` and return them all. It is exact when neither the versions nor the
    numeric switches or instruction set (``numerics_changed``) differ from the checkpoint's.
    """
    resumes_path = save_path / RESUMES_FILE
    try:
        resumes = json.loads(resumes_path.read_text()) if resumes_path.exists() else []
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{resumes_path} is unreadable ({type(error).__name__}: {error})") from error
    try:
        reached = int((save_path / REACHED_FILE).read_text())
    except (OSError, ValueError):  # never written (a kill before step REACHED_EVERY), or torn by the kill
        reached = from_step
    resumes.append(
        {
            "at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "from_step": from_step,
            # Work lost to the stop and done again from the checkpoint, to REACHED_EVERY steps; no number changes
            "steps_run_again": max(0, reached - from_step),
            "exact": not versions_changed and not numerics_changed,
            "versions_changed": versions_changed,
            "numerics_changed": numerics_changed,
        }
    )
    _write_durably(resumes_path, json.dumps(resumes, indent=1).encode())
    return resumes


def resume(
    save_path: str | os.PathLike,
    algorithm_class: type[BaseAlgorithm],
    env: VecEnv,
    checkpoint_freq: int | None = None,
    callback: MaybeCallback = None,
    allow_version_change: bool = False,
    learn_kwargs: dict[str, Any] | None = None,
    pause_at: int | None = None,
    **load_kwargs: Any,
) -> BaseAlgorithm:
    """
    Continue the run of the latest checkpoint under ``save_path`` to its original budget, checkpointing as before:
    the same numbers as the run would have given uninterrupted (see :func:`load_checkpoint` for the arguments).

    :param checkpoint_freq: environment steps between the checkpoints written from here on (default: the run's)
    :param callback: the run's other callbacks, built as for the first ``learn``; those with
        ``restore_checkpoint_state`` continue from their checkpointed state, in order
    :param learn_kwargs: other arguments of ``learn`` (``log_interval``, ``tb_log_name``, ...)
    :param pause_at: pause again at this step (see :class:`ExactCheckpointCallback`); ``None``: run to the budget
    :return: the trained model
    :raise TrainingPaused: the run reached ``pause_at`` (its checkpoint there is written)
    """
    others = callback if isinstance(callback, list) else [] if callback is None else [callback]
    stateful = [other for other in others if hasattr(other, "restore_checkpoint_state")]
    model, checkpoints = load_checkpoint(save_path, algorithm_class, env, allow_version_change, stateful, **load_kwargs)
    if checkpoint_freq is not None:
        checkpoints.checkpoint_freq = checkpoint_freq
    checkpoints.pause_at = pause_at
    callbacks = [checkpoints, *others]
    remaining = model._total_timesteps - model.num_timesteps
    return model.learn(remaining, callback=callbacks, reset_num_timesteps=False, **(learn_kwargs or {}))
