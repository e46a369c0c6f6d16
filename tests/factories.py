"""Hand-made samples for tests: a KITTI-like camera looking along the LiDAR's x axis."""

from __future__ import annotations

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
    """A split file (in ``tmp``) listing every frame under ``root/training/velodyne``, for real-data tests."""
    frames = sorted(p.stem for p in (root / "training" / "velodyne").glob("*.bin"))
    assert frames, f"no frames under {root}/training/velodyne"
    split = tmp / "all.txt"
    split.write_text("\n".join(frames) + "\n")
    return str(split)
