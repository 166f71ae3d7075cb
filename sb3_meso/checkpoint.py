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
  ``MjData`` as its arrays, copied back into the env's own), and the ``VecEnv`` layers' (``VecNormalize``'s statistics);
- the action noise (``learn`` would reset it) and the logger's values not yet written.

A checkpoint is taken at the start of a rollout, after the previous rollout's gradient steps: the one moment at
which ``learn``'s loop can be entered again without skipping or repeating anything. Each is written to a staging
folder, every file fsynced, then renamed into place; only then is the previous checkpoint removed. Its
``manifest.json`` records every file's size and SHA-256, the package versions and what the run is (algorithm,
envs), and the manifest's own SHA-256 is recorded beside the checkpoints (``manifests.json``). :func:`resume`
verifies the checkpoint whole before it reads anything of it (the manifest against its recorded hash, the files the
format requires, the replay buffer's chain against its position, every file against its record), refuses one that
does not match, and refuses a folder with a symbolic link anywhere below it (:func:`refuse_links`).

**Loading runs no code from the folder.** The hashes detect damage and mix-ups, not forgery: whoever can write the
folder can re-hash it. So nothing of a checkpoint goes through Python's unpickler. The run's state (generators,
envs wrapper by wrapper, a MuJoCo env's ``MjData`` as its arrays, noise, logger, callbacks, and the model zip's
entries that SB3 would pickle: spaces, schedules, classes, ``_last_obs``) is JSON with an ``.npz`` of plain arrays
(:mod:`sb3_meso.state_format`), read with ``allow_pickle=False``; classes are named from fixed lists and rebuilt
without calling their constructor; the model zip keeps SB3's parameters and optimizer states, which SB3 reads with
``weights_only=True``. A state the format cannot store (a wrapper holding an object of another class) is refused
at the first checkpoint, naming it; a model entry it cannot store (a lambda schedule) is asked for at the resume, as
``custom_objects``; a node it never writes, or a pickled zip entry, is refused at the resume before anything is
resolved.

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
import random
import re
import shutil
import zipfile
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
from sb3_meso.common.persistence import saved_attributes
from sb3_meso.files import TEMPORARY_SUFFIX, links_below, sync_folder, write_file
from sb3_meso.state_format import MujocoState, StateFormatError, decode, encode

CHECKPOINT_FORMAT = 4
MANIFEST_FILE = "manifest.json"
MODEL_FILE = "model.zip"
# The run's state as JSON (sb3_meso.state_format), its arrays in an .npz read without pickle
STATE_FILE = "state.json"
ARRAYS_FILE = "arrays.npz"
# The files every checkpoint holds besides its manifest, fixed by the format: a manifest that lists others is refused
REQUIRED_FILES = (MODEL_FILE, STATE_FILE, ARRAYS_FILE)
CHUNKS_DIR = "replay_buffer"
# A replay-buffer chunk's name: the step of the checkpoint that wrote it, and no path
_CHUNK_NAME = re.compile(r"chunk_([0-9]{12})\.npz")
# Beside the checkpoints: the SHA-256 of each checkpoint's manifest, so that an edited manifest does not verify
MANIFESTS_FILE = "manifests.json"
# Beside the checkpoints: every resume of the run so far, and the last step the run is known to have reached
RESUMES_FILE = "resumes.json"
REACHED_FILE = "reached"
# Environment steps between two writes of REACHED_FILE: a resume counts the steps run again to this precision
REACHED_EVERY = 100
_PREFIX = "checkpoint_"
_STAGING_SUFFIX = ".staging"

# Layer attributes that are not state of the run: the inner layer (saved on its own), constants rebuilt by the
# constructor (a VecEnvWrapper's class_attributes, a mappingproxy), and resources. Spaces are
# restored through their generators only, so that the objects shared between layers (and with the model) stay shared.
_NOT_STATE = frozenset(
    {
        "env",
        "envs",
        "venv",
        "class_attributes",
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
    """
    An env layer's state: its attributes (the objects themselves, to be stored at once), refused where the format
    cannot store them without pickle (:mod:`sb3_meso.state_format`), naming the wrapper, so that a run is stopped at
    its first checkpoint rather than resumed inexactly later.
    """
    layer_name = type(layer).__qualname__
    attributes = {key: value for key, value in vars(layer).items() if key not in _NOT_STATE}
    spaces = {name: getattr(vars(layer)[name], "_np_random", None) for name in _SPACES if vars(layer).get(name) is not None}
    state = {"class": layer_name, "attributes": attributes, "space_generators": spaces}
    _encoded(state, {}, f"the state of {layer_name}")
    return state


def _set_layer_state(layer: Any, saved: dict[str, Any]) -> None:
    if type(layer).__qualname__ != saved["class"]:
        raise CheckpointError(f"the env to resume has a {type(layer).__qualname__} where the checkpoint has {saved['class']}")
    # A copy: the MuJoCo state is taken out of it
    attributes = dict(saved["attributes"])
    mj_state = attributes.pop("data", None)
    if isinstance(mj_state, MujocoState):
        # The simulator's state goes into the env's own MjData, which its model and renderer point to
        try:
            mj_state.copy_into(layer.data, layer.model)
        except StateFormatError as error:
            raise CheckpointError(f"the env to resume cannot take the checkpoint's simulator state: {error}") from error
    elif mj_state is not None:
        attributes["data"] = mj_state
    vars(layer).update(attributes)
    for name, generator in saved["space_generators"].items():
        vars(layer)[name]._np_random = generator


def envs_state(env: VecEnv) -> dict[str, Any]:
    """
    The state of a ``DummyVecEnv`` (and its VecEnv wrappers) and of each env in it, wrapper by wrapper: the live
    objects, to be stored (:func:`~sb3_meso.state_format.encode`) before the env moves on.
    """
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
    """
    Put ``env``, built as the saved one, into the state :func:`envs_state` saved, as :func:`load_checkpoint` read it
    back (:func:`~sb3_meso.state_format.decode`).
    """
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


# --- the state, stored without pickle ---------------------------------------------------------------------------

_WRITE_HINT = (
    "an exact checkpoint stores numbers, strings, arrays, lists, dicts, generators and the objects listed in "
    "sb3_meso.state_format, without pickle, so that a resume runs no code from the folder: keep the state of an env "
    "or wrapper of yours in those (a dict rather than an object of your own class)"
)
# A model zip's entry that SB3 would pickle, as an exact checkpoint writes it: the value is in STATE_FILE, or (code
# of the user's, such as a lambda schedule) it is not stored and the load is given it (``custom_objects``)
_IN_STATE = ":in_checkpoint_state:"
_GIVEN_AT_LOAD = ":given_at_load:"


def _encoded(value: Any, arrays: dict[str, np.ndarray], where: str) -> Any:
    """:func:`~sb3_meso.state_format.encode`, its refusal a :class:`CheckpointError` that says what to do."""
    try:
        return encode(value, arrays, where)
    except StateFormatError as error:
        raise CheckpointError(f"{error}; {_WRITE_HINT}") from error


def _model_zip(model: BaseAlgorithm) -> tuple[bytes, dict[str, Any]]:
    """
    SB3's ``save`` of ``model``, with each entry it pickles (cloudpickle: spaces, schedules, classes, ``_last_obs``)
    taken out of the zip: the entry says that it is in the checkpoint's state, which stores it without pickle, or,
    where the format cannot store it (a lambda or closure schedule, a class of the user's), that the load must be
    given it, as SB3's ``custom_objects``.

    :return: the zip, and the entries for the state, by name
    """
    saved = io.BytesIO()
    model.save(saved)
    objects = {}
    with zipfile.ZipFile(saved) as source:
        data = json.loads(source.read("data"))
        for key, item in data.items():
            if isinstance(item, dict) and ":serialized:" in item:
                try:
                    encode(model.__dict__[key], {}, f"the model's {key!r}")
                except StateFormatError as error:
                    data[key] = {_GIVEN_AT_LOAD: str(error)}
                else:
                    objects[key], data[key] = model.__dict__[key], {_IN_STATE: STATE_FILE}
        content = io.BytesIO()
        with zipfile.ZipFile(content, "w", compression=zipfile.ZIP_DEFLATED) as target:
            for info in source.infolist():
                target.writestr(info, json.dumps(data, indent=4) if info.filename == "data" else source.read(info))
    return content.getvalue(), objects


def _read_state(checkpoint: Path) -> dict[str, Any]:
    """
    The checkpoint's state (:data:`STATE_FILE` with its :data:`ARRAYS_FILE`), read without pickle: all of it is read,
    and refused if it holds what the format never writes, before any of it is used.
    """
    path = checkpoint / STATE_FILE
    try:
        node = json.loads(path.read_bytes())["state"]
        with np.load(checkpoint / ARRAYS_FILE, allow_pickle=False) as stored:
            arrays = {name: stored[name] for name in stored.files}
        return decode(node, arrays)
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as error:
        raise CheckpointError(
            f"{path} is not a state this format writes ({error}): nothing of it is used, and nothing it names was "
            "resolved or called"
        ) from error


def _model_objects(path: Path, stored: dict[str, Any], given: dict[str, Any]) -> dict[str, Any]:
    """
    The model zip's entries that SB3 would unpickle, from the checkpoint's state (``stored``) and the objects
    ``given``: passed to SB3's ``load`` as ``custom_objects``, so that it unpickles nothing.

    :param path: the model zip
    :param stored: the checkpoint state's ``model_objects``
    :param given: the caller's ``custom_objects`` (they replace the stored entries they name)
    :raise CheckpointError: the zip holds a pickled entry (this format never writes one), its entries and the state's
        disagree, or an entry the checkpoint could not store is not given
    """
    in_state, to_give = set(), {}
    for key, item in saved_attributes(path).items():
        if isinstance(item, dict) and ":serialized:" in item:
            raise CheckpointError(
                f"{path}'s entry {key!r:.60} is pickled (SB3's cloudpickle), which an exact checkpoint never holds: "
                "it is not read (loading it could run code)"
            )
        if isinstance(item, dict) and _IN_STATE in item:
            in_state.add(key)
        elif isinstance(item, dict) and _GIVEN_AT_LOAD in item:
            to_give[key] = item[_GIVEN_AT_LOAD]
    if in_state != set(stored):
        raise CheckpointError(
            f"{path} is damaged: its entries kept in the state ({sorted(in_state)}) are not the state's ({sorted(stored)})"
        )
    missing = {key: why for key, why in to_give.items() if key not in given}
    if missing:
        keys = ", ".join(f"{key!r}: ..." for key in missing)
        raise CheckpointError(
            f"{path} does not store {sorted(missing)} ({'; '.join(missing.values())}): give them as they were in the "
            f"run, custom_objects={{{keys}}} (SB3 keeps a learning-rate schedule twice, as 'learning_rate' and "
            "'lr_schedule')"
        )
    return {**stored, **given}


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


def refuse_links(save_path: str | os.PathLike) -> None:
    """
    Refuse a checkpoint folder with a symbolic link anywhere below it (a checkpoint, a file of one, ``reached``,
    ``replay_buffer``, a chunk): a resume would read through it, and the next checkpoint would write or delete through
    it, out of the folder. The link is named, never deleted. ``save_path`` itself may be a link (the caller chose it).

    :param save_path: the folder of a run's checkpoints (none found if it does not exist)
    :raise CheckpointError: naming the first link found
    """
    links = links_below(Path(save_path)) if Path(save_path).is_dir() else []
    if links:
        raise CheckpointError(_link_refusal(links[0]))


def _link_refusal(path: Path) -> str:
    return (
        f"{path} is a symbolic link (to {os.readlink(path)}): checkpoints are not read, written or deleted through "
        "links; replace it by a real file or folder"
    )


def _manifest_hashes(save_path: Path) -> dict[str, str]:
    """
    The SHA-256 of each checkpoint's manifest, by checkpoint name, as recorded beside the checkpoints.

    :raise CheckpointError: the record is missing or unreadable
    """
    path = save_path / MANIFESTS_FILE
    try:
        hashes = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{path} is missing or unreadable ({type(error).__name__}: {error})") from error
    if not isinstance(hashes, dict) or not all(isinstance(value, str) for value in hashes.values()):
        raise CheckpointError(f"{path} is not a record of manifest hashes ({{checkpoint name: SHA-256}})")
    return hashes


def _verified_manifest(checkpoint: Path) -> dict[str, Any]:
    """
    The checkpoint's manifest, verified whole before anything else of the checkpoint is read: its SHA-256 is the one
    recorded in :data:`MANIFESTS_FILE` beside the checkpoints (an edit must change both consistently), it lists
    exactly :data:`REQUIRED_FILES`, its replay-buffer chain is consistent (:func:`_chain_problems`), and every file
    it names, each chunk included, has its recorded size and SHA-256.
    """
    try:
        data = (checkpoint / MANIFEST_FILE).read_bytes()
    except OSError as error:
        raise CheckpointError(f"{checkpoint} has no readable manifest ({type(error).__name__}: {error})") from error
    try:
        manifest = json.loads(data)
    except ValueError:
        manifest = None
    if isinstance(manifest, dict) and manifest.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{checkpoint} has checkpoint format {manifest.get('format')}, not {CHECKPOINT_FORMAT}")
    if _manifest_hashes(checkpoint.parent).get(checkpoint.name) != hashlib.sha256(data).hexdigest():
        raise CheckpointError(
            f"{checkpoint} is damaged: its {MANIFEST_FILE} is not the one recorded in "
            f"{checkpoint.parent / MANIFESTS_FILE} (edited, or not written with this checkpoint)"
        )
    try:
        problems = _manifest_problems(manifest)
    except (ValueError, KeyError, TypeError, AttributeError) as error:
        problems = [f"its {MANIFEST_FILE} is malformed ({type(error).__name__}: {error})"]
    if problems:
        raise CheckpointError(f"{checkpoint} is damaged: {'; '.join(problems)}")
    files = {checkpoint / name: record for name, record in manifest["files"].items()}
    files |= {checkpoint.parent / CHUNKS_DIR / chunk["name"]: chunk for chunk in manifest["replay_buffer"]["chunks"]}
    for path, record in files.items():
        if not path.is_file() or _file_record(path) != {"bytes": record["bytes"], "sha256": record["sha256"]}:
            raise CheckpointError(f"{checkpoint} is damaged: {path.name} is missing or differs from its record")
    return manifest


def _manifest_problems(manifest: Any) -> list[str]:
    """Why ``manifest`` is not one this format writes: its files, its counters, its replay-buffer chain."""
    if not isinstance(manifest, dict):
        return [f"its {MANIFEST_FILE} is not a JSON object"]
    found = []
    listed = set(manifest["files"])
    if listed != set(REQUIRED_FILES):
        missing, other = sorted(set(REQUIRED_FILES) - listed), sorted(listed - set(REQUIRED_FILES))
        found.append(
            f"its {MANIFEST_FILE} lists the files {sorted(listed)}, not {list(REQUIRED_FILES)} "
            f"(missing: {missing}, not of the format: {other})"
        )
    for name, record in manifest["files"].items():
        if not (isinstance(record, dict) and type(record.get("bytes")) is int and isinstance(record.get("sha256"), str)):
            found.append(f"the record of {name!r:.60} is not a file record")
    step, n_envs = manifest["num_timesteps"], manifest["identity"]["n_envs"]
    if type(step) is not int or step < 0 or type(n_envs) is not int or n_envs < 1:
        return [*found, f"num_timesteps {step!r:.20} or n_envs {n_envs!r:.20} is not a count"]
    return found + _chain_problems(manifest["replay_buffer"], step, n_envs)


def _chain_problems(meta: dict[str, Any], step: int, n_envs: int) -> list[str]:
    """
    Why the replay buffer's chain of chunks does not add up to its recorded ``pos`` and ``full``. The chain is what
    :meth:`ExactCheckpointCallback._save_buffer_chunk` writes: a snapshot of the filled rows (all ``buffer_size`` of
    them when full, else the rows below ``pos``), then, at each later checkpoint, the rows added since the previous
    one (one per ``n_envs`` steps) and the row at ``pos``, each chunk named by its checkpoint's step, the last by this
    checkpoint's, each recording ``pos`` after it.

    :param meta: the manifest's ``replay_buffer``
    :param step: the checkpoint's step
    :param n_envs: the run's number of envs
    """
    chunks = meta["chunks"]
    if not chunks:
        # A model without a replay buffer (on-policy)
        return [] if set(meta) == {"chunks"} else ["a replay buffer's position is recorded without any chunk"]
    size, pos, full = meta["buffer_size"], None, False
    if type(size) is not int or size < 1:
        return [f"the replay buffer's size is {size!r:.20}"]
    steps = []
    for chunk in chunks:
        name = chunk["name"]
        match = _CHUNK_NAME.fullmatch(name) if isinstance(name, str) else None
        if match is None:
            return [f"a chunk is named {name!r:.60}, not chunk_<step>.npz in {CHUNKS_DIR}/"]
        steps.append(int(match.group(1)))
        rows, chunk_pos = chunk["rows"], chunk["pos"]
        if type(rows) is not int or type(chunk_pos) is not int or not 0 <= chunk_pos < size:
            return [f"chunk {name} records {rows!r:.20} rows and position {chunk_pos!r:.20}"]
        if pos is None:
            # The snapshot: every row when the buffer is full, else the rows below its position
            full = rows == size
            if rows > size or (not full and chunk_pos != rows):
                return [f"chunk {name} holds {rows} rows: no snapshot of a buffer of {size} at position {chunk_pos} does"]
        else:
            added = (steps[-1] - steps[-2]) // n_envs
            if steps[-1] <= steps[-2] or rows != added + 1:
                return [
                    f"chunk {name} holds {rows} rows, not the {added + 1} of the {steps[-1] - steps[-2]} steps since the "
                    f"chunk before it, {chunks[len(steps) - 2]['name']} (a row a step, and the row at the position): "
                    "a chunk left out?"
                ]
            full = full or pos + added >= size
            if chunk_pos != (pos + added) % size:
                return [f"chunk {name} records position {chunk_pos}, the chain before it gives {(pos + added) % size}"]
        pos = chunk_pos
    if steps[-1] != step:
        return [f"the last chunk ({chunks[-1]['name']}) is not the one of step {step}, which wrote it (a chunk left out?)"]
    if meta["pos"] != pos or meta["full"] is not full:
        return [
            f"the replay buffer is recorded at position {meta['pos']!r:.20} (full: {meta['full']!r:.10}), its chunks "
            f"add up to position {pos} (full: {full})"
        ]
    return []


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
        refuse_links(self.save_path)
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
            reached = self.save_path / REACHED_FILE
            try:
                # O_NOFOLLOW: a link planted there since the last check is refused, not written through
                descriptor = os.open(reached, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o666)
            except OSError as error:
                if reached.is_symlink():
                    raise CheckpointError(_link_refusal(reached)) from error
                raise
            with os.fdopen(descriptor, "w") as file:
                file.write(str(self.num_timesteps))
        return True

    def _on_training_end(self) -> None:
        # The finished run, so that it can be continued past its budget. Only when the budget was reached: the zoo
        # also calls on_training_end after an interruption, in the middle of a rollout, where no checkpoint is exact.
        if self.num_timesteps >= self.model._total_timesteps and self.num_timesteps != self._saved_timesteps:
            self.save()

    def save(self) -> Path:
        """
        Write a checkpoint of the run now (at a rollout start), then remove the previous one.

        :raise CheckpointError: the checkpoint could not be written (a full disk, say), or a link below the folder
            (:func:`refuse_links`) stops it; the previous one is intact
        """
        refuse_links(self.save_path)
        chain = (list(self._chunks), self._saved_pos)
        try:
            return self._save()
        except OSError as error:
            self._chunks, self._saved_pos = chain
            # The failed write's staging folder (its files' temporary names are removed by write_file)
            for leftover in self.save_path.glob(f"*{_STAGING_SUFFIX}"):
                with contextlib.suppress(OSError):
                    shutil.rmtree(leftover)
            previous = checkpoint_dirs(self.save_path)
            kept = f"the previous checkpoint ({previous[-1]}) is intact" if previous else "there is no earlier checkpoint"
            raise CheckpointError(
                f"could not write the checkpoint at step {self.num_timesteps} into {self.save_path} "
                f"({type(error).__name__}: {error}); {kept}"
            ) from error

    def _save(self) -> Path:
        model = self.model
        # The state first: what the format cannot store stops the checkpoint before anything of it is written
        model_zip, model_objects = _model_zip(model)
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
            "model_objects": model_objects,
        }
        arrays: dict[str, np.ndarray] = {}
        state_data = json.dumps({"state": _encoded(state, arrays, "the checkpoint's state")}).encode()
        arrays_data = io.BytesIO()
        np.savez(arrays_data, **arrays)
        self.save_path.mkdir(parents=True, exist_ok=True)
        chunks_dir = self.save_path / CHUNKS_DIR
        chunks_dir.mkdir(exist_ok=True)
        # What a kill left: a staging folder, a temporary file of write_file (a chunk's goes with the unneeded chunks)
        for leftover in [*self.save_path.glob(f"*{_STAGING_SUFFIX}"), *self.save_path.glob(f".*{TEMPORARY_SUFFIX}")]:
            shutil.rmtree(leftover) if leftover.is_dir() else leftover.unlink()

        buffer_meta = None
        buffer = getattr(model, "replay_buffer", None)
        if buffer is not None:
            buffer_meta = self._save_buffer_chunk(buffer, chunks_dir)

        final = self.save_path / f"{_PREFIX}{model.num_timesteps}"
        staging = final.with_name(final.name + _STAGING_SUFFIX)
        staging.mkdir()
        write_file(staging / MODEL_FILE, model_zip)
        write_file(staging / STATE_FILE, state_data)
        write_file(staging / ARRAYS_FILE, arrays_data.getvalue())
        manifest = {
            "format": CHECKPOINT_FORMAT,
            "num_timesteps": model.num_timesteps,
            "total_timesteps": model._total_timesteps,
            "checkpoint_freq": self.checkpoint_freq,
            "identity": _identity(model),
            "files": {name: _file_record(staging / name) for name in REQUIRED_FILES},
            "replay_buffer": buffer_meta or {"chunks": []},
        }
        manifest_data = json.dumps(manifest, indent=1).encode()
        write_file(staging / MANIFEST_FILE, manifest_data)
        sync_folder(staging)
        # The manifest's hash is recorded before the checkpoint is in place, beside the previous one's: whenever a
        # kill comes, the latest complete checkpoint's is there
        try:
            hashes = _manifest_hashes(self.save_path)
        except CheckpointError:  # none yet, or a damaged record, whose checkpoint this one replaces
            hashes = {}
        manifest_hash = hashlib.sha256(manifest_data).hexdigest()
        self._write_manifest_hashes({**hashes, final.name: manifest_hash})
        os.replace(staging, final)
        sync_folder(self.save_path)
        # Only now that the new checkpoint is complete: the previous ones, and the chunks no checkpoint needs
        for old in checkpoint_dirs(self.save_path):
            if old != final:
                shutil.rmtree(old)
        self._write_manifest_hashes({final.name: manifest_hash})
        needed = {chunk["name"] for chunk in self._chunks}
        for chunk_file in chunks_dir.iterdir():
            if chunk_file.name not in needed:
                chunk_file.unlink()
        self._saved_timesteps = model.num_timesteps
        if self.verbose:
            print(f"checkpoint at step {model.num_timesteps}: {final}")
        return final

    def _write_manifest_hashes(self, hashes: dict[str, str]) -> None:
        write_file(self.save_path / MANIFESTS_FILE, json.dumps(hashes, indent=1).encode())
        sync_folder(self.save_path)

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
        write_file(path, _buffer_chunk(buffer, rows))
        self._chunks.append({"name": path.name, "rows": len(rows), "pos": buffer.pos, **_file_record(path)})
        self._saved_pos = buffer.pos
        return {"chunks": list(self._chunks), "pos": buffer.pos, "full": buffer.full, "buffer_size": size}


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
    :param load_kwargs: passed to ``algorithm_class.load``; a ``custom_objects`` there replaces the model zip's
        entries it names (they are not read), and the checkpoint's own objects fill the others
    :return: the model, and the checkpoint callback to pass to ``learn`` (it continues the same checkpoint chain, at
        the run's ``checkpoint_freq`` unless it is set anew)
    :raise CheckpointError: no usable checkpoint, one of another run or version, or one that holds what the format
        never writes (a pickle, a class outside :mod:`sb3_meso.state_format`'s lists): it is refused before anything
        of it is resolved or called
    """
    refuse_links(save_path)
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
    # The whole state is read before any of it is used, the model zip's objects with it, so that SB3's load, given
    # them as custom_objects, unpickles nothing (its .pth files it reads with weights_only=True)
    state = _read_state(checkpoint)
    custom_objects = load_kwargs.get("custom_objects") or {}
    load_kwargs["custom_objects"] = _model_objects(checkpoint / MODEL_FILE, state["model_objects"], custom_objects)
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
    buffer_meta = manifest["replay_buffer"]
    buffer = getattr(model, "replay_buffer", None)
    if (buffer.buffer_size if buffer is not None else None) != buffer_meta.get("buffer_size"):
        raise CheckpointError(
            f"{checkpoint} is damaged: it records a replay buffer of {buffer_meta.get('buffer_size')} rows, its model "
            f"has {'none' if buffer is None else buffer.buffer_size}"
        )
    if len(callbacks_with_state) != len(state["callbacks"]):
        raise CheckpointError(
            f"{checkpoint} holds the state of {len(state['callbacks'])} callback(s), {len(callbacks_with_state)} given"
        )
    for stateful, callback_state in zip(callbacks_with_state, state["callbacks"], strict=True):
        stateful.restore_checkpoint_state(callback_state)
    callback = ExactCheckpointCallback(save_path, manifest["checkpoint_freq"], callbacks_with_state)
    if buffer is not None:
        _check_buffer(buffer)
        for chunk in buffer_meta["chunks"]:
            _apply_buffer_chunk(buffer, Path(save_path) / CHUNKS_DIR / chunk["name"])
        buffer.pos, buffer.full = buffer_meta["pos"], buffer_meta["full"]
        callback._chunks = list(buffer_meta["chunks"])
        callback._saved_pos = buffer.pos
    callback._saved_timesteps = manifest["num_timesteps"]
    given = sorted(custom_objects)
    callback.resumes = _record_resume(Path(save_path), manifest["num_timesteps"], changed, {**switched, **moved}, given)
    callback._pending_restore = {"logger": state["logger"], "action_noise": state["action_noise"]}
    if state["rng_before_draw"] is not None:
        callback._pending_draw = (state["rng_before_draw"], state["rng"])
    set_envs_state(model.get_env(), state["envs"])
    # Last: nothing after this may draw a random number before learn() continues
    _set_rng_states(state["rng"])
    return model, callback


def _record_resume(
    save_path: Path,
    from_step: int,
    versions_changed: dict[str, Any],
    numerics_changed: dict[str, Any],
    objects_given: list[str],
) -> list[dict[str, Any]]:
    """
    Add this resume to the run's ``resumes.json`` and return them all. It is exact when neither the versions nor the
    numeric switches or instruction set (``numerics_changed``) differ from the checkpoint's; the model entries the
    caller gave (``custom_objects``, ``objects_given``) are listed, being exact only if they are the run's.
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
            "objects_given": objects_given,
        }
    )
    write_file(resumes_path, json.dumps(resumes, indent=1).encode())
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
