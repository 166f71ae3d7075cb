"""Checkpoints edited as someone who can write their folder would: every hash made to match again."""

import base64
import hashlib
import io
import json
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np

from sb3_meso.checkpoint import ARRAYS_FILE, MANIFEST_FILE, MANIFESTS_FILE, MODEL_FILE, STATE_FILE, checkpoint_dirs


class Payload:
    """Unpickled, it runs a shell command that creates the file ``marker`` (through ``os.system``: posix.system)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch '{self.marker}'",)


def payload_node(marker: Path, name: str = "posix:system") -> dict:
    """
    A node of the state's JSON that, were the class it names resolved and called (as a named tuple's is, with its
    fields), would create the file ``marker`` through ``os.system``.
    """
    return {"named_tuple": name, "fields": {"tuple": [f"touch '{marker}'"]}}


def entry(node: dict, key: str) -> list:
    """The ``[key, value]`` pair of a dict node of the state's JSON (its value can be replaced in place)."""
    return next(pair for pair in node["dict"] if pair[0] == key)


def edit_manifest(save_path: Path, edit, rehash: bool) -> None:
    """Edit the latest checkpoint's manifest as a person would; ``rehash``: and its recorded hash to match."""
    manifest_path = checkpoint_dirs(save_path)[-1] / MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text())
    edit(manifest, save_path)
    manifest_path.write_text(json.dumps(manifest, indent=1))
    if rehash:
        record = save_path / MANIFESTS_FILE
        digest = hashlib.sha256(manifest_path.read_bytes()).hexdigest()
        record.write_text(json.dumps({manifest_path.parent.name: digest}))


def replace_file(save_path: Path, name: str, data: bytes) -> None:
    """Replace a file of the latest checkpoint, with its record in the manifest and the manifest's hash to match."""
    (checkpoint_dirs(save_path)[-1] / name).write_bytes(data)

    def record(manifest, _):
        manifest["files"][name] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}

    edit_manifest(save_path, record, rehash=True)


def plant_in_state(save_path: Path, plant) -> None:
    """``plant(node)`` edits the JSON of the latest checkpoint's state (its top node), rehashed to match."""
    state_path = checkpoint_dirs(save_path)[-1] / STATE_FILE
    state = json.loads(state_path.read_text())
    plant(state["state"])
    replace_file(save_path, STATE_FILE, json.dumps(state).encode())


def plant_in_arrays(save_path: Path, value) -> None:
    """Replace the first array of the latest checkpoint's arrays file by an object array holding ``value``."""
    arrays_path = checkpoint_dirs(save_path)[-1] / ARRAYS_FILE
    with np.load(arrays_path) as stored:
        arrays = {name: stored[name] for name in stored.files}
    arrays["a0"] = np.array([value], dtype=object)
    content = io.BytesIO()
    np.savez(content, **arrays)
    replace_file(save_path, ARRAYS_FILE, content.getvalue())


def plant_in_model_zip(save_path: Path, key: str, value) -> None:
    """Put ``value``, pickled as SB3 serializes an attribute, at ``key`` of the model zip's ``data``, rehashed."""
    zip_path = checkpoint_dirs(save_path)[-1] / MODEL_FILE
    content = io.BytesIO()
    with zipfile.ZipFile(zip_path) as original, zipfile.ZipFile(content, "w") as edited:
        for entry in original.infolist():
            data = original.read(entry)
            if entry.filename == "data":
                attributes = json.loads(data)
                attributes[key] = {
                    ":type:": "<class 'object'>",
                    ":serialized:": base64.b64encode(pickle.dumps(value)).decode(),
                }
                data = json.dumps(attributes).encode()
            edited.writestr(entry, data)
    replace_file(save_path, MODEL_FILE, content.getvalue())
