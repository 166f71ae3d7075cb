"""
RL Zoo integration: register MeSO as ``--algo meso`` (and ``meso_tqc``, ``meso_crossq``) in
`rl_zoo3 <https://github.com/DLR-RM/rl-baselines3-zoo>`_.

:func:`register_meso_in_zoo` adds the three to every table the zoo looks algorithms up in
(``rl_zoo3.utils.ALGOS``, shared by ``train``, ``enjoy``, ``exp_manager``, ``record_video``...,
and the hyperparameter sampler/converter tables of ``rl_zoo3.hyperparams_opt``), and registers the
PyBullet tasks of the paper when ``pybullet-envs-gymnasium`` (the extra ``sb3-meso[pybullet]``: ``pip install
'.[pybullet]'`` in a clone) is installed.
``python -m sb3_meso.train`` / ``python -m sb3_meso.enjoy`` call it, then run the zoo's own scripts.
"""

import ast
import contextlib
import importlib
import sys
from collections import OrderedDict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import optuna
import yaml

from sb3_meso.meso import MeSO
from sb3_meso.meso_crossq import MeSOCrossQ
from sb3_meso.meso_tqc import MeSOTQC

ALGO_NAME = "meso"
# The zoo names of MeSO's classes; each has its hyperparameter file ``hyperparams/<name>.yml``.
MESO_ALGOS: dict[str, type] = {ALGO_NAME: MeSO, "meso_tqc": MeSOTQC, "meso_crossq": MeSOCrossQ}
PYBULLET_EXTRA = "sb3-meso[pybullet]"
# The two Roboschool Flagrun tasks of the paper, provided today by pybullet-envs-gymnasium (Table I).
PYBULLET_ENV_IDS = ("HumanoidFlagrunBulletEnv-v0", "HumanoidFlagrunHarderBulletEnv-v0")
# Modules of rl_zoo3 that look algorithms up in an ``ALGOS`` table, imported at registration. The other zoo scripts
# (``enjoy``, ``record_video``, ...) import the same dict from ``rl_zoo3.utils`` (``enjoy`` needs ``requests``,
# so it is only imported by ``sb3_meso.enjoy``).
_ZOO_ALGOS_MODULES = ("rl_zoo3.utils", "rl_zoo3", "rl_zoo3.exp_manager", "rl_zoo3.train")


def meso_hyperparams_path(algo: str = ALGO_NAME) -> Path:
    """
    Path of the shipped zoo hyperparameter file of one of MeSO's classes (``meso.yml``, ``meso_tqc.yml``, ...).

    Wheels ship them as package data (``sb3_meso/hyperparams/``); a source checkout keeps them in the repository's
    ``hyperparams/`` folder (the same two places ``rl_zoo3`` looks for its own files).

    :param algo: ``"meso"``, ``"meso_tqc"`` or ``"meso_crossq"``
    :return: path of ``<algo>.yml``
    """
    if algo not in MESO_ALGOS:
        raise ValueError(f"{algo!r} is not one of MeSO's algorithms {sorted(MESO_ALGOS)}")
    package_dir = Path(__file__).resolve().parent
    packaged = package_dir / "hyperparams" / f"{algo}.yml"
    if packaged.is_file():
        return packaged
    return package_dir.parent / "hyperparams" / f"{algo}.yml"


def default_conf_file(algo: str) -> str | None:
    """
    Hyperparameter file to use for ``algo`` when the user passes no ``--conf-file``.

    :param algo: the zoo's ``--algo`` value
    :return: the path of the shipped ``<algo>.yml`` for MeSO's algorithms,
        ``None`` for every other algorithm (the zoo then uses its own ``hyperparams/<algo>.yml``)
    """
    return str(meso_hyperparams_path(algo)) if algo in MESO_ALGOS else None


