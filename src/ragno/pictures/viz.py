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


# ``ragno predict`` pictures: the image with the proposal cuboids above a BEV with points, ground truth and proposals.

#: BEV scale of the prediction pictures (px per m): the 50 m search space is 800 px wide.
PREDICT_PX_PER_M = 16.0
#: Heights (px) of the title band above a prediction picture and of the legend band below it.
TITLE_HEIGHT = 30
LEGEND_HEIGHT = 54


def score_alpha(score: Tensor) -> np.ndarray:
    """Opacity of a proposal's drawing, np.float64[K]: 0.35 + 0.65 * score, so that weak ones stay visible."""
    return 0.35 + 0.65 * score.detach().cpu().double().clamp(0, 1).numpy()


def score_thickness(score: float) -> int:
    """Line width (px) of a proposal's drawing: 1, 2 from score 0.3, 3 from 0.6."""
    return 1 + int(score >= 0.3) + int(score >= 0.6)


def _blend(canvas: np.ndarray, overlay: np.ndarray, alpha: float) -> np.ndarray:
    return cv2.addWeighted(overlay, float(alpha), canvas, 1.0 - float(alpha), 0.0)


def _text(image: np.ndarray, text: str, org: tuple[int, int], color: tuple[int, int, int], scale: float = 0.45) -> None:
    """Text with a dark outline, readable on any background (in place)."""
    cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def draw_cuboids(image: np.ndarray, cuboids: Boxes, lidar_to_image: Tensor, scale: float = 1.0) -> np.ndarray:
    """A copy of ``image`` with each cuboid's edges in its class colour, opacity and width by score
    (``score_alpha``, ``score_thickness``).

    Args:
        image (np.uint8[H, W, 3]): RGB, ``scale`` times the size of the image ``lidar_to_image`` projects into.
        cuboids: K boxes (LiDAR frame) with ``label`` and ``score``; drawn weakest first.
        lidar_to_image (Tensor[3, 4]): the frame's projection (original pixels).
    """
    from ragno.evaluation.export import CUBOID_EDGES, cuboid_edges

    out = np.ascontiguousarray(image).copy()
    if len(cuboids) == 0:
        return out
    start, end, visible = cuboid_edges(cuboids, lidar_to_image)
    start = (start * scale).clamp(-1e5, 1e5).round().int().numpy()
    end = (end * scale).clamp(-1e5, 1e5).round().int().numpy()
    alpha = score_alpha(cuboids.score)
    for k in torch.argsort(cuboids.score).tolist():  # drawing only: one overlay per cuboid
        if not bool(visible[k].any()):
            continue
        color = class_color(int(cuboids.label[k]))
        width = score_thickness(float(cuboids.score[k]))
        overlay = out.copy()
        for e in range(CUBOID_EDGES.shape[0]):
            if visible[k, e]:
                cv2.line(overlay, tuple(start[k, e].tolist()), tuple(end[k, e].tolist()), color, width, cv2.LINE_AA)
        out = _blend(out, overlay, alpha[k])
    return out


def draw_image_boxes(image: np.ndarray, boxes: Boxes, scale: float = 1.0) -> np.ndarray:
    """A copy of ``image`` with the known 2D boxes (``boxes.box2d``, finite) as thin rectangles in class colours."""
    out = np.ascontiguousarray(image).copy()
    for i in range(len(boxes)):  # drawing only: one rectangle per box
        b = boxes.box2d[i]
        if torch.isfinite(b).all():
            p = (b * scale).round().int().tolist()
            cv2.rectangle(out, (p[0], p[1]), (p[2], p[3]), class_color(int(boxes.label[i])), 1, cv2.LINE_AA)
    return out


def bev_proposals(canvas: BEVCanvas, cuboids: Boxes, label_scores: bool = True) -> None:
    """The proposal squares on ``canvas`` (in place): class colour, a light fill, opacity and width by score, weakest first;
    with ``label_scores`` the score beside each square."""
    if len(cuboids) == 0:
        return
    half = cuboids.size[:, 0:1] / 2
    xy = cuboids.center[:, :2]
    corners = np.concatenate([canvas.to_px(xy + half), canvas.to_px(xy - half)], axis=1).round().astype(np.int64)  # (col, row) x 2
    alpha = score_alpha(cuboids.score)
    for k in torch.argsort(cuboids.score).tolist():  # drawing only: one overlay per square
        c = class_color(int(cuboids.label[k]))
        p = corners[k].tolist()
        fill = canvas.image.copy()
        cv2.rectangle(fill, (p[0], p[1]), (p[2], p[3]), c, -1)
        canvas.image = _blend(canvas.image, fill, 0.18 * alpha[k])
        overlay = canvas.image.copy()
        cv2.rectangle(overlay, (p[0], p[1]), (p[2], p[3]), c, score_thickness(float(cuboids.score[k])) + 1, cv2.LINE_AA)
        if label_scores:
            _text(overlay, f"{float(cuboids.score[k]):.2f}", (min(p[0], p[2]), min(p[1], p[3]) - 4), c, 0.4)
        canvas.image = _blend(canvas.image, overlay, alpha[k])


