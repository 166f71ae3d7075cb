"""
Loading a MeSO model: which zips a MeSO class accepts, the message that names the right loader for any other, and
what an older zip needs to load with the objective it was trained with.
"""

import io
import json
import pathlib
import warnings
import zipfile
from typing import Any

# The public name of each MeSO class, by the parent algorithm it adds MeSO to (filled as the classes are defined)
MESO_CLASSES_BY_PARENT: dict[str, str] = {}

# The loaders of the zips a MeSO class is most likely handed by mistake, by the module of their policy
_LOADERS_BY_POLICY_MODULE = {
    "stable_baselines3.sac.policies": "stable_baselines3.SAC.load",
    "stable_baselines3.td3.policies": "stable_baselines3.TD3.load",
    "sb3_contrib.tqc.policies": "sb3_contrib.TQC.load",
    "sb3_contrib.crossq.policies": "sb3_contrib.CrossQ.load",
}

# Zips saved before MeSOTQC and MeSOCrossQ existed carry no parent: they are MeSO's, on SAC.
_PARENT_OF_OLD_ZIPS = "SAC"


def register_meso_class(cls: type, parent_name: str) -> None:
    """Record ``cls`` as MeSO on ``parent_name`` (the first class to claim a parent keeps it: subclasses do not)."""
    MESO_CLASSES_BY_PARENT.setdefault(parent_name, f"{cls.__module__.split('.')[0]}.{cls.__name__}")


def _read_data_entry(source: pathlib.Path | io.BufferedIOBase, name: str) -> dict[str, Any]:
    try:
        with zipfile.ZipFile(source) as archive:
            return json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, EOFError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(
            f"{name} is not a complete model zip ({type(error).__name__}: {error}): the file may be truncated or "
            "damaged, or not saved by Stable-Baselines3"
        ) from error


def saved_attributes(path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """A model zip's ``data`` entry as raw JSON (nothing is deserialised); a file object is rewound."""
    if isinstance(path, io.BufferedIOBase):
        position = path.tell()
        try:
            return _read_data_entry(path, "the file object")
        finally:
            path.seek(position)
    path = pathlib.Path(path)
    if not path.exists() and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    return _read_data_entry(path, str(path))


def load_kwargs(
    path: str | pathlib.Path | io.BufferedIOBase, class_name: str, parent_name: str, kwargs: dict[str, Any]
) -> dict[str, Any]:
    """
    The keyword arguments with which SB3's ``load`` restores the zip at ``path`` into the MeSO class ``class_name``
    (MeSO on ``parent_name``): ``kwargs``, plus ``forward_kl_gradient="pathwise"`` for a zip saved before that
    parameter existed (that is the reading it was trained with; a warning says so).

    :raise ValueError: the zip was saved by another algorithm, or by MeSO on another parent; the message names the
        loader to use
    """
    saved = saved_attributes(path)
    if "beta" not in saved:
        policy_module = (saved.get("policy_class") or {}).get("__module__", "unknown")
        loader = _LOADERS_BY_POLICY_MODULE.get(policy_module, "the class that saved it")
        raise ValueError(
            f"{path} was not saved by {class_name} (it has none of MeSO's parameters; its policy comes from "
            f"{policy_module}): load it with {loader}"
        )
    saved_parent = saved.get("meso_parent_algorithm", _PARENT_OF_OLD_ZIPS)
    if saved_parent != parent_name:
        loader = MESO_CLASSES_BY_PARENT.get(saved_parent, "the class that saved it")
        raise ValueError(
            f"{path} was saved by MeSO on {saved_parent}, not by {class_name} (MeSO on {parent_name}): load it "
            f"with {loader}.load"
        )
    if "forward_kl_gradient" not in kwargs and "forward_kl_gradient" not in saved:
        warnings.warn(
            "MeSO: this model was saved before `forward_kl_gradient` existed; it loads with the objective it was "
            "trained with, forward_kl_gradient='pathwise' (the default is now 'score', the paper's Eq. 16)",
            UserWarning,
            stacklevel=3,
        )
        return {**kwargs, "forward_kl_gradient": "pathwise"}
    return kwargs
