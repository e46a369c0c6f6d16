"""Training targets on the output BEV grid (PAPER.md "Targets and loss").

Each class box draws a CenterNet Gaussian on its class heatmap, centred on the output cell that
holds its centre (that cell is exactly 1); overlapping Gaussians of one class combine by
element-wise max. At every such positive cell the regression target is
``(dx, dy, s) = (x_cell - x, y_cell - y, sqrt(w^2 + l^2))`` (m).

Decisions:
* ``IGNORE`` boxes give no target; class boxes centred outside the grid give none and are counted
  (``Targets.num_outside``).
* The output cells whose centre lies inside an ``IGNORE`` box's footprint (rotated, enlarged by half
  an output cell on each side) form ``Targets.ignore``: the heatmap loss asks for nothing there
  (``ignore=True``, the default). A truck, a bus or a trailer looks like a car to the LiDAR; as plain
  background it would teach the network to suppress cars (a pickup is a ``vehicle.truck`` in nuScenes),
  and the evaluation does not count a proposal on it either (``ragno.evaluation.metrics``). Measured on the real
  nuScenes scene: docs/results/real.md.
* Two objects in one cell (any classes): both put their 1 on their own class heatmap, but the
  regression target is that of the object nearer to the cell centre (ties: the lower box index).
* Radius: CenterNet's ``gaussian_radius`` on the box footprint (l, w) in output cells, exactly as
  in the reference code (CenterNet ``utils/image.py``, also used by CenterPoint), then
  ``max(min_radius, floor(r))``; sigma = (2r + 1) / 6; the Gaussian covers the (2r + 1)^2 square.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import torch
from torch import Tensor

from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError, DataError
from ragno.structures import IGNORE, Boxes, Targets


def gaussian_radius(length: Tensor, width: Tensor, min_overlap: float = 0.1) -> Tensor:
    """CenterNet's Gaussian radius of boxes of size ``length`` x ``width`` (any unit; same unit out).

    The largest corner shift r such that a box moved by r still has IoU >= ``min_overlap`` with
    the original, taking the smallest of CornerNet's three cases (both corners out, both in, one
    of each). As in the reference code, each root is ``(b + sqrt(b^2 - 4ac)) / 2``.

    Args:
        length, width (Tensor[N]): box sides.
        min_overlap: IoU threshold in (0, 1).

    Returns:
        Tensor[N]: radius (float, before any rounding).
    """
    s, p, o = length + width, length * width, min_overlap
    b1, c1 = s, p * (1 - o) / (1 + o)
    r1 = (b1 + torch.sqrt((b1**2 - 4 * c1).clamp(min=0))) / 2
    a2, b2, c2 = 4.0, 2 * s, (1 - o) * p
    r2 = (b2 + torch.sqrt((b2**2 - 4 * a2 * c2).clamp(min=0))) / 2
    a3, b3, c3 = 4 * o, -2 * o * s, (o - 1) * p
    r3 = (b3 + torch.sqrt((b3**2 - 4 * a3 * c3).clamp(min=0))) / 2
    return torch.minimum(r1, torch.minimum(r2, r3))


def _check_boxes(boxes: Boxes, num_classes: int) -> None:
    bad = (boxes.label != IGNORE) & ((boxes.label < 0) | (boxes.label >= num_classes))
    if bool(bad.any()):
        raise DataError(
            f"targets: box labels must be {IGNORE} (ignore) or in [0, {num_classes}), "
            f"got {boxes.label[bad].unique().tolist()}"
        )
    cls = boxes.label != IGNORE
    if not bool(torch.isfinite(boxes.center[cls]).all() and torch.isfinite(boxes.size[cls]).all()):
        raise DataError("targets: class boxes have non-finite centres or sizes")
    if bool((boxes.size[cls, :2] <= 0).any()):
        raise DataError("targets: class boxes must have a positive length and width")


def ignore_cells(boxes: Boxes, grid: BEVGrid) -> Tensor | None:
    """Tensor[NXo, NYo] bool: output cells whose centre lies inside an ``IGNORE`` box's footprint enlarged
    by half an output cell per side (module docstring); None when there is no ``IGNORE`` box."""
    ig = boxes.select(boxes.label == IGNORE)
    if len(ig) == 0:
        return None
    nx, ny = grid.out_shape
    dev = ig.center.device
    ix, iy = torch.meshgrid(torch.arange(nx, device=dev), torch.arange(ny, device=dev), indexing="ij")
    xc, yc = grid.cell_center(ix.reshape(-1), iy.reshape(-1), out=True)  # [K]
    dx, dy = xc[None, :] - ig.center[:, 0:1], yc[None, :] - ig.center[:, 1:2]  # [M, K]
    c, s = torch.cos(ig.yaw)[:, None], torch.sin(ig.yaw)[:, None]
    along, across = dx * c + dy * s, -dx * s + dy * c
    half = grid.out_cell / 2
    inside = (along.abs() <= ig.size[:, 0:1] / 2 + half) & (across.abs() <= ig.size[:, 1:2] / 2 + half)
    return inside.any(dim=0).view(nx, ny)


def build_targets(
    boxes: Boxes, grid: BEVGrid, num_classes: int, min_overlap: float = 0.1, min_radius: int = 2, ignore: bool = True
) -> Targets:
    """Heatmaps, regression maps and positive mask of ``boxes`` on ``grid``'s output maps.

    Args:
        boxes: N boxes in the LiDAR frame (labels in [0, num_classes) or ``IGNORE``).
        grid: the BEV grid; targets live on ``grid.out_shape`` (NXo, NYo) with cell ``grid.out_cell``.
        num_classes: C, heatmap channels.
        min_overlap: IoU threshold of ``gaussian_radius``.
        min_radius: smallest Gaussian radius (output cells).
        ignore: mark the cells of ``IGNORE`` boxes (``Targets.ignore``); False: they are background.

    Returns:
        Targets with heatmap (Tensor[C, NXo, NYo]), regression (Tensor[3, NXo, NYo]: dx, dy, s in m),
        positive (Tensor[NXo, NYo], bool), num_outside and ignore; on the boxes' device, float32.
    """
    _check_boxes(boxes, num_classes)
    ignored = ignore_cells(boxes, grid) if ignore else None
    nx, ny = grid.out_shape
    dev = boxes.center.device
    heatmap = torch.zeros(num_classes * nx * ny, dtype=torch.float32, device=dev)
    regression = torch.zeros(3, nx * ny, dtype=torch.float32, device=dev)
    positive = torch.zeros(nx * ny, dtype=torch.bool, device=dev)

    cls = boxes.label != IGNORE
    inside = grid.inside(boxes.center[:, :2])
    num_outside = int((cls & ~inside).sum())
    b = boxes.select(cls & inside)
    if len(b) == 0:
        return _targets(heatmap, regression, positive, num_classes, grid, num_outside, ignored)

    ix, iy = grid.cell_index(b.center[:, :2], out=True)
    ix, iy = ix.clamp(0, nx - 1), iy.clamp(0, ny - 1)  # float rounding at the far edges
    cell = grid.out_cell
    radius = gaussian_radius(b.size[:, 0] / cell, b.size[:, 1] / cell, min_overlap)
    radius = torch.floor(radius).long().clamp(min=int(min_radius), max=max(nx, ny))
    sigma = (2 * radius + 1).to(torch.float32) / 6

    # Every box's Gaussian on the common (2R+1)^2 window of offsets, masked to its own radius.
    R = int(radius.max())
    off = torch.arange(-R, R + 1, device=dev)
    di, dj = torch.meshgrid(off, off, indexing="ij")
    di, dj = di.reshape(1, -1), dj.reshape(1, -1)  # [1, K]
    gx, gy = ix[:, None] + di, iy[:, None] + dj  # [N, K]
    r = radius[:, None]
    valid = (di.abs() <= r) & (dj.abs() <= r) & (gx >= 0) & (gx < nx) & (gy >= 0) & (gy < ny)
    value = torch.exp(-(di**2 + dj**2).to(torch.float32) / (2 * sigma[:, None] ** 2))
    flat = (b.label[:, None] * nx + gx) * ny + gy
    heatmap.scatter_reduce_(0, flat[valid], value[valid], reduce="amax")

    # Regression: one object per cell, the one nearest to the cell centre (then lowest index).
    xc, yc = grid.cell_center(ix, iy, out=True)
    dx, dy = xc - b.center[:, 0], yc - b.center[:, 1]
    dist = torch.hypot(dx, dy)
    c = ix * ny + iy
    # Box m beats box n in their shared cell when nearer, or as near with a lower index: [N, N].
    order = torch.arange(len(b), device=dev)
    beats = (dist[None, :] < dist[:, None]) | ((dist[None, :] == dist[:, None]) & (order[None, :] < order[:, None]))
    win = ~((c[None, :] == c[:, None]) & beats).any(dim=1)
    regression[:, c[win]] = torch.stack([dx, dy, b.diagonal], dim=0)[:, win]
    positive[c] = True
    return _targets(heatmap, regression, positive, num_classes, grid, num_outside, ignored)


def _targets(heatmap: Tensor, regression: Tensor, positive: Tensor, c: int, grid: BEVGrid, num_outside: int,
             ignore: Tensor | None) -> Targets:
    """Flat maps reshaped to [C, NXo, NYo], [3, NXo, NYo] and [NXo, NYo]."""
    nx, ny = grid.out_shape
    return Targets(heatmap.view(c, nx, ny), regression.view(3, nx, ny), positive.view(nx, ny), num_outside, ignore)


class TargetBuilder:
    """``Boxes -> Targets`` on a fixed grid (see ``build_targets``).

    Args:
        grid: a ``BEVGrid`` or its arguments (a mapping with x_range, y_range, cell, out_stride;
            other keys, such as a voxelizer config's, are ignored); default: the paper's grid.
        num_classes: heatmap channels (3: Car, Pedestrian, Cyclist).
        min_overlap: IoU threshold of ``gaussian_radius``.
        min_radius: smallest Gaussian radius (output cells).
        ignore: mark the cells of ``IGNORE`` boxes, where the heatmap loss asks for nothing.
    """

    def __init__(
        self,
        grid: BEVGrid | Mapping[str, Any] | None = None,
        num_classes: int = 3,
        min_overlap: float = 0.1,
        min_radius: int = 2,
        ignore: bool = True,
    ) -> None:
        if grid is None:
            grid = BEVGrid()
        elif not isinstance(grid, BEVGrid):
            names = {f.name for f in dataclasses.fields(BEVGrid)}
            grid = BEVGrid(**{k: v for k, v in dict(grid).items() if k in names})
        if int(num_classes) < 1:
            raise ConfigError(f"targets option num_classes must be >= 1, got {num_classes}")
        if not 0.0 < float(min_overlap) < 1.0:
            raise ConfigError(f"targets option min_overlap must be in (0, 1), got {min_overlap}")
        if int(min_radius) < 0:
            raise ConfigError(f"targets option min_radius must be >= 0, got {min_radius}")
        self.grid = grid
        self.num_classes = int(num_classes)
        self.min_overlap = float(min_overlap)
        self.min_radius = int(min_radius)
        self.ignore = bool(ignore)

    def __call__(self, boxes: Boxes) -> Targets:
        return build_targets(boxes, self.grid, self.num_classes, self.min_overlap, self.min_radius, self.ignore)

    def __repr__(self) -> str:
        return (
            f"TargetBuilder(grid={self.grid}, num_classes={self.num_classes}, "
            f"min_overlap={self.min_overlap}, min_radius={self.min_radius}, ignore={self.ignore})"
        )
