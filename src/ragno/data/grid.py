"""The BEV grid: search space, input cells and output cells (PAPER.md "Frames and grid")."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ragno.errors import ConfigError


@dataclass(frozen=True)
class BEVGrid:
    """Column-voxel grid over ``x in [x_min, x_max)``, ``y in [y_min, y_max)``.

    Args:
        x_range: (x_min, x_max) in metres, default (0, 50).
        y_range: (y_min, y_max) in metres, default (-25, 25).
        cell: input cell side in metres (0.0625 -> 800 x 800).
        out_stride: output map stride in input cells (4 -> 0.25 m, 200 x 200).
    """

    x_range: tuple[float, float] = (0.0, 50.0)
    y_range: tuple[float, float] = (-25.0, 25.0)
    cell: float = 0.0625
    out_stride: int = 4

    def __post_init__(self) -> None:
        object.__setattr__(self, "x_range", tuple(float(v) for v in self.x_range))
        object.__setattr__(self, "y_range", tuple(float(v) for v in self.y_range))
        if not (self.x_range[1] > self.x_range[0] and self.y_range[1] > self.y_range[0]):
            raise ConfigError(f"grid ranges must be increasing, got x {self.x_range} y {self.y_range}")
        if self.cell <= 0 or self.out_stride < 1:
            raise ConfigError(f"grid cell must be > 0 and out_stride >= 1, got {self.cell}, {self.out_stride}")
        if self.nx % self.out_stride or self.ny % self.out_stride:
            raise ConfigError(f"grid {self.nx} x {self.ny} is not divisible by out_stride {self.out_stride}")

    @property
    def nx(self) -> int:
        return int(math.floor((self.x_range[1] - self.x_range[0]) / self.cell + 1e-6))

    @property
    def ny(self) -> int:
        return int(math.floor((self.y_range[1] - self.y_range[0]) / self.cell + 1e-6))

    @property
    def out_cell(self) -> float:
        return self.cell * self.out_stride

    @property
    def out_shape(self) -> tuple[int, int]:
        return self.nx // self.out_stride, self.ny // self.out_stride

    def cell_index(self, xy: Tensor, out: bool = False) -> tuple[Tensor, Tensor]:
        """Cell (ix, iy) of metric points ``xy`` (Tensor[N, >=2]); the caller checks ``inside``."""
        c = self.out_cell if out else self.cell
        ix = torch.floor((xy[:, 0] - self.x_range[0]) / c).long()
        iy = torch.floor((xy[:, 1] - self.y_range[0]) / c).long()
        return ix, iy

    def inside(self, xy: Tensor) -> Tensor:
        """Bool Tensor[N]: points within the search space."""
        x, y = xy[:, 0], xy[:, 1]
        return (x >= self.x_range[0]) & (x < self.x_range[1]) & (y >= self.y_range[0]) & (y < self.y_range[1])

    def cell_center(self, ix: Tensor, iy: Tensor, out: bool = False) -> tuple[Tensor, Tensor]:
        """Metric centre (x, y) of cells (ix, iy)."""
        c = self.out_cell if out else self.cell
        return self.x_range[0] + (ix.to(torch.float32) + 0.5) * c, self.y_range[0] + (iy.to(torch.float32) + 0.5) * c
