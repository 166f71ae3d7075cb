"""
How MeSO's losses go through ``torch.compile``.

Each loss (critic, actor) is compiled on its own, forward and backward together (AOTAutograd), as LeanRL does;
the optimizer steps and the random draws stay eager. ``docs/performance.md`` has the measurements behind the
settings below.
"""

from collections.abc import Callable
from typing import Any

import torch as th
from functorch.compile import default_partition
from torch._inductor.custom_graph_pass import CustomPartitionerFn


class SaveForwardValues(CustomPartitionerFn):
    """
    AOTAutograd's default partitioner: the backward pass reads the values the forward pass computed.

    Inductor's own (min-cut) partitioner saves the 1-byte ReLU masks of the frozen critic in the actor loss
    instead of its activations, and inductor's CPU kernels write 1-byte tensors slowly: a ``(2, 256, 256)`` mask
    took 1.9 ms compiled against 0.09 ms eager here (torch 2.13, AVX-512), which made the compiled step slower
    than the eager one.
    """

    def __call__(self, gm: th.fx.GraphModule, joint_inputs: Any, **kwargs: Any) -> tuple[th.fx.GraphModule, th.fx.GraphModule]:
        kwargs.pop("compiler", None)
        return default_partition(gm, joint_inputs, **kwargs)

    def uuid(self) -> str:
        return "sb3_meso.SaveForwardValues"


def compile_loss(loss: Callable[..., Any], device: th.device) -> Callable[..., Any]:
    """
    ``loss`` through ``torch.compile``: fixed shapes (the batch size does not change), and on CUDA the
    ``"reduce-overhead"`` mode (CUDA graphs), which removes the per-kernel launch cost there.
    """
    if device.type == "cuda":
        return th.compile(loss, dynamic=False, mode="reduce-overhead")
    return th.compile(loss, dynamic=False, options={"custom_partitioner_fn": SaveForwardValues()})