def title_band(width: int, text: str, height: int = TITLE_HEIGHT) -> np.ndarray:
    """A dark band (np.uint8[height, width, 3]) with ``text``, shrunk to fit the width."""
    band = np.full((height, width, 3), 12, dtype=np.uint8)
    size = 0.6
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, size, 1)
    while tw > width - 16 and size > 0.2:
        size *= 0.95
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, size, 1)
    cv2.putText(band, text, (8, (height + th) // 2), cv2.FONT_HERSHEY_SIMPLEX, size, (240, 240, 240), 1, cv2.LINE_AA)
    return band


def legend_band(width: int, classes: tuple[str, ...], with_gt: bool, height: int = LEGEND_HEIGHT) -> np.ndarray:
    """A dark band (np.uint8[height, width, 3]): the class colours, and how ground truth and proposals are drawn."""
    band = np.full((height, width, 3), 12, dtype=np.uint8)
    entries = [*((c, class_color(k)) for k, c in enumerate(classes)), *([("ignore", IGNORE_COLOR)] if with_gt else [])]
    x, y = 8, 22
    for name, color in entries:
        (tw, th), _ = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.rectangle(band, (x, y - th), (x + 12, y), color, -1)
        cv2.putText(band, name, (x + 16, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
        x += tw + 34
    how = "proposals: squares / cuboids, opacity and width by score" + ("; ground truth: box + thin square" if with_gt else "; no labels")
    cv2.putText(band, how, (8, y + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (200, 200, 200), 1, cv2.LINE_AA)
    return band


def predict_picture(
    sample: Sample,
    cuboids: Boxes,
    gt: Boxes | None,
    grid: BEVGrid,
    classes: tuple[str, ...],
    title: str,
) -> np.ndarray:
    """The picture of one frame's proposals (``ragno predict viz=true``), RGB np.uint8[H, W, 3].

    Layout, ``W = PREDICT_PX_PER_M`` x the grid's y extent: a title band (``TITLE_HEIGHT``); the image
    scaled to width W with the proposal cuboids (class colour, opacity by score) and the ground-truth 2D
    boxes; the BEV of the grid with the points (grey by height), the ground-truth boxes and their squares,
    the proposal squares; a legend band (``LEGEND_HEIGHT``).

    Args:
        sample: the frame as the network saw it (points after the field of view and test-time trim).
        cuboids: the proposals' cuboids (``ragno.evaluation.export.proposal_cuboids``), labels in ``classes``.
        gt: ground truth with labels in ``classes`` (``IGNORE`` drawn grey), or None for unlabelled data.
    """
    bev = BEVCanvas(grid, px_per_m=PREDICT_PX_PER_M)
    width = bev.w
    h, w = sample.image_hw
    scale = width / w
    top = cv2.resize(
        sample.image.cpu().numpy(), (width, int(round(h * scale))), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
    )
    if gt is not None:
        top = draw_image_boxes(top, gt, scale)
    top = draw_cuboids(top, cuboids, sample.lidar_to_image, scale)
    what = "proposal cuboids (opacity, width by score)" + (", ground-truth 2D boxes" if gt is not None else ", no labels")
    top = label_image(top, f"camera: {len(cuboids)} {what}")

    z = sample.points[:, 2]
    grey = np.repeat((70 + 150 * np.clip((z.cpu().float().numpy() + 2.5) / 4.0, 0, 1)).astype(np.uint8)[:, None], 3, axis=1)
    step = 1.0 / PREDICT_PX_PER_M  # 2 x 2 px per point: sparse scans stay visible
    for dx, dy in ((0.0, 0.0), (step, 0.0), (0.0, step), (step, step)):
        bev.points(sample.points[:, :3] + torch.tensor([dx, dy, 0.0]), grey)
    if gt is not None:
        bev.boxes(gt)
    bev_proposals(bev, cuboids)
    bev_img = label_image(bev.image, f"BEV: {sample.points.shape[0]} points (grey by height), {len(cuboids)} proposals")
    return np.concatenate([title_band(width, title), top, bev_img, legend_band(width, classes, gt is not None)], axis=0)
