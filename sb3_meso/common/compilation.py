"""
How MeSO's losses go through ``torch.compile``, and the bf16 matrix products.

Each loss (critic, actor) is compiled on its own, forward and backward together (AOTAutograd), as LeanRL does;
the optimizer steps and the random draws stay eager. ``docs/performance.md`` has the measurements behind the
settings below. The compiler's modules are imported only when a loss is compiled, so that ``import sb3_meso``
(and every run with ``compile_update=False``) does not pay for them.
"""

import contextlib
import os
import types
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import torch as th

# Set to 0 to make ``compile_update=None`` (the default) mean eager in every process, e.g. a test suite's workers.
COMPILE_UPDATE_ENV = "SB3_MESO_COMPILE_UPDATE"

# The device types on which the compiled step has run in the test suite and in a committed benchmark. Elsewhere
# (CUDA until ``benchmarks/gpu_check.sh`` has run on a GPU and its results are committed) the default is the eager
# step, and ``compile_update=True`` warns that it is unmeasured.
COMPILED_STEP_RAN_ON = ("cpu",)


def compile_requested(compile_update: bool | None, device: th.device) -> bool:
    """
    What ``compile_update`` asks for on ``device``: ``None`` means compiled where the compiled step has run
    (:data:`COMPILED_STEP_RAN_ON`) unless ``SB3_MESO_COMPILE_UPDATE=0``, eager elsewhere.
    """
    if compile_update is None:
        return device.type in COMPILED_STEP_RAN_ON and os.environ.get(COMPILE_UPDATE_ENV, "1") != "0"
    if compile_update and device.type not in COMPILED_STEP_RAN_ON:
        cuda_graphs = " with CUDA graphs (mode 'reduce-overhead')" if device.type == "cuda" else ""
        warnings.warn(
            f"MeSO: compile_update=True on {device.type} is unmeasured: the compiled step{cuda_graphs} has not run in "
            "this project's tests on that device; benchmarks/gpu_check.sh checks it against the eager step",
            UserWarning,
            stacklevel=4,
        )
    return compile_update


def compile_loss(loss: Callable[..., Any], device: th.device) -> Callable[..., Any]:
    """
    ``loss`` through ``torch.compile``: fixed shapes (the batch size does not change), and on CUDA the
    ``"reduce-overhead"`` mode (CUDA graphs), which removes the per-kernel launch cost there.

    The first ``torch.compile`` of a process turns off ``torch.distributions``' argument checks for the whole
    process (dynamo's ``TorchPatcher``); they are restored here, so that compiling MeSO's losses changes nothing
    else that runs in the process (SB3's rollouts check their distributions' arguments as before).
    """
    validate_args = th.distributions.Distribution._validate_args
    loss = _own_code(loss)
    try:
        if device.type == "cuda":
            return th.compile(loss, dynamic=False, mode="reduce-overhead")
        from sb3_meso.common.partitioner import SaveForwardValues

        return th.compile(loss, dynamic=False, options={"custom_partitioner_fn": SaveForwardValues()})
    finally:
        th.distributions.Distribution.set_default_validate_args(validate_args)


def _own_code(loss: Callable[..., Any]) -> Callable[..., Any]:
    """
    The bound method ``loss`` on a copy of its function's code object, the same code.

    Dynamo keeps one cache of compiled graphs per code object, with a limit of 8 (``recompile_limit``), and every
    MeSO model's loss method shares one code object: each model's ``torch.compile`` (a backend of its own) took one
    entry, so the ninth model of a process ran its losses eagerly although compiled was asked for. A copy per model
    gives each model its own cache.
    """
    function = loss.__func__  # type: ignore[attr-defined]
    copy = types.FunctionType(
        function.__code__.replace(), function.__globals__, function.__name__, function.__defaults__, function.__closure__
    )
    copy.__kwdefaults__ = function.__kwdefaults__
    copy.__qualname__ = function.__qualname__
    return types.MethodType(copy, loss.__self__)  # type: ignore[attr-defined]


def check_bf16_matmul(device: th.device) -> None:
    """Raise ``ValueError`` where ``bf16_matmul=True`` cannot run: off the CPU, or on a CPU without bf16 instructions."""
    if device.type != "cpu":
        raise ValueError(f"`bf16_matmul` runs on the CPU (oneDNN), not on {device}")
    if not th.ops.mkldnn._is_mkldnn_bf16_supported():
        raise ValueError("`bf16_matmul`: this CPU has no bf16 matrix instructions (AMX or AVX-512-BF16)")


@contextlib.contextmanager
def bf16_float32_matmuls() -> Iterator[None]:
    """float32 matrix products computed by oneDNN in bf16 (fp32 inputs, outputs and accumulation), then restored."""
    matmul = th.backends.mkldnn.matmul  # type: ignore[attr-defined]
    previous = matmul.fp32_precision
    matmul.fp32_precision = "bf16"
    try:
        yield
    finally:
        matmul.fp32_precision = previous


def matmul_precision(bf16_matmul: bool) -> contextlib.AbstractContextManager[None]:
    """The context a gradient step's losses run in: bf16 products where ``bf16_matmul``, else unchanged."""
    return bf16_float32_matmuls() if bf16_matmul else contextlib.nullcontext()
