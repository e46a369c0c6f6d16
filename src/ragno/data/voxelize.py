"""Column voxels with NDT features and main points (PAPER.md "Per-voxel LiDAR features (NDT)").

Every non-empty column of the BEV grid becomes one voxel with 15 NDT features (mean, population
covariance, min, max of its points), its point count and its main point (the voxel's own point
nearest to the mean), projected into the image.

How it stays fast and exact on one CPU thread (each choice was measured against alternatives;
``ragno bench preprocess`` times the result):

* Voxels come from one stable ``sort`` of the points' linear cell indices (cheaper than
  ``torch.unique`` or a dense 800 x 800 lookup); the stable order also gives each point its rank in
  its voxel for the grouped points.
* Reductions are 1-D ``scatter_add_`` / ``scatter_reduce_`` over contiguous per-coordinate columns:
  PyTorch's CPU kernels for [P, k] tensors with small k are several times slower.
* Means and covariances use coordinates relative to the voxel's min corner and a second, centred
  pass: no ``E[x^2] - E[x]^2`` cancellation in float32 at 50 m or for sub-millimetre spreads.
* Min and max reduce float bits mapped to order-preserving int32 keys (``_ordered``): exact and
  about 4x faster than float ``amax``. The main point reduces one int64 key (distance bits, point
  index): equal float32 distances go to the lowest point index. Relative to the voxel's min, the two
  points of a pair are exact mirror images about their mean, so every pair is such a tie.
* The [15, V] feature rows become [V, 15] through a channels-last copy (``_rows``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError
from ragno.geometry import project
from ragno.structures import Sample, Voxels

NUM_FEATURES = 15
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1
_I64_MAX = 2**63 - 1
# Linear cell indices are formed in float32 when this is exact (integers below 2^24).
_FLOAT_EXACT = 2**24


def _ordered(bits: Tensor) -> Tensor:
    """Map float32 bit patterns (viewed as int32) to int32 keys with the same order; self-inverse."""
    return bits ^ ((bits >> 31) & 0x7FFFFFFF)


def _cells(x: Tensor, y: Tensor, z: Tensor, grid: BEVGrid) -> tuple[Tensor, Tensor, Tensor | None]:
    """Cell of each point, as ``BEVGrid.cell_index`` computes it, and which points are in the grid.

    Args:
        x, y, z (Tensor[P], float32, contiguous): coordinates (m).

    Returns:
        ix, iy (Tensor[P], float32 holding integers); keep (Tensor[P], bool): cell inside the grid
        and z finite, or ``None`` when that holds for every point.
    """
    ix = ((x - grid.x_range[0]) / grid.cell).floor_()
    iy = ((y - grid.y_range[0]) / grid.cell).floor_()
    # One min/max per column settles the common case (a cloud cropped to the search space);
    # NaN fails every comparison and sends the cloud to the masked path.
    lo_x, hi_x, lo_y, hi_y, lo_z, hi_z = torch.stack([*torch.aminmax(ix), *torch.aminmax(iy), *torch.aminmax(z)]).tolist()
    inf = float("inf")
    if lo_x >= 0 and hi_x < grid.nx and lo_y >= 0 and hi_y < grid.ny and -inf < lo_z and hi_z < inf:
        return ix, iy, None
    return ix, iy, (ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny) & torch.isfinite(z)


def _empty(num_input: int, max_group: int | None, device: torch.device) -> Voxels:
    f, i = dict(dtype=torch.float32, device=device), dict(dtype=torch.long, device=device)
    return Voxels(
        features=torch.zeros(0, NUM_FEATURES, **f),
        num_points=torch.zeros(0, **i),
        coords=torch.zeros(0, 2, **i),
        main_point=torch.zeros(0, 3, **f),
        main_pixel=torch.zeros(0, 2, **f),
        point_voxel=torch.full((num_input,), -1, **i),
        grouped=torch.zeros(0, max_group, 4, **f) if max_group else None,
        grouped_mask=torch.zeros(0, max_group, dtype=torch.bool, device=device) if max_group else None,
        num_outside=num_input,
    )


def _rows(columns: Tensor) -> Tensor:
    """Tensor[C, V] -> contiguous Tensor[V, C].

    The channels-last conversion runs PyTorch's blocked transpose, about 2x faster on CPU than
    ``columns.T.contiguous()``.
    """
    c, v = columns.shape
    nhwc = columns.view(1, c, v, 1).contiguous(memory_format=torch.channels_last)
    return nhwc.permute(0, 2, 3, 1).reshape(v, c)


def voxelize(points: Tensor, lidar_to_image: Tensor, grid: BEVGrid, max_group: int | None = None) -> Voxels:
    """Column voxels of one point cloud with NDT features and main points.

    Args:
        points (Tensor[P, 4]): x, y, z (m, LiDAR frame), intensity; any float dtype (computed in
            float32), on any device (the result is on the same device).
        lidar_to_image (Tensor[3, 4]): the sample's LiDAR -> homogeneous pixel projection.
        grid: the BEV grid; points outside its cells (or with a non-finite z) are counted in
            ``num_outside`` and get ``point_voxel == -1``.
        max_group: keep up to this many raw points per voxel (the first ones in input order) in
            ``grouped`` / ``grouped_mask``; ``None`` keeps none.

    Returns:
        Voxels sorted by linear cell index ``ix * grid.ny + iy``; see ``Voxels`` for the fields.
        Features: mean x, y, z; population covariance xx, xy, xz, yy, yz, zz (divided by n, 0 for a
        single point); min x, y, z; max x, y, z. The main point is the voxel's point nearest (3-D)
        to its mean, ties going to the lowest point index.
    """
    if points.ndim != 2 or points.shape[1] != 4 or not points.is_floating_point():
        raise ValueError(f"points must be a float Tensor[P, 4], got {points.dtype} {tuple(points.shape)}")
    if lidar_to_image.shape != (3, 4):
        raise ValueError(f"lidar_to_image must be 3x4, got {tuple(lidar_to_image.shape)}")
    if max_group is not None and max_group < 1:
        raise ValueError(f"max_group must be >= 1 or None, got {max_group}")
    device = points.device
    num_input = points.shape[0]
    pts = points.to(torch.float32)
    if num_input == 0:
        return _empty(0, max_group, device)
    x, y, z = (pts[:, j].contiguous() for j in range(3))
    ix, iy, keep = _cells(x, y, z, grid)
    kept = None
    if keep is not None:
        kept = keep.nonzero().squeeze(1)
        pts, x, y, z, ix, iy = (t.index_select(0, kept) for t in (pts, x, y, z, ix, iy))
    n_pts = pts.shape[0]
    if n_pts == 0:
        return _empty(num_input, max_group, device)
    nx, ny = grid.nx, grid.ny
    if nx * ny <= _FLOAT_EXACT:
        lin = (ix * ny + iy).to(torch.int32)
    else:
        lin = ix.long() * ny + iy.long()

    # Voxels: runs of equal cell index after a stable sort.
    sorted_lin, order = torch.sort(lin, stable=True)
    seg = torch.zeros(n_pts, dtype=torch.long, device=device)  # voxel of each sorted point
    torch.cumsum(sorted_lin[1:] != sorted_lin[:-1], 0, out=seg[1:])
    num_vox = int(seg[-1]) + 1
    inv = torch.empty_like(seg).scatter_(0, order, seg)  # voxel of each point
    cells = torch.empty(num_vox, dtype=sorted_lin.dtype, device=device).scatter_(0, seg, sorted_lin).long()
    counts = torch.bincount(seg, minlength=num_vox)
    n = counts.to(torch.float32)
    ix_v = torch.div(cells, ny, rounding_mode="floor")
    iy_v = cells - ix_v * ny

    # Min and max first: they also give each voxel the origin of its local coordinates.
    feats = torch.empty(NUM_FEATURES, num_vox, device=device)
    keys = feats.view(torch.int32)
    keys[9:12].fill_(_I32_MAX)
    keys[12:15].fill_(_I32_MIN)
    cols = (x, y, z)
    for j, col in enumerate(cols):
        k = _ordered(col.view(torch.int32))
        keys[9 + j].scatter_reduce_(0, inv, k, "amin")
        keys[12 + j].scatter_reduce_(0, inv, k, "amax")
    lo_hi = keys[9:15]
    lo_hi ^= (lo_hi >> 31) & 0x7FFFFFFF  # back to float bits (``_ordered`` in place)

    # Mean and covariance of coordinates relative to the voxel's min (exact or nearly, by
    # Sterbenz), then centred: float32 keeps precision at 50 m and for sub-millimetre spreads.
    local = [col - lo.index_select(0, inv) for col, lo in zip(cols, feats[9:12])]
    feats[0:9].zero_()
    for row, col in zip(feats[0:3], local):
        row.scatter_add_(0, inv, col).div_(n)
    dx, dy, dz = (col - m.index_select(0, inv) for col, m in zip(local, feats[0:3]))
    dxx, dyy, dzz = dx * dx, dy * dy, dz * dz
    for row, col in zip(feats[3:9], (dxx, dx * dy, dx * dz, dyy, dy * dz, dzz)):
        row.scatter_add_(0, inv, col).div_(n)
    feats[0:3] += feats[9:12]

    main_index = _main_index(dxx.add_(dyy).add_(dzz), inv, num_vox)
    main_point = pts[:, :3].index_select(0, main_index)
    main_pixel, _ = project(main_point, lidar_to_image)

    grouped = grouped_mask = None
    num_dropped_group = 0
    if max_group is not None:
        grouped, grouped_mask, num_dropped_group = _group(pts, inv, seg, order, counts, max_group)

    if kept is None:
        point_voxel = inv
    else:
        point_voxel = torch.full((num_input,), -1, dtype=torch.long, device=device).index_copy_(0, kept, inv)
    return Voxels(
        features=_rows(feats),
        num_points=counts,
        coords=torch.stack([ix_v, iy_v], dim=1),
        main_point=main_point,
        main_pixel=main_pixel,
        point_voxel=point_voxel,
        grouped=grouped,
        grouped_mask=grouped_mask,
        num_outside=num_input - n_pts,
        num_dropped_group=num_dropped_group,
    )


def _main_index(dist: Tensor, inv: Tensor, num_vox: int) -> Tensor:
    """Index of each voxel's main point, Tensor[V]: smallest distance, then lowest index.

    Args:
        dist (Tensor[P], float32): squared distance of each point to its voxel's mean (m^2).
        inv (Tensor[P], long): voxel of each point.
    """
    # One int64 key (distance bits, point index): distances are >= 0, so their float bits order
    # like the distances, and equal distances fall back on the index.
    key = (dist.view(torch.int32).long() << 32) | torch.arange(dist.shape[0], device=dist.device)
    best = torch.full((num_vox,), _I64_MAX, dtype=torch.long, device=dist.device)
    return best.scatter_reduce_(0, inv, key, "amin") & 0xFFFFFFFF


def _group(
    pts: Tensor, inv: Tensor, seg: Tensor, order: Tensor, counts: Tensor, k: int
) -> tuple[Tensor, Tensor, int]:
    """The first ``k`` points of each voxel in input order.

    Args:
        pts (Tensor[P, 4]); inv (Tensor[P]): voxel of each point; seg (Tensor[P]): voxel of each
        point in stable sorted order ``order`` (Tensor[P]); counts (Tensor[V]).

    Returns:
        grouped (Tensor[V, k, 4], zero padded), mask (Tensor[V, k], bool), points beyond ``k``.
    """
    num_vox, n_pts = counts.shape[0], pts.shape[0]
    start = torch.cumsum(counts, 0) - counts
    rank_sorted = torch.arange(n_pts, device=pts.device) - start.index_select(0, seg)
    rank = torch.empty_like(rank_sorted).scatter_(0, order, rank_sorted)
    # Points past k all go to one spare slot after the last voxel, cut off below.
    slot = torch.where(rank < k, inv * k + rank, num_vox * k)
    flat = torch.zeros(num_vox * k + 1, 4, device=pts.device).index_copy_(0, slot, pts)
    # index_fill_ over the slots is several times faster than a [V, k] broadcast comparison.
    mask = torch.zeros(num_vox * k + 1, dtype=torch.bool, device=pts.device).index_fill_(0, slot, True)
    grouped = flat[: num_vox * k].view(num_vox, k, 4)
    mask = mask[: num_vox * k].view(num_vox, k)
    return grouped, mask, int((counts - k).clamp_(min=0).sum())


class Voxelizer:
    """``voxelize`` on a ``Sample`` with a grid built from config-friendly arguments.

    Args:
        x_range, y_range, cell, out_stride: the ``BEVGrid``.
        max_group: raw points kept per voxel (``None``: none), see ``voxelize``.
    """

    def __init__(
        self,
        x_range: tuple[float, float] = (0.0, 50.0),
        y_range: tuple[float, float] = (-25.0, 25.0),
        cell: float = 0.0625,
        out_stride: int = 4,
        max_group: int | None = None,
    ) -> None:
        self.grid = BEVGrid(tuple(x_range), tuple(y_range), float(cell), int(out_stride))
        if max_group is not None and int(max_group) < 1:
            raise ConfigError(f"max_group must be >= 1 or None, got {max_group}")
        self.max_group = int(max_group) if max_group is not None else None

    def __call__(self, sample: Sample) -> Voxels:
        return voxelize(sample.points, sample.lidar_to_image, self.grid, self.max_group)

    def __repr__(self) -> str:
        g = self.grid
        return f"Voxelizer(x_range={g.x_range}, y_range={g.y_range}, cell={g.cell}, out_stride={g.out_stride}, max_group={self.max_group})"
