"""How an FPN head merges its per-scale outputs into one map (PAPER.md "Network", decision).

* ``max``: element-wise maximum over the scales.
* ``softmax``: per element, weights = softmax over the scales of the values themselves, and the
  output is ``sum_s(weights_s * values_s)``: a smooth maximum that lets every scale contribute
  (and receive gradient), which the paper found much better for small objects.

Both keep a constant map unchanged (all scales equal -> that value), so the classification head's
prior bias survives the merge. A plugin can add an op to ``MERGE_OPS`` or pass a callable.
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ragno.errors import ConfigError

MergeFn = Callable[[Tensor], Tensor]


def merge_max(stack: Tensor) -> Tensor:
    """Element-wise max over scales: Tensor[S, B, C, H, W] -> Tensor[B, C, H, W]."""
    return stack.amax(dim=0)


def merge_softmax(stack: Tensor) -> Tensor:
    """Softmax-weighted sum over scales: Tensor[S, B, C, H, W] -> Tensor[B, C, H, W].

    ``out = sum_s softmax_s(stack)[s] * stack[s]``, computed in float32 for reduced-precision inputs.
    """
    weights = F.softmax(stack, dim=0, dtype=torch.float32)
    return (weights * stack).sum(dim=0).to(stack.dtype)


#: Merge ops by config name.
MERGE_OPS: dict[str, MergeFn] = {"max": merge_max, "softmax": merge_softmax}


class Merge(nn.Module):
    """Merge same-sized maps of several scales into one.

    Args:
        op: a name in ``MERGE_OPS`` ("max", "softmax") or a callable
            Tensor[S, B, C, H, W] -> Tensor[B, C, H, W].
    """

    def __init__(self, op: str | MergeFn = "softmax") -> None:
        super().__init__()
        if isinstance(op, str):
            if op not in MERGE_OPS:
                raise ConfigError(f"merge option must be one of {sorted(MERGE_OPS)}, got {op!r}")
            self.name, self.fn = op, MERGE_OPS[op]
        elif callable(op):
            self.name, self.fn = getattr(op, "__name__", repr(op)), op
        else:
            raise ConfigError(f"merge option must be a name in {sorted(MERGE_OPS)} or a callable, got {op!r}")

    def forward(self, maps: Sequence[Tensor]) -> Tensor:
        """``maps``: S tensors Tensor[B, C, H, W] of one size -> Tensor[B, C, H, W]."""
        return self.fn(torch.stack(list(maps), dim=0))

    def extra_repr(self) -> str:
        return self.name