def _add_meso_params(trial: optuna.Trial, hyperparams: dict[str, Any]) -> dict[str, Any]:
    """MeSO's own parameters, sampled on top of a parent algorithm's sampled ``hyperparams``."""
    hyperparams["beta"] = trial.suggest_float("beta", 0.0, 1.0)
    hyperparams["alpha_prime_weight"] = trial.suggest_categorical("alpha_prime_weight", [0.0, 0.5, 1.0, 3.0, 7.0, 10.0])
    hyperparams["n_ratio_samples"] = trial.suggest_categorical("n_ratio_samples", [2, 4, 8])
    hyperparams["forward_kl_gradient"] = trial.suggest_categorical("forward_kl_gradient", ["score", "pathwise"])
    return hyperparams


def sample_meso_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sampler for MeSO hyperparameters: the zoo's SAC sampler, plus MeSO's own parameters.

    :param trial: the Optuna trial
    :param n_actions: dimension of the action space
    :param n_envs: number of parallel environments
    :param additional_args: extra information passed by the zoo (HER replay buffer, ...)
    :return: keyword arguments for ``MeSO``
    """
    from rl_zoo3.hyperparams_opt import sample_sac_params

    return _add_meso_params(trial, sample_sac_params(trial, n_actions, n_envs, additional_args))


def sample_meso_tqc_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sampler for MeSOTQC hyperparameters: the zoo's TQC sampler, plus MeSO's own parameters (the zoo has no
    CrossQ sampler, so ``meso_crossq`` has none either).

    :param trial: the Optuna trial
    :param n_actions: dimension of the action space
    :param n_envs: number of parallel environments
    :param additional_args: extra information passed by the zoo (HER replay buffer, ...)
    :return: keyword arguments for ``MeSOTQC``
    """
    from rl_zoo3.hyperparams_opt import sample_tqc_params

    return _add_meso_params(trial, sample_tqc_params(trial, n_actions, n_envs, additional_args))


def _missing_pybullet(**kwargs: Any) -> gym.Env:
    """Entry point registered for the Flagrun ids when ``pybullet-envs-gymnasium`` is not installed."""
    raise ImportError(
        "This environment comes from the `pybullet-envs-gymnasium` package, which is not installed: install it with "
        f"`pip install pybullet-envs-gymnasium` (or, in a clone of sb3-meso, the extra {PYBULLET_EXTRA}: "
        "`pip install '.[pybullet]'`)."
    )


def register_pybullet_envs() -> bool:
    """
    Register the PyBullet environments (``HumanoidFlagrunBulletEnv-v0``, ...) in Gymnasium's registry.

    When ``pybullet-envs-gymnasium`` is not installed, the paper's Flagrun ids are registered with an entry point
    that raises an ``ImportError`` naming the extra to install, so ``gym.make`` and the zoo fail with a clear message.

    :return: whether ``pybullet-envs-gymnasium`` is installed
    """
    try:
        import pybullet_envs_gymnasium  # noqa: F401
    except ImportError:
        for env_id in PYBULLET_ENV_IDS:
            if env_id not in gym.registry:
                gym.register(id=env_id, entry_point=_missing_pybullet)
        return False
    return True


def register_meso_in_zoo() -> None:
    """
    Register MeSO's algorithms (``meso``, ``meso_tqc``, ``meso_crossq``) in rl_zoo3 (algorithm table, hyperparameter
    samplers and converters), and the PyBullet envs.

    Idempotent: calling it again changes nothing.
    """
    from rl_zoo3 import hyperparams_opt

    for module_name in _ZOO_ALGOS_MODULES:
        importlib.import_module(module_name)
    # The zoo modules share one ``ALGOS`` dict (imported from ``rl_zoo3.utils``): still, fill each module's table,
    # including zoo scripts imported before this call (record_video, push_to_hub, ...).
    for module_name, module in list(sys.modules.items()):
        if module_name == "rl_zoo3" or module_name.startswith("rl_zoo3."):
            algos = getattr(module, "ALGOS", None)
            if isinstance(algos, dict):
                algos.update(MESO_ALGOS)
    hyperparams_opt.HYPERPARAMS_SAMPLER[ALGO_NAME] = sample_meso_params
    hyperparams_opt.HYPERPARAMS_SAMPLER["meso_tqc"] = sample_meso_tqc_params
    for algo in MESO_ALGOS:
        hyperparams_opt.HYPERPARAMS_CONVERTER[algo] = hyperparams_opt.convert_offpolicy_params
    register_pybullet_envs()


