"""
The partitioner of MeSO's compiled losses, in a module of its own: it imports the compiler's machinery, so
:mod:`sb3_meso.common.compilation` imports it only when a loss is compiled, and inductor's cache pickles the class
by its module path.
"""

from typing import Any

import torch as th
from functorch.compile import default_partition
from torch._inductor.custom_graph_pass import CustomPartitionerFn


class SaveForwardValues(CustomPartitionerFn):
    """
    AOTAutograd's default partitioner, as an inductor custom partitioner: the backward pass reads the values the
    forward pass computed.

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
