"""Hand-made samples for tests: a KITTI-like camera looking along the LiDAR's x axis."""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import pytest
import torch

from ragno.structures import Boxes, FrameInfo, Sample


def kitti_like_projection(width: int = 1242, height: int = 375, f: float = 720.0) -> torch.Tensor:
    """LiDAR (x fwd, y left, z up) -> pixels of a pinhole camera at the LiDAR origin looking along x."""
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    lidar_to_cam = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    return K @ lidar_to_cam


def make_sample(
    num_points: int = 2000,
    width: int = 1242,
    height: int = 375,
    boxes: Boxes | None = None,
    seed: int = 0,
    frame_id: str = "000000",
    num_layers: int = 64,
    labelled: bool = True,
) -> Sample:
    """Random points in front of the camera (x 2-48 m), a random image, the given boxes."""
    g = torch.Generator().manual_seed(seed)
    x = 2 + 46 * torch.rand(num_points, generator=g)
    y = (torch.rand(num_points, generator=g) - 0.5) * 1.6 * x
    z = -1.7 + 3 * torch.rand(num_points, generator=g)
    points = torch.stack([x, y, z, torch.rand(num_points, generator=g)], dim=1)
    image = torch.randint(0, 256, (height, width, 3), generator=g, dtype=torch.uint8)
    if boxes is None:
        boxes = Boxes.create(
            torch.tensor([[10.0, 1.0, -0.9], [20.0, -3.0, -0.8]]),
            torch.tensor([[3.9, 1.6, 1.5], [0.8, 0.6, 1.7]]),
            torch.tensor([0.3, 0.0]),
            torch.tensor([0, 1]),
            names=("Car", "Pedestrian"),
        )
    return Sample(
        points=points,
        layer=torch.randint(0, num_layers, (num_points,), generator=g),
        num_layers=num_layers,
        image=image,
        lidar_to_image=kitti_like_projection(width, height),
        boxes=boxes if labelled else Boxes.empty(),
        dontcare=torch.zeros(0, 4),
        has_labels=labelled,
        info=FrameInfo(dataset="test", frame_id=frame_id, image_size=(height, width)),
    )


class FakeReader:
    """A reader of ``make_sample`` frames with varying image sizes."""

    def __init__(self, n: int = 4, labelled: bool = True) -> None:
        self.frame_ids = [f"{i:06d}" for i in range(n)]
        self.labelled = labelled

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, i: int) -> Sample:
        w, h = (1242, 375) if i % 2 == 0 else (1224, 370)
        return make_sample(width=w, height=h, seed=i, frame_id=self.frame_ids[i], labelled=self.labelled)


def fake_datamodule(grid, n: int = 4, batch_size: int = 2, num_workers: int = 0):
    """A RagnoDataModule over ``FakeReader(n)`` (train = val) on ``grid``, field-of-view filter only."""
    from ragno.data.datamodule import RagnoDataModule
    from ragno.data.fov import FovFilter
    from ragno.data.targets import TargetBuilder
    from ragno.data.voxelize import Voxelizer

    reader = FakeReader(n)
    return RagnoDataModule(
        train_reader=lambda: reader,
        val_reader=lambda: reader,
        train_stages=[FovFilter()],
        eval_stages=[FovFilter()],
        voxelize=Voxelizer(x_range=grid.x_range, y_range=grid.y_range, cell=grid.cell, out_stride=grid.out_stride),
        targets=TargetBuilder(grid, num_classes=3),
        batch_size=batch_size,
        num_workers=num_workers,
    )


def all_kitti_frames_split(root, tmp) -> str:
    """A split file (in ``tmp``) listing every frame under ``root/training/velodyne``, for real-data tests;
    skips the test when there is none (a folder of testing scans only has no labelled frames)."""
    frames = sorted(p.stem for p in (root / "training" / "velodyne").glob("*.bin"))
    if not frames:
        pytest.skip(f"no labelled KITTI frames: {root}/training/velodyne holds no scan")
    return write_split_file(tmp / "all.txt", frames)


# --- real KITTI data of any valid kind: full scans or camera-view crops, any number of frames ----


