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
