"""Per-voxel features -> dense BEV map, by each voxel's (sample, ix, iy) cell (PAPER.md "Network")."""

from __future__ import annotations

from torch import Tensor

from ragno.errors import DataError


def scatter_to_bev(features: Tensor, coords: Tensor, batch_size: int, nx: int, ny: int) -> Tensor:
    """Place each voxel's feature vector at its cell of a zero BEV map.

    Args:
        features (Tensor[V, C]): per-voxel features.
        coords (Tensor[V, 3], long): (sample index, ix, iy) on the input grid; one voxel per cell
            and sample (the voxeliser's guarantee).
        batch_size: B; nx, ny: grid size (cells along x, along y).

    Returns:
        Tensor[B, C, nx, ny] in channels-last memory format (each cell's C features side by side: one
        row written per voxel, and the convolutions after it run channels-last, 1.1-1.25x faster on a
        CPU), empty cells 0; gradients flow back to ``features``.

    Raises:
        DataError: coordinates outside [0, B) x [0, nx) x [0, ny).
    """
    V, C = features.shape
    if coords.shape != (V, 3):
        raise DataError(f"scatter: voxel_coords must be [V, 3] (b, ix, iy) for {V} voxels, got {tuple(coords.shape)}")
    bev = features.new_zeros(batch_size, nx * ny, C)
    if V == 0:
        return bev.view(batch_size, nx, ny, C).permute(0, 3, 1, 2)
    lo, hi = coords.amin(0).tolist(), coords.amax(0).tolist()
    if min(lo) < 0 or hi[0] >= batch_size or hi[1] >= nx or hi[2] >= ny:
        raise DataError(
            f"scatter: voxel_coords (b, ix, iy) must lie in [0, {batch_size}) x [0, {nx}) x [0, {ny}), "
            f"got min {lo} max {hi}: the voxeliser's grid and the model's grid differ"
        )
    bev[coords[:, 0], coords[:, 1] * ny + coords[:, 2]] = features
    return bev.view(batch_size, nx, ny, C).permute(0, 3, 1, 2)
