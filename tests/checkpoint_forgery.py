"""Checkpoints edited as someone who can write their folder would: every hash made to match again."""

import base64
import hashlib
import io
import json
import os
import pickle
import zipfile
from pathlib import Path

from sb3_meso.checkpoint import MANIFEST_FILE, MANIFESTS_FILE, MODEL_FILE, checkpoint_dirs


class Payload:
    """Unpickled, it runs a shell command that creates the file ``marker`` (through ``os.system``: posix.system)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch '{self.marker}'",)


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
    """``plant(state)`` edits the latest checkpoint's state.pkl (unpickled here, by the test), rehashed to match."""
    state_path = checkpoint_dirs(save_path)[-1] / "state.pkl"
    state = pickle.loads(state_path.read_bytes())
    plant(state)
    replace_file(save_path, "state.pkl", pickle.dumps(state))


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