def _is_literal_kwargs(text: str) -> bool:
    """Whether ``text`` is a dict of literals, ``{...}`` or ``dict(key=literal, ...)``: safe for the zoo to ``eval``."""
    try:
        expression = ast.parse(text, mode="eval").body
        if isinstance(expression, ast.Dict):
            ast.literal_eval(expression)
            return True
        if isinstance(expression, ast.Call) and isinstance(expression.func, ast.Name) and expression.func.id == "dict":
            for keyword in expression.keywords:
                if keyword.arg is None:
                    return False
                ast.literal_eval(keyword.value)
            return not expression.args
    except (SyntaxError, ValueError, TypeError):
        pass
    return False


class ZooFilesLoader(yaml.SafeLoader):
    """
    A YAML loader for the files the zoo writes into a log folder (``config.yml``, ``args.yml``): plain YAML plus the
    two Python tags that ``yaml.dump`` gives those files, an ``OrderedDict`` and a tuple. Any other Python tag (which
    ``yaml.UnsafeLoader``, the zoo's own choice, would execute) is refused with ``yaml.constructor.ConstructorError``,
    and so is a ``normalize`` string that is not a dict of literals (the zoo's ``enjoy`` passes it to ``eval``).
    """

    def construct_document(self, node: yaml.Node) -> Any:
        document = super().construct_document(node)
        normalize = document.get("normalize") if isinstance(document, dict) else None
        if isinstance(normalize, str) and not _is_literal_kwargs(normalize):
            raise yaml.constructor.ConstructorError(
                None, None, f"`normalize: {normalize!r}` is not a dict of literals, which the zoo would eval", node.start_mark
            )
        return document


def _construct_ordered_dict(loader: yaml.SafeLoader, node: yaml.Node) -> OrderedDict:
    # ``yaml.dump(OrderedDict(...))`` writes ``!!python/object/apply:collections.OrderedDict`` with one argument,
    # the list of (key, value) pairs
    if not isinstance(node, yaml.SequenceNode) or len(node.value) != 1:
        raise yaml.constructor.ConstructorError(None, None, "an OrderedDict must hold one list of pairs", node.start_mark)
    pairs = loader.construct_sequence(node.value[0], deep=True)
    return OrderedDict((key, value) for key, value in pairs)


def _construct_tuple(loader: yaml.SafeLoader, node: yaml.Node) -> tuple:
    assert isinstance(node, yaml.SequenceNode)
    return tuple(loader.construct_sequence(node, deep=True))


ZooFilesLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", _construct_ordered_dict)
ZooFilesLoader.add_constructor("tag:yaml.org,2002:python/tuple", _construct_tuple)


@contextlib.contextmanager
def zoo_files_loaded_safely() -> Iterator[None]:
    """
    While it lasts, the zoo's ``yaml.load(..., Loader=yaml.UnsafeLoader)`` calls (``enjoy``, ``record_video``,
    ``get_saved_hyperparams``) read with :class:`ZooFilesLoader`: a log folder from elsewhere cannot run code here.
    ``yaml.UnsafeLoader`` is restored afterwards.
    """
    unsafe_loader = yaml.UnsafeLoader
    yaml.UnsafeLoader = ZooFilesLoader  # type: ignore[misc]
    try:
        yield
    finally:
        yaml.UnsafeLoader = unsafe_loader  # type: ignore[misc]


def run_zoo_command(command: Callable[[], None], prog: str, argv: list[str]) -> None:
    """
    Run a zoo command that parses ``sys.argv`` (``rl_zoo3.train.train``, ``rl_zoo3.enjoy.enjoy``) on ``argv``, with
    the zoo's files read by :class:`ZooFilesLoader`.

    :param command: the zoo's function
    :param prog: program name shown in its messages
    :param argv: command line arguments, without the program name
    """
    saved_argv = sys.argv
    sys.argv = [prog, *argv]
    try:
        with zoo_files_loaded_safely():
            command()
    finally:
        sys.argv = saved_argv
