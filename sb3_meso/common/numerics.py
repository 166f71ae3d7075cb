"""
The switches that change a run's numbers without being hyperparameters: whether the losses run compiled or eager,
whether their matrix products run in bf16, the device, and the instruction set the kernels were chosen for.

A checkpoint records them, and a resume compares them (``sb3_meso.checkpoint``); ``sb3-meso compare`` records them
in each run's ``run.json``, where the first three are settings of the run's cell and the instruction set is a
circumstance (``sb3_meso.experiments.store``).

The torch thread count is not among them: MeSO (eager and compiled) and SB3 SAC, 400 steps of Pendulum-v1 with
2x256 networks and batch 256, gave bit-identical parameters with 1 and with 2 threads (on a 2-vCPU AMD EPYC,
torch 2.13.0+cpu; ``docs/checkpoints.md``).
"""

import inspect
import warnings
from typing import Any

import torch as th

# Switches a resume must keep to be exact, and runs must share to pool in one cell
SWITCHES = ("compiled_update", "bf16_matmul", "device")
# Where the kernels run: a CPU's vector instruction set (MKL and inductor pick their kernels by it, so AVX2 and
# AVX-512 machines round differently) or a GPU's name. Runs of one experiment pool across machines; a resume onto
# another one continues the run, not exactly
INSTRUCTION_SET = "instruction_set"


def instruction_set(device: th.device) -> str:
    """The vector instruction set torch dispatches to on the CPU (``"AVX2"``, ``"AVX512"``, ...), or the GPU's name."""
    if device.type == "cuda":
        return th.cuda.get_device_name(device)
    return th.backends.cpu.get_cpu_capability()


def numerics(model: Any) -> dict[str, Any]:
    """
    The numeric switches a model's training runs under (:data:`SWITCHES` and :data:`INSTRUCTION_SET`).

    :param model: an SB3 algorithm (MeSO's classes say which update they run; every other one runs eagerly)
    :return: the switches, JSON-ready
    """
    return {
        "compiled_update": bool(getattr(model, "uses_compiled_update", False)),
        "bf16_matmul": bool(getattr(model, "uses_bf16_matmul", False)),
        "device": model.device.type,
        INSTRUCTION_SET: instruction_set(model.device),
    }


def requested_numerics(algorithm_class: type, hyperparams: dict[str, Any], device: str) -> dict[str, Any]:
    """
    The switches a model of ``algorithm_class`` built with ``hyperparams`` on ``device`` will run under, without
    building it (what ``sb3-meso compare`` expects a run to record; see :func:`numerics`).

    :param algorithm_class: the algorithm's class
    :param hyperparams: its constructor arguments as the zoo passes them (``compile_update``, ``bf16_matmul``)
    :param device: the device as given (``"auto"``, ``"cpu"``, ``"cuda"``)
    :return: the switches
    """
    from stable_baselines3.common.utils import get_device

    from sb3_meso.common.compilation import compile_requested

    resolved = get_device(device)
    # Only the MeSO classes that take compile_update compile (MeSOCrossQ always runs eagerly)
    compiles = "compile_update" in inspect.signature(algorithm_class).parameters
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an opt-in's warning belongs to the run that builds the model, not to this
        compiled = compiles and compile_requested(hyperparams.get("compile_update"), resolved)
    return {
        "compiled_update": bool(compiled),
        "bf16_matmul": bool(hyperparams.get("bf16_matmul", False)),
        "device": resolved.type,
        INSTRUCTION_SET: instruction_set(resolved),
    }
