"""PointPillars' pillar feature net (PFN) as a ragno voxel encoder (``encoder=pfn``).

    grouped points [V, K, 4] --decorate--> [V, K, 10] --Linear -> BatchNorm -> ReLU--> [points, width]
        --max over each pillar's points--> Tensor[V, width]

Each point of a pillar (a column voxel of the BEV grid; ``voxel.max_group`` = K = 32 points kept per
pillar, the first ones in input order, see ``ragno.data.voxelize``) is decorated as in the original
(Lang et al. 2019, and OpenPCDet's PillarVFE with absolute coordinates):

| inputs (10) | value (m, as read: no normalisation, the batch norm scales them) |
|---|---|
| x, y, z, intensity (4) | the point |
| x, y, z - pillar mean (3) | offset to the mean of the pillar's kept points |
| x, y, z - pillar centre (3) | offset to the pillar's column centre (cell centre, ``z_offset``) |

Decisions:

* Only real points (``grouped_mask``) pass the linear layer and the batch norm: padding never
  reaches the statistics or the max (the original normalises padded zeros too). The max is a
  ``scatter_reduce`` over the real points (``pillar_max``, with a backward of its own); an empty
  result (a dropped pillar) is 0, which is what an empty BEV cell holds (every feature is a ReLU
  output, >= 0).
* The pillar cap (``max_pillars``: 16000 in training, 40000 at test, per sample, OpenPCDet's
  ``MAX_NUMBER_OF_VOXELS``) keeps the pillars with the most points, ties to the lower voxel index
  (the voxeliser's order: linear cell index), so the same input always keeps the same pillars.
  A dropped pillar gets zero features; ``num_dropped`` counts them (last forward) and
  ``total_dropped`` over the module's life. The original drops the pillars it meets last in its
  (shuffled in training) point order.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError
from ragno.models.encoders import grouped_points
from ragno.models.mlp import VoxelMLP
from ragno.structures import Batch

NUM_PFN_INPUTS = 10


def pfn_inputs(
    points: Tensor, mask: Tensor, coords: Tensor, grid: BEVGrid, z_offset: float = -1.0, select: Tensor | None = None
) -> Tensor:
    """The decorated points of the module docstring's table.

    Args:
        points (Tensor[V, K, 4]): x, y, z (m), intensity of up to K points per pillar, zero padded.
        mask (Tensor[V, K], bool): True for a real point.
        coords (Tensor[V, 3], long): (sample, ix, iy) on ``grid``'s input cells.
        grid: the BEV grid; z_offset: the pillar centre's height (m).
        select (Tensor[P], long, optional): only these points, as flat indices v * K + k into the
            [V, K] slots (real points only, each selected pillar's all of them, e.g.
            ``mask.flatten().nonzero()[:, 0]``: the mean is taken over the selected points).

    Returns:
        Tensor[V, K, 10], float32 (rows of padded points are meaningless; select with ``mask``); with
        ``select``: Tensor[P, 10], the rows ``pfn_inputs(...).flatten(0, 1)[select]``, made without
        the padded [V, K, 10] tensor (the PFN's forward: 5-10x fewer rows).
    """
    p = points.to(torch.float32)
    xc, yc = grid.cell_center(coords[:, 1], coords[:, 2])
    centre = torch.stack([xc, yc, torch.full_like(xc, float(z_offset))], dim=1)  # [V, 3]
    if select is None:
        m = mask.to(torch.float32)[..., None]  # [V, K, 1]
        mean = (p[..., :3] * m).sum(dim=1) / m.sum(dim=1).clamp(min=1)  # [V, 3]
        return torch.cat([p, p[..., :3] - mean[:, None, :], p[..., :3] - centre[:, None, :]], dim=2)
    V, K = mask.shape
    pillar = select // K
    q = p.flatten(0, 1).index_select(0, select)  # [P, 4]
    # The mean from the selected points alone (a pillar's selected points are all its real ones): one
    # [P, 3] index_add_ instead of a pass over the padded [V, K, 3] slots (6 of PP_all's 15 ms per frame).
    count = torch.bincount(pillar, minlength=V).clamp(min=1).to(torch.float32)[:, None]
    mean = torch.zeros(V, 3, dtype=torch.float32, device=p.device).index_add_(0, pillar, q[:, :3]) / count
    return torch.cat([q, q[:, :3] - mean.index_select(0, pillar), q[:, :3] - centre.index_select(0, pillar)], dim=1)


class _PillarMax(torch.autograd.Function):
    """Per-pillar max of non-negative point features; the backward splits each pillar's gradient
    evenly among the points that reach its max (as ``scatter_reduce(..., "amax")`` does), in three
    [P, C] passes instead of ``scatter_reduce``'s generic backward (a third of PP_all's PFN step)."""

    @staticmethod
    def forward(ctx, feats: Tensor, pillar: Tensor, num_pillars: int) -> Tensor:  # type: ignore[override]
        out = feats.new_zeros(num_pillars, feats.shape[1])
        out.scatter_reduce_(0, pillar[:, None].expand_as(feats), feats, reduce="amax", include_self=True)
        ctx.save_for_backward(feats, pillar, out)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:  # type: ignore[override]
        feats, pillar, out = ctx.saved_tensors
        hit = feats == out.index_select(0, pillar)  # [P, C]: the points at their pillar's max
        hits = torch.zeros_like(out).index_add_(0, pillar, hit.to(out.dtype)).clamp_(min=1)
        return torch.where(hit, (grad / hits).index_select(0, pillar), 0.0), None, None


def pillar_max(feats: Tensor, pillar: Tensor, num_pillars: int) -> Tensor:
    """Max over each pillar's points of ``feats`` (Tensor[P, C], >= 0; ``pillar`` Tensor[P] its pillar):
    Tensor[num_pillars, C], 0 for a pillar with no point. The gradient is ``scatter_reduce``'s (ties
    share it) except where a max is 0: there the ReLU before it passes no gradient either way."""
    return _PillarMax.apply(feats, pillar, int(num_pillars))


def pillar_keep(num_points: Tensor, sample: Tensor, cap: int | None) -> Tensor:
    """Which pillars the cap keeps: per sample the ``cap`` pillars with the most points, ties to the lower index.

    Args:
        num_points (Tensor[V]): points per pillar; sample (Tensor[V], long): its sample index.
        cap: most pillars per sample (None: no cap).

    Returns:
        Bool Tensor[V].
    """
    V = num_points.shape[0]
    keep = torch.ones(V, dtype=torch.bool, device=num_points.device)
    if cap is None or V <= cap:
        return keep
    per_sample = torch.bincount(sample)
    if int(per_sample.max()) <= cap:
        return keep
    # Sort by count (descending, stable: ties keep the index order), then by sample (stable).
    order = torch.sort(num_points, descending=True, stable=True).indices
    order = order[torch.sort(sample[order], stable=True).indices]
    start = torch.cumsum(per_sample, 0) - per_sample
    rank = torch.arange(V, device=num_points.device) - start[sample[order]]
    return keep.scatter_(0, order, rank < cap)


class PFNEncoder(nn.Module):
    """Pillar feature net: decorated points -> Linear -> BatchNorm -> ReLU -> max per pillar.

    Args:
        grid: the BEV grid the pillars live on.
        width: output features per pillar (``out_channels``; the original: 64).
        max_pillars: (training, test) pillar cap per sample; an int for both; None for no cap.
        z_offset: the pillar centre's height (m): OpenPCDet's z range [-3, 1] gives -1.

    ``needs_grouped_points = True``: the config must set ``voxel.max_group`` (``encoder=pfn`` sets 32).
    """

    needs_grouped_points = True

    def __init__(
        self,
        grid: BEVGrid | None = None,
        width: int = 64,
        max_pillars: int | Sequence[int | None] | None = (16000, 40000),
        z_offset: float = -1.0,
    ) -> None:
        super().__init__()
        if max_pillars is None or isinstance(max_pillars, int):
            caps = (max_pillars, max_pillars)
        else:
            caps = tuple(max_pillars)
        if len(caps) != 2 or any(c is not None and int(c) < 1 for c in caps):
            raise ConfigError(f"encoder=pfn option max_pillars must be [train, test] caps >= 1 (or null), got {max_pillars}")
        self.max_pillars: tuple[int | None, int | None] = tuple(None if c is None else int(c) for c in caps)  # type: ignore[assignment]
        self.grid = grid if grid is not None else BEVGrid()
        self.z_offset = float(z_offset)
        self.net = VoxelMLP(NUM_PFN_INPUTS, width, layers=1)
        self.out_channels = int(width)
        self.num_dropped = 0
        self.total_dropped = 0

    def forward(self, batch: Batch) -> Tensor:
        """``batch.grouped_points`` [V, K, 4], ``grouped_mask`` [V, K], ``voxel_coords`` [V, 3],
        ``voxel_num_points`` [V] -> Tensor[V, width] (zeros for pillars beyond the cap).

        Raises:
            ConfigError: the batch has no grouped points (``voxel.max_group`` not set).
            DataError: they do not match the voxels.
        """
        pts, mask = grouped_points(batch, "pfn")
        coords = batch.voxel_coords
        V = coords.shape[0]
        cap = self.max_pillars[0] if self.training else self.max_pillars[1]
        keep = pillar_keep(batch.voxel_num_points, coords[:, 0], cap)
        self.num_dropped = int(V - keep.sum()) if cap is not None and V > cap else 0
        self.total_dropped += self.num_dropped
        valid = mask.to(torch.bool) & keep[:, None]
        select = valid.flatten().nonzero()[:, 0]  # [P] flat slots of the kept real points
        x = pfn_inputs(pts, mask, coords, self.grid, self.z_offset, select=select)  # [P, 10]
        feats = self.net(x)  # [P, width], >= 0
        pillar = select // valid.shape[1]  # [P]
        return pillar_max(feats, pillar, V)
