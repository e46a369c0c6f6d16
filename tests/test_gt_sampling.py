"""Ground-truth sampling: the bank, the pasting, its configuration, and every real nuScenes sample."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

from ragno.data.build import build_sampling, train_stages
from ragno.data.fov import FovFilter
from ragno.data.gt_sampling import GTSampling, build_bank, object_points
from ragno.errors import ConfigError, DataError
from ragno.geometry import in_image, points_in_boxes, project
from ragno.structures import IGNORE, Boxes

from conftest import tiny_data_overrides
from factories import make_sample

CLASSES = ("Car", "Pedestrian", "Cyclist")


def object_sample(seed: int = 0, frame_id: str = "000000", num_layers: int = 64):
    """A random scan (x 2-48 m) with 400 extra points inside each of a car, a pedestrian and an IGNORE box."""
    boxes = Boxes.create(
        torch.tensor([[12.0, 2.0, -0.9], [20.0, -3.0, -0.8], [30.0, 4.0, -0.5]]),
        torch.tensor([[3.9, 1.6, 1.5], [0.8, 0.6, 1.7], [8.0, 2.5, 3.0]]),
        torch.tensor([0.3, 0.0, 0.0]),
        torch.tensor([0, 1, IGNORE]),
        names=("Car", "Pedestrian", "Truck"),
    )
    s = FovFilter()(make_sample(num_points=3000, boxes=boxes, seed=seed, frame_id=frame_id, num_layers=num_layers))
    g = torch.Generator().manual_seed(100 + seed)
    inner = []
    for k in range(3):
        local = (torch.rand(400, 3, generator=g) - 0.5) * boxes.size[k] * 0.9
        c, sn = math.cos(float(boxes.yaw[k])), math.sin(float(boxes.yaw[k]))
        xy = torch.stack([c * local[:, 0] - sn * local[:, 1], sn * local[:, 0] + c * local[:, 1]], 1)
        inner.append(torch.cat([xy + boxes.center[k, :2], local[:, 2:] + boxes.center[k, 2:], torch.rand(400, 1, generator=g)], 1))
    pts = torch.cat([s.points, *inner])
    layer = torch.cat([s.layer, torch.randint(0, num_layers, (1200,), generator=g)])
    return s.replace(points=pts, layer=layer)


def squares_overlap(center_a, side_a, center_b, side_b) -> torch.Tensor:
    d = (center_a[:, None, :2] - center_b[None, :, :2]).abs()
    return (d < ((side_a[:, None] + side_b[None, :]) / 2)[..., None]).all(-1)


def test_object_points_assigns_each_point_to_its_class_box() -> None:
    s = object_sample()
    idx, box = object_points(s)
    inside = points_in_boxes(s.points, s.boxes.center, s.boxes.size, s.boxes.yaw)
    assert torch.equal(torch.sort(idx[box == 0]).values, torch.nonzero(inside[0]).flatten())
    assert torch.equal(torch.sort(idx[box == 1]).values, torch.nonzero(inside[1] & ~inside[0]).flatten())
    assert not bool((box == 2).any())  # IGNORE boxes take no points
    assert bool((box[1:] >= box[:-1]).all())  # sorted by box


def test_bank_keeps_class_boxes_with_enough_points() -> None:
    samples = [object_sample(seed=k, frame_id=f"{k:06d}") for k in range(3)]
    bank = build_bank(samples, CLASSES, min_points=5)
    assert len(bank) == 6 and bank.counts() == {"Car": 3, "Pedestrian": 3, "Cyclist": 0}
    assert bank.names == ("Car", "Pedestrian") * 3
    for k in range(len(bank)):  # every object's points lie in its own box
        pts = bank.points[bank.offsets[k]:bank.offsets[k + 1]]
        assert pts.shape[0] >= 400
        assert bool(points_in_boxes(pts, bank.center[k:k + 1], bank.size[k:k + 1], bank.yaw[k:k + 1]).all())
    assert int(bank.offsets[-1]) == bank.points.shape[0] == bank.layer.shape[0]
    few = build_bank(samples, CLASSES, min_points=10_000)
    assert len(few) == 0 and few.points.shape == (0, 4)
    with pytest.raises(ConfigError, match="sampling.min_points must be >= 1"):
        build_bank(samples, CLASSES, min_points=0)
    with pytest.raises(DataError, match="a 32-layer scan among 64-layer ones"):
        build_bank([samples[0], object_sample(num_layers=32)], CLASSES)
    with pytest.raises(DataError, match="no sample to take objects from"):
        build_bank([], CLASSES)


def test_pasted_objects_keep_range_height_and_shape_and_collide_with_nothing() -> None:
    bank = build_bank([object_sample(seed=k, frame_id=f"{k:06d}") for k in range(4)], CLASSES)
    target = FovFilter()(make_sample(num_points=4000, seed=9))  # a car and a pedestrian
    stage = GTSampling(bank, {"Car": 6, "Pedestrian": 4}, margin=0.5)
    pasted = 0
    for seed in range(20):
        out = stage(target, torch.Generator().manual_seed(seed))
        assert torch.equal(out.boxes.center[:2], target.boxes.center)  # the sample's own boxes first, unchanged
        new = out.boxes.select(torch.arange(2, len(out.boxes)))
        pasted += len(new)
        assert int((out.boxes.label == 0).sum()) <= 6 and int((out.boxes.label == 1).sum()) <= 4
        assert bool(torch.isnan(new.box2d).all()) and set(new.names) <= {"Car", "Pedestrian"}
        # Each pasted box is a bank box turned about z: the same range, height, size and yaw relative to its ray.
        rng = torch.linalg.norm(new.center[:, :2], dim=1)
        match = (rng[:, None] - torch.linalg.norm(bank.center[:, :2], dim=1)[None]).abs() < 1e-3
        assert bool(match.any(dim=1).all())
        k = match.float().argmax(dim=1)
        assert torch.allclose(new.center[:, 2], bank.center[k, 2]) and torch.equal(new.size, bank.size[k])
        rel = lambda c, yaw: torch.remainder(yaw - torch.atan2(c[:, 1], c[:, 0]), 2 * math.pi)  # noqa: E731
        d = (rel(new.center, new.yaw) - rel(bank.center[k], bank.yaw[k])).abs()
        assert bool((torch.minimum(d, 2 * math.pi - d) < 1e-4).all())
        # Inside the image, and no two squares (diagonal + margin) overlap.
        assert bool(in_image(*project(new.center, out.lidar_to_image), out.image_hw).all())
        side = out.boxes.diagonal + 0.5
        over = squares_overlap(out.boxes.center, side, out.boxes.center, side)
        assert not bool((over & ~torch.eye(len(out.boxes), dtype=torch.bool)).any())
        # The scene's points inside pasted boxes are gone (counted); the pasted points are inside them and visible.
        n_scene = target.points.shape[0] - out.dropped.get("gt_sampling", 0)
        assert torch.equal(out.points[:n_scene], target.points[~points_in_boxes(target.points, new.center, new.size, new.yaw).any(0)])
        extra = out.points[n_scene:]
        if len(new):
            assert extra.shape[0] > 0
            assert bool(points_in_boxes(extra, new.center, new.size + 1e-3, new.yaw).any(0).all())
        assert bool(in_image(*project(out.points, out.lidar_to_image), out.image_hw).all())
        assert out.layer.shape[0] == out.points.shape[0]
    assert pasted >= 20  # about 2 of the 8 draws per sample fit beside the others


def test_sampling_fills_up_to_the_counts_and_follows_the_generator() -> None:
    bank = build_bank([object_sample(seed=k, frame_id=f"{k:06d}") for k in range(3)], CLASSES)
    s = FovFilter()(make_sample(num_points=2000, seed=3))  # 1 car, 1 pedestrian
    full = GTSampling(bank, {"Car": 1, "Pedestrian": 1})
    assert len(full.draw(s, torch.Generator())) == 0 and full(s, torch.Generator()) is s
    stage = GTSampling(bank, {"Car": 3})
    assert bank.label[stage.draw(s, torch.Generator().manual_seed(0))].tolist() == [0, 0]
    a, b = (stage(s, torch.Generator().manual_seed(5)) for _ in range(2))
    assert torch.equal(a.points, b.points) and torch.equal(a.boxes.center, b.boxes.center)
    assert GTSampling(bank, {"Car": 3}, p=0.0)(s, torch.Generator()) is s
    assert GTSampling(bank, {"Cyclist": 3})(s, torch.Generator()) is s  # no cyclist in the bank
    with pytest.raises(DataError, match="000000: a 32-layer scan, the sampling bank's objects are of a 64-layer sensor"):
        stage(make_sample(num_layers=32), torch.Generator())


@pytest.mark.parametrize("kwargs, match", [
    ({"counts": {"Truck": 2}}, "sampling.counts names classes the data does not have"),
    ({"counts": {"Car": -1}}, "sampling.counts must be >= 0"),
    ({"counts": {"Car": 1}, "p": 2.0}, "sampling.p must be a probability"),
    ({"counts": {"Car": 1}, "margin": -1.0}, "sampling.margin must be >= 0"),
])
def test_bad_options_are_refused(kwargs, match) -> None:
    bank = build_bank([object_sample()], CLASSES)
    with pytest.raises(ConfigError, match=match):
        GTSampling(bank, **kwargs)


def test_sampling_config_builds_its_bank_from_the_training_split(tiny_synthetic_root: Path) -> None:
    over = tiny_data_overrides(tiny_synthetic_root)
    with initialize_config_module("ragno.conf", version_base=None):
        none = compose("train", overrides=[*over, "model=3d_all"])
        gt = compose("train", overrides=[*over, "model=3d_all", "sampling=gt", "sampling.min_points=1"])
    assert build_sampling(none) is None and not any(isinstance(s, GTSampling) for s in train_stages(none))
    stages = train_stages(gt)
    assert isinstance(stages[0], FovFilter) and isinstance(stages[1], GTSampling)
    stage = stages[1]
    assert stage.counts == {"Car": 6, "Pedestrian": 4, "Cyclist": 4} and stage.margin == 0.5
    assert len(stage.bank) > 0 and stage.bank.classes == tuple(gt.data.classes)


def test_real_nuscenes_samples_take_pasted_objects(nuscenes_root: Path) -> None:
    """Every camera sample of the nuScenes folder under ``$RAGNO_REAL_DATA``: a bank of all of them, then each
    gets objects pasted that project into its image and collide with none of its boxes."""
    from ragno.data.nuscenes import NuScenesReader

    reader = NuScenesReader(nuscenes_root, min_lidar_points=1)
    samples = [FovFilter()(reader[i]) for i in range(len(reader))]
    assert samples, f"no nuScenes samples under {nuscenes_root}"
    bank = build_bank(samples, reader.classes)
    assert bank.counts()["Car"] > 0
    stage = GTSampling(bank, {"Car": 6, "Pedestrian": 4, "Cyclist": 4})
    pasted = 0
    for i, s in enumerate(samples):
        out = stage(s, torch.Generator().manual_seed(i))
        n = len(s.boxes)
        new = out.boxes.select(torch.arange(n, len(out.boxes)))
        pasted += len(new)
        assert bool(in_image(*project(out.points, out.lidar_to_image), out.image_hw).all()), s.info.frame_id
        if len(new) and n:
            assert not bool(squares_overlap(new.center, new.diagonal, s.boxes.center, s.boxes.diagonal).any()), s.info.frame_id
    assert pasted > len(samples)  # more than one object per sample on average