def write_split_file(path: Path, frame_ids: Sequence[str]) -> str:
    """An ImageSets-style split file at ``path`` (one frame id a line; a repeated id is read as a
    repeated frame by ``KittiReader``); returns its path as a ``split=`` value."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(frame_ids) + "\n")
    return str(path)


def labelled_kitti_frames(root: Path) -> list[str]:
    """Ids of the frames of ``root/training`` that have a scan and a label file, sorted."""
    d = root / "training"
    return sorted(p.stem for p in (d / "velodyne").glob("*.bin") if (d / "label_2" / f"{p.stem}.txt").is_file())


def repeated_split(path: Path, frame_ids: Sequence[str], n: int) -> str:
    """A split file of exactly ``n`` ids cycling through ``frame_ids`` (repetitions when there are
    fewer), for a test that needs ``n`` frames whatever the folder holds."""
    assert frame_ids, "no frames to repeat"
    return write_split_file(path, [frame_ids[i % len(frame_ids)] for i in range(n)])


def load_scan(path: Path) -> torch.Tensor:
    """A KITTI velodyne file as Tensor[P, 4] float32 (x, y, z, reflectance), in storage order."""
    return torch.from_numpy(np.fromfile(path, dtype=np.float32).reshape(-1, 4))


#: More one-degree azimuth bins than a camera-view crop can fill (see ``is_full_scan``).
FULL_SCAN_MIN_AZIMUTH_DEG = 180


def azimuth_coverage_deg(points: torch.Tensor) -> int:
    """How many of the 360 one-degree bins of azimuth ``atan2(y, x)`` around the LiDAR hold a point."""
    az = torch.rad2deg(torch.atan2(points[:, 1].double(), points[:, 0].double()))
    bins = torch.floor(az + 180.0).long().clamp(0, 359)
    return int((torch.bincount(bins, minlength=360) > 0).sum())


def is_full_scan(points: torch.Tensor) -> bool:
    """Whether a KITTI scan is a full 360-degree sweep, not a camera-view crop, from its points alone.

    Rule: a full scan fills more than ``FULL_SCAN_MIN_AZIMUTH_DEG`` = 180 of the 360 one-degree
    azimuth bins. A spinning LiDAR returns points all round (the lower lasers always hit the ground
    near the car): the six sample scans fill all 360. A camera-view crop (OpenPCDet's
    ``velodyne_reduced``: only the points in front of the camera that project into image_2) fills
    only the camera's horizontal field of view, about 82 degrees for KITTI's image_2 (81-83 bins
    measured), and never 180: every kept point lies in front of the camera, which sits ahead of the
    LiDAR, so its azimuth is within (-90, 90) degrees. Never decided from a frame's name or folder.
    """
    return azimuth_coverage_deg(points) > FULL_SCAN_MIN_AZIMUTH_DEG


def laser_rows_error(points: torch.Tensor, layer: torch.Tensor, num_layers: int = 64) -> str | None:
    """What is wrong with the laser rows ``layer`` (Tensor[P] long, 0 = top laser) of a KITTI scan,
    or None, judged as a full scan or a camera-view crop by ``is_full_scan``.

    * full scan: exactly ``num_layers`` rows 0..L-1, each holding points;
    * camera-view crop: rows 0..n-1 with n <= L, each holding points: the top laser present and no
      row missing below it (the image's lower edge cuts off the lowest lasers, which hit the ground
      below the camera's view: 46 of 64 rows on the sample frames' crops), never one in between;
    * both: the rows' mean elevations (seen from the LiDAR origin) strictly decrease with the row.
    """
    if layer.numel() == 0:
        return "no points"
    full = is_full_scan(points)
    kind = "full scan" if full else "camera-view crop"
    lo, hi = int(layer.min()), int(layer.max())
    count = torch.bincount(layer.clamp(min=0), minlength=num_layers)
    if lo != 0 or hi >= num_layers or bool((count[: hi + 1] == 0).any()):
        return f"{kind}: rows {lo}..{hi} with {layer.unique().numel()} non-empty, not rows 0..n-1 of the {num_layers}"
    if full and hi != num_layers - 1:
        return f"full scan with {hi + 1} rows, not {num_layers}"
    p = points[:, :3].double()
    elev = torch.atan2(p[:, 2], torch.hypot(p[:, 0], p[:, 1]))
    n = hi + 1
    mean = torch.zeros(n, dtype=torch.float64).index_add_(0, layer, elev) / count[:n]
    if not bool((mean[1:] < mean[:-1]).all()):
        bad = int(torch.nonzero(mean[1:] >= mean[:-1])[0]) + 1
        return f"{kind}: row {bad} is not below row {bad - 1} (mean elevation {mean[bad]:.4f} >= {mean[bad - 1]:.4f} rad)"
    return None


def camera_view_mask(points: torch.Tensor, lidar_to_image: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Bool Tensor[P]: the points a camera-view crop keeps (OpenPCDet's ``velodyne_reduced`` rule):
    in front of the camera (depth > 0) and projecting inside the image, ``[0, W) x [0, H)``."""
    h = points[:, :3].double() @ lidar_to_image[:, :3].double().T + lidar_to_image[:, 3].double()
    depth = h[:, 2]
    u, v = h[:, 0] / depth.clamp(min=1e-9), h[:, 1] / depth.clamp(min=1e-9)
    return (depth > 0) & (u >= 0) & (u < image_hw[1]) & (v >= 0) & (v < image_hw[0])


def _clip_label_text(text: str, image_hw: tuple[int, int]) -> str:
    """KITTI label lines with their 2D boxes clipped to a cropped image; a line whose box leaves it is dropped."""
    h, w = image_hw
    lines = []
    for line in text.splitlines():
        f = line.split()
        if len(f) < 15:
            continue
        u1, v1, u2, v2 = (float(x) for x in f[4:8])
        u1, u2 = min(max(u1, 0.0), w - 1.0), min(max(u2, 0.0), w - 1.0)  # inclusive pixel coordinates
        v1, v2 = min(max(v1, 0.0), h - 1.0), min(max(v2, 0.0), h - 1.0)
        if u2 > u1 and v2 > v1:
            lines.append(" ".join([*f[:4], *(f"{x:.2f}" for x in (u1, v1, u2, v2)), *f[8:]]))
    return "\n".join(lines) + "\n"


