"""Pictures for people: points on the image, bird's-eye views with boxes (OpenCV, RGB uint8 arrays)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from ragno.data.grid import BEVGrid
from ragno.geometry import box_corners
from ragno.structures import IGNORE, Boxes, Sample, Voxels

#: RGB colour of each class index (Car, Pedestrian, Cyclist, then more); IGNORE boxes are grey.
CLASS_COLORS = [(255, 80, 40), (40, 200, 255), (255, 220, 0), (180, 80, 255), (80, 255, 120)]
IGNORE_COLOR = (150, 150, 150)


def class_color(label: int) -> tuple[int, int, int]:
    return IGNORE_COLOR if label == IGNORE else CLASS_COLORS[label % len(CLASS_COLORS)]


def colormap(values: Tensor, vmin: float, vmax: float) -> np.ndarray:
    """RGB colours (np.uint8[N, 3]) of ``values`` on the turbo colour map over [vmin, vmax]."""
    v = values.detach().cpu().to(torch.float32).numpy()
    t = np.clip((v - vmin) / max(vmax - vmin, 1e-9), 0, 1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    return lut[(t * 255).astype(np.int64)]


def draw_points(image: Tensor | np.ndarray, uv: Tensor, colors: np.ndarray, radius: int = 2) -> np.ndarray:
    """The image (RGB uint8 [H, W, 3]) with a filled dot at each pixel ``uv`` (Tensor[N, 2])."""
    canvas = np.ascontiguousarray(image.cpu().numpy() if isinstance(image, Tensor) else image).copy()
    pts = uv.detach().cpu().numpy().astype(np.int32)
    for (u, v), c in zip(pts, colors):  # drawing only: one call per dot
        cv2.circle(canvas, (int(u), int(v)), radius, tuple(int(x) for x in c), -1, lineType=cv2.LINE_AA)
    return canvas


def main_point_layers(points_layer: Tensor, voxels: Voxels, points: Tensor) -> Tensor:
    """Layer of each voxel's main point, Tensor[V] (the point of the voxel equal to its main point)."""
    v = voxels.point_voxel
    inside = v >= 0
    idx = torch.arange(points.shape[0])[inside]
    is_main = (points[inside, :3] == voxels.main_point[v[inside]]).all(dim=1)
    out = torch.full((len(voxels),), -1, dtype=torch.long)
    out[v[inside][is_main]] = points_layer[idx[is_main]]
    return out


