"""Per-voxel linear layers: Linear -> BatchNorm1d -> ReLU, as in PointPillars' pillar feature net.

Decision: the BatchNorm's running statistics follow with momentum 0.1 (PyTorch's default, that of the
FPN cores' BatchNorm2d), not PointPillars' 0.01. With 0.01 at the CPU scale's ~50 steps per epoch the
running statistics were still 60 % their initial (0, 1) after the first epoch, so every evaluation
in eval mode (validation, ``ragno eval`` of a short run) measured that lag: a network fitted to one
batch to a loss of 0.03 in training mode scored 7.5 in eval mode after 80 steps (tests/test_module.py).
Training itself uses batch statistics and is the same either way.

Decision (speed, issue 14): ``VoxelMLP`` runs each Linear -> BatchNorm -> ReLU as one matmul
(``linear_bn_relu``). A batch norm after a linear layer is an affine map per output channel, and the
batch statistics of ``y = x W^T`` follow from those of ``x``: mean(y) = W mean(x), var(y) =
diag(W cov(x) W^T). So the statistics cost one [Cin, Cin] covariance, the normalisation is folded into
the weight and bias of a single ``addmm``, and no [rows, Cout] pass of the batch norm (or its
backward: PyTorch's [N, C] batch-norm backward took 30 ms of a 78 ms PFN step on 60k points) is made.
Same values as the three modules in sequence (float rounding; the quadratic form in float64), same
running-statistics update, same gradients.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ragno.errors import ConfigError

#: Running-statistics momentum of the per-voxel BatchNorms (module docstring).
VOXEL_BN_MOMENTUM = 0.1


class VoxelBatchNorm(nn.BatchNorm1d):
    """``BatchNorm1d`` over voxels that also accepts a single voxel in training.

    Batch statistics of one row are undefined (PyTorch raises); such a batch is normalised with the
    running statistics instead, and the running statistics are left unchanged.
    """

    def forward(self, x: Tensor) -> Tensor:
        if self.training and x.shape[0] < 2:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        return super().forward(x)


def linear_bn_relu(x: Tensor, linear: nn.Linear, bn: nn.BatchNorm1d) -> Tensor:
    """``relu(bn(linear(x)))`` as one ``addmm`` with the batch norm folded in (module docstring).

    Args:
        x (Tensor[N, Cin]): rows (voxels or points); linear: bias-free ``Linear(Cin, Cout)``;
        bn: ``BatchNorm1d(Cout)`` with running statistics and a float momentum (``VoxelBatchNorm``:
            a single row in training is normalised with the running statistics, which stay as they are).

    Returns:
        Tensor[N, Cout], >= 0. In training (N >= 2) the batch's statistics normalise it and update
        the running ones as ``BatchNorm1d`` does (biased variance to normalise, unbiased to track).
    """
    if linear.bias is not None or bn.running_mean is None or bn.momentum is None or not bn.affine:
        return F.relu(bn(linear(x)))
    w = linear.weight  # [Cout, Cin]
    n = x.shape[0]
    if bn.training and n >= 2:
        with torch.autocast(x.device.type, enabled=False):  # statistics in float32 under bf16 autocast
            xf, wf = x.float(), w.float()
            mx = xf.mean(dim=0)
            xc = xf - mx
            cov = (xc.t() @ xc).double() / n  # [Cin, Cin]
            var = ((wf.double() @ cov) * wf.double()).sum(dim=1).float().clamp(min=0)  # [Cout], biased
            mean = wf @ mx
        with torch.no_grad():
            bn.running_mean.lerp_(mean.detach().to(bn.running_mean.dtype), bn.momentum)
            bn.running_var.lerp_((var.detach() * (n / (n - 1))).to(bn.running_var.dtype), bn.momentum)
            bn.num_batches_tracked.add_(1)
    else:
        mean, var = bn.running_mean, bn.running_var
    scale = bn.weight * torch.rsqrt(var + bn.eps)  # [Cout]
    shift = bn.bias - mean * scale
    dtype = torch.get_autocast_dtype(x.device.type) if torch.is_autocast_enabled(x.device.type) else x.dtype
    out = torch.addmm(shift.to(dtype), x.to(dtype), (w * scale[:, None]).t().to(dtype))
    return out.relu_()  # in place: a second [N, Cout] buffer costs as much as the matmul here


class VoxelMLP(nn.Sequential):
    """``layers`` x (Linear without bias -> VoxelBatchNorm -> ReLU) on per-voxel features.

    Args:
        in_channels: input features per voxel.
        out_channels: output features per voxel (every layer has this width).
        layers: number of Linear layers (>= 1).

    Shapes: Tensor[V, in_channels] -> Tensor[V, out_channels] (non-negative: the last ReLU keeps
    the scattered BEV map's empty cells, which are 0, the smallest value).
    """

    def __init__(self, in_channels: int, out_channels: int, layers: int = 2) -> None:
        if in_channels < 1 or out_channels < 1 or layers < 1:
            raise ConfigError(f"VoxelMLP needs in_channels, out_channels, layers >= 1, got {in_channels}, {out_channels}, {layers}")
        mods: list[nn.Module] = []
        c = in_channels
        for _ in range(layers):
            bn = VoxelBatchNorm(out_channels, eps=1e-3, momentum=VOXEL_BN_MOMENTUM)
            mods += [nn.Linear(c, out_channels, bias=False), bn, nn.ReLU(inplace=True)]
            c = out_channels
        super().__init__(*mods)
        self.in_channels = in_channels
        self.out_channels = out_channels

    def forward(self, x: Tensor) -> Tensor:
        """Tensor[V, in_channels] -> Tensor[V, out_channels]: each layer one ``linear_bn_relu``."""
        mods = list(self)
        for i in range(0, len(mods), 3):
            x = linear_bn_relu(x, mods[i], mods[i + 1])
        return x
