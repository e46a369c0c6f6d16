"""The BEV core's first convolution read straight from the voxels, without the dense grid (speed).

``conv2d(scatter_to_bev(features, coords, B, nx, ny), weight, stride=2, padding=p)`` computed only
where there is input. Most BEV cells are empty (the benchmark's 20k voxels fill 12.5 % of the 0.125 m
grid and 3 % of the paper's 0.0625 m one), so the dense 7 x 7 convolution multiplies zeros nearly
everywhere, and its backward makes the gradient of every one of those zeros.

At stride s an input cell (ix, iy) reaches output (ox, oy) through tap (ki, kj) exactly when
``s * ox - p + ki = ix`` (and alike for y): the taps an input cell uses depend only on its parity
(ix mod s, iy mod s). So the voxels are grouped by parity (s^2 groups, a loop over those groups, not
over voxels), each group is one matmul with the group's taps side by side ([Vg, C] @ [C, taps * w]),
and each product row is added to its output cell (``index_add_``; contributions that fall outside
the output go to one discarded row, so nothing is masked or copied). The values are the dense
convolution's to float rounding (tests/test_models_sparse_conv.py), the gradients too, through
autograd. Measured on this CPU, one thread, forward + backward of the convolution alone: 0.125 m grid
(400 x 400), width 16, 20k voxels: 50 -> 22 ms; batch 4 (60k voxels): 249 -> 101 ms; the paper's
800 x 800 grid at width 64, 20k voxels: 4.1 s -> 0.18 s.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ragno.errors import DataError


def sparse_conv2d(
    features: Tensor, coords: Tensor, batch_size: int, nx: int, ny: int, weight: Tensor, stride: int, padding: int
) -> Tensor:
    """``F.conv2d`` (no bias, dilation 1) of the BEV map the voxels make, from the voxels themselves.

    Args:
        features (Tensor[V, C]): per-voxel features; coords (Tensor[V, 3], long): (sample, ix, iy),
            one voxel per cell and sample (the voxeliser's guarantee, as ``scatter_to_bev``'s).
        batch_size, nx, ny: the BEV map's B and size.
        weight (Tensor[w, C, k, k]): the convolution's weight; stride, padding: its (square) ones.

    Returns:
        Tensor[B, w, OX, OY] in channels-last memory format, OX = (nx + 2 padding - k) // stride + 1.
    """
    w_out, c_in, k, k2 = weight.shape
    if k != k2 or features.ndim != 2 or features.shape[1] != c_in or coords.shape != (features.shape[0], 3):
        raise DataError(
            f"sparse_conv2d: features [V, {c_in}] and coords [V, 3] for a square kernel, got {tuple(features.shape)}, "
            f"{tuple(coords.shape)} and weight {tuple(weight.shape)}"
        )
    ox_n = (nx + 2 * padding - k) // stride + 1
    oy_n = (ny + 2 * padding - k) // stride + 1
    discard = batch_size * ox_n * oy_n  # the one row that out-of-map contributions go to
    dtype = torch.promote_types(features.dtype, weight.dtype)
    if torch.is_autocast_enabled(features.device.type):
        dtype = torch.get_autocast_dtype(features.device.type)
    out = features.new_zeros(discard + 1, w_out, dtype=dtype)
    if features.shape[0]:
        parity = (coords[:, 1] % stride) * stride + coords[:, 2] % stride
        order = torch.argsort(parity, stable=True)
        counts = torch.bincount(parity, minlength=stride * stride).tolist()
        taps = torch.arange(k, device=features.device)
        start = 0
        for group, count in enumerate(counts):  # stride^2 parity groups
            if count == 0:
                continue
            idx = order[start : start + count]
            start += count
            a, b = divmod(group, stride)
            ki = taps[(taps - a - padding) % stride == 0]  # the taps this group's rows use
            kj = taps[(taps - b - padding) % stride == 0]
            w = weight[:, :, ki][:, :, :, kj].permute(1, 2, 3, 0).reshape(c_in, -1)  # [C, |ki| |kj| w]
            rows = features.index_select(0, idx)
            y = (rows.to(dtype) @ w.to(dtype)).view(-1, w_out)  # [count |ki| |kj|, w]
            c = coords.index_select(0, idx)
            ox = torch.div(c[:, 1:2] + padding - ki[None], stride, rounding_mode="floor")  # [count, |ki|]
            oy = torch.div(c[:, 2:3] + padding - kj[None], stride, rounding_mode="floor")
            cell = (c[:, 0, None, None] * ox_n + ox[:, :, None]) * oy_n + oy[:, None, :]
            inside = ((ox >= 0) & (ox < ox_n))[:, :, None] & ((oy >= 0) & (oy < oy_n))[:, None, :]
            out.index_add_(0, torch.where(inside, cell, discard).view(-1), y)
    return out[:discard].view(batch_size, ox_n, oy_n, w_out).permute(0, 3, 1, 2)