def write_camera_view_kitti(
    src: Path,
    dst: Path,
    frames: Sequence[tuple[str, str]],
    image_hw: Mapping[str, tuple[int, int]] | None = None,
) -> dict[tuple[str, str], torch.Tensor]:
    """Write the KITTI frames ``(subset, frame_id)`` of ``src`` into the KITTI folder ``dst`` as
    camera-view crops (``camera_view_mask`` with the frame's own calibration and image_2): velodyne
    (the kept points, in their scan order), image_2, calib and label_2 (when labelled).

    Args:
        image_hw: per frame id, a smaller (height, width) to crop image_2 to by dropping right and
            bottom pixels, which keeps the calibration valid (a pixel keeps its coordinates); its
            label 2D boxes are clipped to the cropped image.

    Returns:
        The kept-point mask (over the source scan's points) of each ``(subset, frame_id)``.
    """
    from ragno.data.kitti import parse_calib

    kept = {}
    for subset, fid in frames:
        s, d = src / subset, dst / subset
        for sub in ("velodyne", "image_2", "calib", "label_2"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        image = cv2.imread(str(s / "image_2" / f"{fid}.png"), cv2.IMREAD_UNCHANGED)
        assert image is not None, s / "image_2" / f"{fid}.png"
        hw = tuple(image_hw.get(fid, image.shape[:2])) if image_hw else image.shape[:2]
        assert hw[0] <= image.shape[0] and hw[1] <= image.shape[1], (fid, hw, image.shape)
        cv2.imwrite(str(d / "image_2" / f"{fid}.png"), image[: hw[0], : hw[1]])
        shutil.copyfile(s / "calib" / f"{fid}.txt", d / "calib" / f"{fid}.txt")
        points = load_scan(s / "velodyne" / f"{fid}.bin")
        mask = camera_view_mask(points, parse_calib(s / "calib" / f"{fid}.txt").lidar_to_image("image_2"), hw)
        points[mask].numpy().tofile(d / "velodyne" / f"{fid}.bin")
        label = s / "label_2" / f"{fid}.txt"
        if label.is_file():
            text = label.read_text()
            (d / "label_2" / f"{fid}.txt").write_text(text if hw == image.shape[:2] else _clip_label_text(text, hw))
        kept[(subset, fid)] = mask
    for subset in {sub for sub, _ in frames}:
        if not any((dst / subset / "label_2").iterdir()):
            (dst / subset / "label_2").rmdir()  # an unlabelled subset has no label_2 folder
    return kept


def expected_layer_count(points: torch.Tensor, num_layers: int = 64) -> int:
    """The number of laser rows a KITTI scan really holds, from its points: on a full scan
    (``is_full_scan``) the rows of its scan order, which must be ``num_layers`` plausible rows; on a
    camera-view crop, whose order rows break, the lasers its points lie on by elevation."""
    from ragno.data.layers import layers_from_elevation, layers_from_order, rows_are_plausible

    if is_full_scan(points):
        rows = layers_from_order(points)
        assert rows_are_plausible(points, rows, num_layers), "a full scan whose scan order gives no plausible rows"
        return int(rows.max()) + 1
    return int(layers_from_elevation(points, num_layers).unique().numel())


def kitti_split_overrides(root: Path, tmp: Path, train: int, val: int, distinct_val: bool = False) -> list[str]:
    """``data.splits.train`` / ``data.splits.val`` overrides naming split files (in ``tmp``) of
    exactly ``train`` and ``val`` frames, cycling through the labelled frames found
    (``repeated_split``), so that a test's batch and step counts hold whatever number of frames the
    folder has. Skips the test when there is no labelled frame, or (``distinct_val``) fewer than
    ``val`` distinct ones."""
    frames = labelled_kitti_frames(root)
    if not frames:
        pytest.skip(f"no labelled KITTI frame under {root}/training")
    if distinct_val and len(frames) < val:
        pytest.skip(f"{len(frames)} labelled KITTI frame(s) under {root}/training: the test needs {val} different validation frames")
    return [
        f"data.splits.train={repeated_split(tmp / 'splits' / 'train_frames.txt', frames, train)}",
        f"data.splits.val={repeated_split(tmp / 'splits' / 'val_frames.txt', frames, val)}",
    ]


class Kill(L.Callback):
    """Simulates a kill: raises after optimiser step ``at`` (before that step's checkpoint)."""

    def __init__(self, at: int) -> None:
        self.at = at

    def on_train_batch_end(self, trainer, *args) -> None:
        if trainer.global_step >= self.at:
            raise RuntimeError("killed")


def group_rows(out: Path, group: str) -> list[dict]:
    """The rows of every run and seed that a ``ragno study`` evaluation group scored (``<out>/evals/<group>/<run>/seed<k>``)."""
    return [r for f in sorted((out / "evals" / group).glob("*/seed*/eval.json")) for r in json.loads(f.read_text())["rows"]]
