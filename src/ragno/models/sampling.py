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


def _axis_texels(lo: Tensor, hi: Tensor, frac: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """The 3 coarse texels along one axis that a fine bilinear sample reads, and their weights.

    ``lo`` / ``hi`` (Tensor[V]) are the coarse positions (continuous texel index) of the two fine pixels
    around the sample, ``frac`` its fraction between them: weight of texel t = (1 - frac) tri(lo - t)
    + frac tri(hi - t), tri(d) = max(0, 1 - |d|). As hi - lo <= 1 (the map is the coarser one), 3 texels
    from floor(lo) hold every non-zero weight. Returns (Tensor[V, 3] long, clamped to the map;
    Tensor[V, 3] weights)."""
    lo, hi = lo.clamp(0, size - 1), hi.clamp(0, size - 1)  # F.interpolate's and grid_sample's border clamp
    t = lo.floor()[:, None] + torch.arange(3, device=lo.device, dtype=lo.dtype)  # [V, 3]
    w = (1 - frac)[:, None] * (1 - (lo[:, None] - t).abs()).clamp(min=0) + frac[:, None] * (1 - (hi[:, None] - t).abs()).clamp(min=0)
    return t.clamp(max=size - 1).long(), w


def sample_upsampled(features: Tensor, size: tuple[int, int], pixels: Tensor, batch_index: Tensor) -> Tensor:
    """``sample_image_features(F.interpolate(features, size, bilinear), pixels, batch_index)``, exactly,
    without making the upsampled map.

    A bilinear sample at (u, v) reads the 4 upsampled pixels around it; each of those is itself a
    bilinear read of ``features`` at the position ``F.interpolate`` (align_corners=False) maps it to,
    ``src = max((i + 0.5) * in / out - 0.5, 0)``, clamped to the last row or column as both ops do.
    Along each axis the two reads of the coarse map lie within one texel of each other, so the whole
    sample is a weighted sum of a 3 x 3 block of coarse texels (``_axis_texels``): one gather of 9 rows
    of the channels-last map per position (``embedding_bag``; its backward one ``index_add_``), the same values (to float
    rounding) and the same gradients, and the full-resolution map (C x H x W floats, 64 x 375 x 1242 for
    a KITTI frame at the paper's width) is never made. (Before: 4 ``grid_sample`` reads per position,
    whose CPU backward took 18-21 ms of Cam_few's 150-200 ms training step at ``scale=cpu``.)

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
    x = (p[:, 0] - 0.5).clamp(0, W - 1)  # continuous fine pixel index; grid_sample's border padding clamps alike
    y = (p[:, 1] - 0.5).clamp(0, H - 1)
    x0, y0 = x.floor(), y.floor()
    x1, y1 = (x0 + 1).clamp(max=W - 1), (y0 + 1).clamp(max=H - 1)
    # Where F.interpolate reads each of the two fine pixels around the sample in the coarse map.
    cx = lambda i: ((i + 0.5) * (w / W) - 0.5).clamp(min=0)  # noqa: E731
    cy = lambda i: ((i + 0.5) * (h / H) - 0.5).clamp(min=0)  # noqa: E731
    ix, wx = _axis_texels(cx(x0), cx(x1), x - x0, w)  # [V, 3]
    iy, wy = _axis_texels(cy(y0), cy(y1), y - y0, h)
    rows = ((batch_index[:, None, None] * h + iy[:, :, None]) * w + ix[:, None, :]).view(V, 9)
    # Channels-last rows, contiguous: embedding_bag reads a strided table (the view of an NCHW map) ~17x slower (5.6 vs 0.33 ms here).
    table = features.permute(0, 2, 3, 1).reshape(B * h * w, C).contiguous()
    return _WeightedRows.apply(table, rows, (wy[:, :, None] * wx[:, None, :]).view(V, 9))


class _WeightedRows(torch.autograd.Function):
    """out[v] = sum_j weights[v, j] table[rows[v, j]]: ``embedding_bag``'s fused forward (no [V, 9, C]
    tensor), and a backward that adds each weighted output gradient to its rows (``index_add_``), one
    of the 9 block positions at a time ([V, C] each: the single [V * 9, C] product and its ``index_add_``
    took 2.5x as long on a CPU); ``embedding_bag``'s own backward and ``index_select`` + sum were slower still."""

    @staticmethod
    def forward(ctx, table: Tensor, rows: Tensor, weights: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(rows, weights)
        ctx.num_rows = table.shape[0]
        return F.embedding_bag(rows, table, per_sample_weights=weights.to(table.dtype), mode="sum")

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:  # type: ignore[override]
        rows, weights = ctx.saved_tensors
        grad = grad.contiguous()
        weights = weights.to(grad.dtype)
        out = grad.new_zeros(ctx.num_rows, grad.shape[1])
        for j in range(rows.shape[1]):  # the 9 positions of the 3 x 3 block
            out.index_add_(0, rows[:, j], grad * weights[:, j : j + 1])
        return out, None, None