class BEVCanvas:
    """Bird's-eye view canvas over a grid: x (forward) up, y (left) to the left.

    Args:
        grid: the search space drawn. px_per_m: scale.
    """

    def __init__(self, grid: BEVGrid, px_per_m: float = 12.0) -> None:
        self.grid = grid
        self.s = px_per_m
        self.h = int(round((grid.x_range[1] - grid.x_range[0]) * px_per_m))
        self.w = int(round((grid.y_range[1] - grid.y_range[0]) * px_per_m))
        self.image = np.full((self.h, self.w, 3), 25, dtype=np.uint8)
        for r in range(10, int(grid.x_range[1] - grid.x_range[0]), 10):  # 10 m rings of the ruler
            y = self.h - int(r * self.s)
            cv2.line(self.image, (0, y), (self.w, y), (55, 55, 55), 1)
            cv2.putText(self.image, f"{r + grid.x_range[0]:.0f} m", (4, y - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (120, 120, 120), 1)

    def to_px(self, xy: Tensor) -> np.ndarray:
        """Canvas pixels (col, row) of metric points, np.float32[N, 2]."""
        xy = xy.detach().cpu().to(torch.float32)
        col = (self.grid.y_range[1] - xy[:, 1]) * self.s
        row = (self.grid.x_range[1] - xy[:, 0]) * self.s
        return torch.stack([col, row], dim=1).numpy()

    def points(self, xyz: Tensor, colors: np.ndarray | None = None) -> None:
        """One canvas pixel per point, coloured by height unless ``colors`` (np.uint8[N, 3]) is given."""
        if colors is None:
            colors = colormap(xyz[:, 2], -2.5, 1.5)
        px = self.to_px(xyz).astype(np.int64)
        ok = (px[:, 0] >= 0) & (px[:, 0] < self.w) & (px[:, 1] >= 0) & (px[:, 1] < self.h)
        self.image[px[ok, 1], px[ok, 0]] = colors[ok]

    def boxes(self, boxes: Boxes, thickness: int = 2, squares: bool = True) -> None:
        """Rotated footprints, and (thin) the axis-aligned squares of side sqrt(w^2 + l^2) around them."""
        if len(boxes) == 0:
            return
        corners = box_corners(boxes.center, boxes.size, boxes.yaw)[:, :4, :2]
        side = boxes.diagonal
        for i in range(len(boxes)):  # drawing only: one polygon per box
            c = class_color(int(boxes.label[i]))
            poly = self.to_px(corners[i]).astype(np.int32)
            cv2.polylines(self.image, [poly], True, c, thickness, lineType=cv2.LINE_AA)
            front = self.to_px(corners[i, [0, 3]].mean(0, keepdim=True)).astype(np.int32)[0]
            centre = self.to_px(boxes.center[i : i + 1, :2]).astype(np.int32)[0]
            cv2.line(self.image, tuple(int(v) for v in centre), tuple(int(v) for v in front), c, 1)
            if squares:
                half = float(side[i]) / 2
                x, y = float(boxes.center[i, 0]), float(boxes.center[i, 1])
                sq = self.to_px(torch.tensor([[x + half, y + half], [x - half, y - half]])).astype(np.int32)
                cv2.rectangle(self.image, tuple(int(v) for v in sq[0]), tuple(int(v) for v in sq[1]), c, 1)


def label_image(image: np.ndarray, text: str) -> np.ndarray:
    """A copy of ``image`` with ``text`` on a dark band at the top left."""
    out = image.copy()
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)
    cv2.rectangle(out, (0, 0), (tw + 10, th + 10), (0, 0, 0), -1)
    cv2.putText(out, text, (5, th + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def legend(image: np.ndarray, classes: tuple[str, ...]) -> np.ndarray:
    """A copy of ``image`` with one coloured entry per class (and "ignore") at the bottom left."""
    out = image.copy()
    x, y = 8, out.shape[0] - 10
    for name, color in [*((c, class_color(k)) for k, c in enumerate(classes)), ("ignore", IGNORE_COLOR)]:
        (tw, th), _ = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.rectangle(out, (x, y - th), (x + 12, y), color, -1)
        cv2.putText(out, name, (x + 16, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
        x += tw + 34
    return out


def inspect_picture(sample: Sample, voxels: Voxels, grid: BEVGrid, classes: tuple[str, ...]) -> np.ndarray:
    """The image with each voxel's main point coloured by its laser layer, above the BEV with boxes."""
    layers = main_point_layers(sample.layer, voxels, sample.points)
    colors = colormap(layers, 0, max(sample.num_layers - 1, 1))
    top = draw_points(sample.image, voxels.main_pixel, colors, radius=2)
    for i in range(len(sample.boxes)):
        b = sample.boxes.box2d[i]
        if torch.isfinite(b).all():
            cv2.rectangle(top, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])), class_color(int(sample.boxes.label[i])), 1)
    top = label_image(top, f"{sample.info.frame_id}: {len(voxels)} main points by layer (0 = top)")
    bev = BEVCanvas(grid, px_per_m=16.0)
    bev.points(sample.points)
    bev.boxes(sample.boxes)
    bev_img = label_image(bev.image, f"BEV: {sample.points.shape[0]} points coloured by height; boxes and their squares")
    bev_img = legend(bev_img, classes)
    # Same width for both panels.
    scale = bev_img.shape[1] / top.shape[1]
    top = cv2.resize(top, (bev_img.shape[1], int(round(top.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    return np.concatenate([top, bev_img], axis=0)


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB uint8 picture atomically (temporary name, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    if not cv2.imwrite(str(tmp), np.ascontiguousarray(image[:, :, ::-1])):
        raise OSError(f"{path}: could not write PNG")
    tmp.replace(path)
    return path
