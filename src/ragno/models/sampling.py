"""Image features at the voxels' main pixels: bilinear sampling, batched (PAPER.md "Network", decision).

Pixel convention (``structures.py``): pixel (i, j) covers [i, i + 1) x [j, j + 1), so its centre is
(i + 0.5, j + 0.5). With ``grid_sample(align_corners=False)`` the normalised coordinate -1 is the
left edge of pixel 0 and +1 the right edge of pixel W - 1, hence ``x_norm = 2 u / W - 1``: at a pixel
centre the sample is exactly that pixel's value. Beyond the outermost centres values are clamped
to the border pixel (``padding_mode="border"``), never blended with zeros.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def rank_in_sample(batch_index: Tensor, batch_size: int) -> tuple[Tensor, int]:
    """Position of each voxel among its sample's voxels, in input order, and the largest count.

    Args:
        batch_index (Tensor[V], long): sample of each voxel, in [0, batch_size).

    Returns:
        rank (Tensor[V], long), max_count (int).
    """
    counts = torch.bincount(batch_index, minlength=batch_size)
    starts = torch.cumsum(counts, 0) - counts
    order = torch.argsort(batch_index, stable=True)
    rank = torch.empty_like(batch_index)
    rank[order] = torch.arange(batch_index.numel(), device=batch_index.device) - starts[batch_index[order]]
    return rank, int(counts.max()) if counts.numel() else 0


def sample_image_features(features: Tensor, pixels: Tensor, batch_index: Tensor) -> Tensor:
    """Bilinear samples of per-sample feature maps at continuous pixel positions.

    Args:
        features (Tensor[B, C, H, W]): feature maps aligned with the (padded) images: map pixel
            (i, j) is image pixel (i, j).
        pixels (Tensor[V, 2]): (u, v) in pixels (u along W, v along H), continuous convention.
        batch_index (Tensor[V], long): sample of each position.

    Returns:
        Tensor[V, C], features' dtype. One ``grid_sample`` call for the whole batch: each sample's
        positions are padded to the largest count ([B, 1, Vmax, 2]).
    """
    B, C, H, W = features.shape
    V = pixels.shape[0]
    if pixels.shape != (V, 2) or batch_index.shape != (V,):
        raise ValueError(f"pixels must be [V, 2] and batch_index [V], got {tuple(pixels.shape)}, {tuple(batch_index.shape)}")
    if V == 0:
        return features.new_zeros(0, C)
    rank, vmax = rank_in_sample(batch_index, B)
    scale = torch.tensor([2.0 / W, 2.0 / H], device=pixels.device, dtype=torch.float32)
    norm = pixels.to(torch.float32) * scale - 1.0
    grid = norm.new_zeros(B, vmax, 2)
    grid[batch_index, rank] = norm
    out = F.grid_sample(features, grid[:, None].to(features.dtype), mode="bilinear", padding_mode="border", align_corners=False)
    return out[:, :, 0].permute(0, 2, 1)[batch_index, rank]  # [B, C, Vmax] -> [V, C]


def sample_upsampled(features: Tensor, size: tuple[int, int], pixels: Tensor, batch_index: Tensor) -> Tensor:
    """``sample_image_features(F.interpolate(features, size, bilinear), pixels, batch_index)``, exactly,
    without making the upsampled map.

    A bilinear sample at (u, v) reads the 4 upsampled pixels around it; each of those is itself a
    bilinear read of ``features`` at the position ``F.interpolate`` (align_corners=False) maps it to,
    ``src = max((i + 0.5) * in / out - 0.5, 0)``, clamped to the last row or column as both ops do.
    So 4 reads of the coarse map per position give the same values (to float rounding) and the same
    gradients, while the full-resolution map (C x H x W floats, 64 x 375 x 1242 for a KITTI frame at
    the paper's width) is never made.

    Args:
        features (Tensor[B, C, h, w]): the coarse map.
        size: (H, W), the resolution ``F.interpolate`` would bring it to.
        pixels (Tensor[V, 2]), batch_index (Tensor[V]): as ``sample_image_features``, at resolution (H, W).

    Returns:
        Tensor[V, C], features' dtype.
    """
    B, C, h, w = features.shape
    H, W = int(size[0]), int(size[1])
    V = pixels.shape[0]
    if pixels.shape != (V, 2) or batch_index.shape != (V,):
        raise ValueError(f"pixels must be [V, 2] and batch_index [V], got {tuple(pixels.shape)}, {tuple(batch_index.shape)}")
    if V == 0:
        return features.new_zeros(0, C)
    p = pixels.to(torch.float32)
    x = (p[:, 0] - 0.5).clamp(0, W - 1)  # continuous pixel index; grid_sample's border padding clamps alike
    y = (p[:, 1] - 0.5).clamp(0, H - 1)
    x0, y0 = x.floor(), y.floor()
    wx, wy = x - x0, y - y0
    xs = torch.stack([x0, (x0 + 1).clamp(max=W - 1)])  # [2, V]
    ys = torch.stack([y0, (y0 + 1).clamp(max=H - 1)])
    # Where F.interpolate reads each upsampled pixel in the coarse map (its pixel index), as a
    # continuous position (+0.5) for sample_image_features.
    sx = ((xs + 0.5) * (w / W) - 0.5).clamp(min=0) + 0.5
    sy = ((ys + 0.5) * (h / H) - 0.5).clamp(min=0) + 0.5
    corners = torch.stack([
        torch.stack([sx[b], sy[a]], dim=1) for a in (0, 1) for b in (0, 1)
    ])  # [4, V, 2]: (y0, x0), (y0, x1), (y1, x0), (y1, x1)
    vals = sample_image_features(features, corners.reshape(4 * V, 2), batch_index.repeat(4)).view(4, V, C)
    wts = torch.stack([(1 - wy) * (1 - wx), (1 - wy) * wx, wy * (1 - wx), wy * wx]).to(vals.dtype)  # [4, V]
    return (vals * wts[:, :, None]).sum(dim=0)
