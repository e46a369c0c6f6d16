"""Field-of-view filter and training augmentation: crop window, crop / flip / jitter consistency."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

import ragno
from ragno.data.augment import (
    Augment,
    ColorJitter,
    GlobalRotation,
    GlobalScaling,
    HorizontalFlip,
    LabelCrop,
    crop_sample,
    flip_sample,
    image_boxes,
    jitter_image,
    transform_sample,
)
from ragno.data.fov import FovFilter
from ragno.errors import ConfigError, DataError
from ragno.geometry import in_image, project
from ragno.structures import IGNORE, Boxes, FrameInfo, Sample

from factories import kitti_like_projection, make_sample

CONF = Path(ragno.__file__).parent / "conf" / "augment"


# ----------------------------------------------------------------------------------------------
# Hand-made samples
# ----------------------------------------------------------------------------------------------


def lidar_from_pixels(uvd: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """LiDAR points (Tensor[N, 3]) that project onto pixels (u, v) at camera depth d (``uvd`` [N, 3])."""
    A = P[:, :3].to(torch.float64)
    rhs = torch.stack([uvd[:, 0] * uvd[:, 2], uvd[:, 1] * uvd[:, 2], uvd[:, 2]], dim=1).to(torch.float64) - P[:, 3]
    return torch.linalg.solve(A, rhs.T).T.to(torch.float32)


def id_points(xyz: torch.Tensor) -> torch.Tensor:
    """Points whose intensity is a unique id (i / 2^k, exact in float32), to follow them through a stage."""
    n = xyz.shape[0]
    scale = 2 ** math.ceil(math.log2(max(n, 2)))
    return torch.cat([xyz, (torch.arange(n, dtype=torch.float32) / scale)[:, None]], dim=1), scale


def rotated_projection(width: int, height: int, seed: int) -> torch.Tensor:
    """A KITTI-like projection with a small random camera rotation and offset (a generic P)."""
    g = torch.Generator().manual_seed(seed)
    a = (torch.rand(3, generator=g, dtype=torch.float64) - 0.5) * 0.1
    cx, sx, cy, sy, cz, sz = a[0].cos(), a[0].sin(), a[1].cos(), a[1].sin(), a[2].cos(), a[2].sin()
    Rx = torch.tensor([[1, 0, 0], [0, cx, -sx], [0, sx, cx]], dtype=torch.float64)
    Ry = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]], dtype=torch.float64)
    Rz = torch.tensor([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]], dtype=torch.float64)
    R = torch.eye(4, dtype=torch.float64)
    R[:3, :3] = Rx @ Ry @ Rz
    R[:3, 3] = (torch.rand(3, generator=g, dtype=torch.float64) - 0.5) * 0.5
    return kitti_like_projection(width, height) @ R


def sample_with(
    points: torch.Tensor,
    P: torch.Tensor,
    hw: tuple[int, int],
    boxes: Boxes | None = None,
    dontcare: torch.Tensor | None = None,
    seed: int = 0,
) -> Sample:
    """A sample with a random-noise image (so a wrong pixel almost surely has another colour)."""
    h, w = hw
    g = torch.Generator().manual_seed(seed)
    return Sample(
        points=points,
        layer=torch.zeros(points.shape[0], dtype=torch.long),
        num_layers=64,
        image=torch.randint(0, 256, (h, w, 3), generator=g, dtype=torch.uint8),
        lidar_to_image=P,
        boxes=boxes if boxes is not None else Boxes.empty(),
        dontcare=dontcare if dontcare is not None else torch.zeros(0, 4),
        has_labels=True,
        info=FrameInfo(dataset="test", frame_id="hand"),
    )


def pixel_colours(sample: Sample) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Colour (Tensor[P, 3]) under each point's projection, its (u, v) and whether it is in the image."""
    uv, depth = project(sample.points, sample.lidar_to_image)
    inside = in_image(uv, depth, sample.image_hw)
    H, W = sample.image_hw
    i = uv[:, 0].floor().long().clamp(0, W - 1)
    j = uv[:, 1].floor().long().clamp(0, H - 1)
    return sample.image[j, i], uv, inside


def assert_same_content(before: Sample, after: Sample, edge_eps: float = 1e-4) -> int:
    """Every point of ``after`` (found by its id intensity) projects inside its image, onto the
    colour it had in ``before``. Points within ``edge_eps`` px of a pixel edge are not compared: the
    half-open pixel [i, i + 1) is not mirror-symmetric exactly on its edges, and ``project`` returns
    float32 pixels, whose rounding differs before and after a shift (295.0 -> 224.99998, seen on
    KITTI). Returns how many were left out.
    """
    scale_ids = before.points[:, 3]
    ids = torch.searchsorted(scale_ids.contiguous(), after.points[:, 3].contiguous())
    assert torch.equal(scale_ids[ids], after.points[:, 3]), "points were not followed by id"
    col_b, uv_b, in_b = pixel_colours(before.replace(points=before.points[ids], layer=before.layer[ids]))
    col_a, uv_a, in_a = pixel_colours(after)
    assert bool(in_a.all()), "a kept point projects outside the augmented image"
    assert bool(in_b.all())
    frac = uv_b - uv_b.floor()
    edge = ((frac < edge_eps) | (frac > 1 - edge_eps)).any(dim=1)
    assert torch.equal(col_a[~edge], col_b[~edge])
    return int(edge.sum())


@pytest.fixture
def hand_sample() -> Sample:
    """200 x 120 image; 6 points at chosen pixels (3 inside, 3 not), 3 boxes, 2 dontcare regions."""
    P = kitti_like_projection(200, 120, f=100.0)
    uvd = torch.tensor(
        [
            [50.5, 40.5, 10.0],  # inside
            [150.25, 100.75, 5.0],  # inside
            [10.1, 5.9, 20.0],  # inside
            [250.0, 60.0, 10.0],  # right of the image
            [100.0, -3.0, 10.0],  # above the image
            [100.0, 60.0, -5.0],  # behind the camera
        ]
    )
    points, _ = id_points(lidar_from_pixels(uvd, P))
    boxes = Boxes.create(
        lidar_from_pixels(torch.tensor([[60.0, 50.0, 10.0], [180.0, 60.0, 30.0], [20.0, 20.0, 8.0]]), P),
        torch.tensor([[3.9, 1.6, 1.5], [0.8, 0.6, 1.7], [1.8, 0.6, 1.7]]),
        torch.tensor([0.3, 0.0, -1.0]),
        torch.tensor([0, 1, IGNORE]),
        box2d=torch.tensor([[40.0, 35.0, 80.0, 65.0], [175.0, 50.0, 185.0, 70.0], [10.0, 10.0, 30.0, 30.0]]),
    )
    dontcare = torch.tensor([[0.0, 0.0, 30.0, 20.0], [190.0, 100.0, 200.0, 120.0]])
    return sample_with(points, P, (120, 200), boxes, dontcare)


# ----------------------------------------------------------------------------------------------
# Field of view
# ----------------------------------------------------------------------------------------------


def test_fov_filter_keeps_visible_points_and_counts_the_rest(hand_sample: Sample) -> None:
    out = FovFilter()(hand_sample, torch.Generator())
    assert out.points.shape[0] == 3
    assert torch.equal(out.points, hand_sample.points[:3])
    assert out.dropped == {"outside_image": 3}
    assert out is not hand_sample and hand_sample.points.shape[0] == 6  # input untouched


# ----------------------------------------------------------------------------------------------
# Crop
# ----------------------------------------------------------------------------------------------


def test_crop_sample_hand_computed(hand_sample: Sample) -> None:
    s = FovFilter()(hand_sample)
    out = crop_sample(s, 40, 30, 64, 48)  # window u in [40, 104), v in [30, 78)
    assert out.image_hw == (48, 64)
    assert torch.equal(out.image, s.image[30:78, 40:104])
    T = torch.tensor([[1.0, 0, -40], [0, 1, -30], [0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(out.lidar_to_image, T @ s.lidar_to_image)
    # Only the point at (50.5, 40.5) is inside; it now projects at (10.5, 10.5).
    assert out.points.shape[0] == 1 and out.dropped == {"outside_image": 3, "crop": 2}
    uv, _ = project(out.points, out.lidar_to_image)
    assert torch.allclose(uv, torch.tensor([[10.5, 10.5]]), atol=1e-4)
    # Car: centre inside, kept, box2d shifted (no clipping needed). Pedestrian: centre and box
    # outside -> removed. IGNORE box: centre (20, 20) outside, box2d (10..30) outside -> removed.
    assert out.boxes.label.tolist() == [0]
    assert torch.allclose(out.boxes.box2d, torch.tensor([[0.0, 5.0, 40.0, 35.0]]))
    assert out.dropped_boxes == {"crop_ignored": 0, "crop_removed": 2, "crop_dontcare": 2}
    assert out.dontcare.shape == (0, 4)


def test_crop_turns_visible_off_centre_boxes_into_ignore(hand_sample: Sample) -> None:
    out = crop_sample(hand_sample, 0, 0, 64, 48)
    # Car centre (60, 50) is outside [0, 64) x [0, 48) but its box2d (40..80, 35..65) overlaps:
    # IGNORE, clipped to the window. IGNORE box at (20, 20): inside, kept. Pedestrian: removed.
    assert out.boxes.label.tolist() == [IGNORE, IGNORE]
    assert torch.allclose(out.boxes.box2d[0], torch.tensor([40.0, 35.0, 64.0, 48.0]))
    assert out.dropped_boxes["crop_ignored"] == 1 and out.dropped_boxes["crop_removed"] == 1
    assert torch.allclose(out.dontcare, torch.tensor([[0.0, 0.0, 30.0, 20.0]]))
    assert out.dropped_boxes["crop_dontcare"] == 1


def test_crop_pads_images_smaller_than_the_window(hand_sample: Sample) -> None:
    s = FovFilter()(hand_sample)
    crop = LabelCrop(width=256, height=160)
    u0, v0, k = crop.choose_window(s, torch.Generator().manual_seed(0))
    assert (u0, v0) == (0, 0) and k in (0, 1)
    out = crop(s, torch.Generator().manual_seed(0))
    assert out.image_hw == (160, 256)
    assert torch.equal(out.image[:120, :200], s.image)
    assert int(out.image[120:].sum()) == 0 and int(out.image[:, 200:].sum()) == 0
    assert torch.equal(out.lidar_to_image, s.lidar_to_image.to(torch.float64))
    assert torch.equal(out.points, s.points) and out.dropped.get("crop") == 0


def test_crop_drops_points_that_would_fall_on_padding() -> None:
    """Without a field-of-view filter first, points beyond the image stay out of the padded patch."""
    P = kitti_like_projection(100, 80, f=100.0)
    uvd = torch.tensor([[50.0, 40.0, 10.0], [120.0, 40.0, 10.0], [50.0, 90.0, 10.0]])
    pts, _ = id_points(lidar_from_pixels(uvd, P))
    out = crop_sample(sample_with(pts, P, (80, 100)), 0, 0, 128, 128)
    assert out.points.shape[0] == 1 and out.dropped["crop"] == 2


def test_crop_rejects_a_window_outside_the_image(hand_sample: Sample) -> None:
    with pytest.raises(DataError, match="hand"):
        crop_sample(hand_sample, 200, 0, 64, 48)


def test_window_contains_the_label_and_shift_is_bounded() -> None:
    P = kitti_like_projection(1000, 600, f=500.0)
    centres = lidar_from_pixels(torch.tensor([[500.3, 300.7, 15.0]]), P)
    boxes = Boxes.create(centres, torch.tensor([[1.0, 1.0, 1.0]]), torch.zeros(1), torch.tensor([1]))
    s = sample_with(torch.zeros(0, 4), P, (600, 1000), boxes)
    w, h = 256, 128
    for max_shift in (0.0, 0.25, 0.5):
        crop = LabelCrop(width=w, height=h, max_shift=max_shift)
        offs = []
        for seed in range(200):
            u0, v0, k = crop.choose_window(s, torch.Generator().manual_seed(seed))
            assert k == 0
            assert u0 <= 500 < u0 + w and v0 <= 300 < v0 + h  # the label's pixel is inside
            offs.append((500.3 - (u0 + w / 2), 300.7 - (v0 + h / 2)))
        du, dv = torch.tensor(offs).abs().max(dim=0).values.tolist()
        assert du <= max_shift * w + 1 and dv <= max_shift * h + 1
        if max_shift == 0.0:
            assert (u0, v0) == (math.floor(500.3 - 128), math.floor(300.7 - 64))
        else:
            assert du > 0.8 * max_shift * w and dv > 0.8 * max_shift * h  # the shift really spreads


def test_window_near_the_image_edge_is_clamped_and_keeps_the_label() -> None:
    P = kitti_like_projection(1000, 600, f=500.0)
    centres = lidar_from_pixels(torch.tensor([[3.5, 595.2, 15.0]]), P)
    boxes = Boxes.create(centres, torch.tensor([[1.0, 1.0, 1.0]]), torch.zeros(1), torch.tensor([0]))
    s = sample_with(torch.zeros(0, 4), P, (600, 1000), boxes)
    for seed in range(100):
        u0, v0, _ = LabelCrop(256, 256).choose_window(s, torch.Generator().manual_seed(seed))
        # v: the label pixel 595 needs v0 >= 340; the image bottom needs v0 <= 344.
        assert 0 <= u0 <= 3 and 340 <= v0 <= 600 - 256


def test_label_crop_is_deterministic_given_the_generator() -> None:
    s = FovFilter()(make_sample(num_points=3000, seed=3))
    crop = LabelCrop()
    a = crop(s, torch.Generator().manual_seed(7))
    b = crop(s, torch.Generator().manual_seed(7))
    assert torch.equal(a.image, b.image) and torch.equal(a.points, b.points)
    assert torch.equal(a.lidar_to_image, b.lidar_to_image)
    windows = {crop.choose_window(s, torch.Generator().manual_seed(i))[:2] for i in range(20)}
    assert len(windows) > 10


def test_selection_favours_small_boxes() -> None:
    P = kitti_like_projection(1000, 600, f=500.0)
    centres = lidar_from_pixels(torch.tensor([[300.0, 300.0, 15.0], [700.0, 300.0, 15.0]]), P)
    # Volumes 1 and 8 m^3: with volume_power 1 the small box is chosen with p = 8/9.
    sizes = torch.tensor([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]])
    boxes = Boxes.create(centres, sizes, torch.zeros(2), torch.tensor([1, 0]))
    s = sample_with(torch.zeros(0, 4), P, (600, 1000), boxes)
    g = torch.Generator().manual_seed(0)
    n = 1500
    for power, p_small in ((1.0, 8 / 9), (0.0, 0.5), (2.0, 64 / 65)):
        crop = LabelCrop(volume_power=power)
        picks = torch.tensor([crop.choose_window(s, g)[2] for _ in range(n)])
        freq = float((picks == 0).float().mean())
        assert abs(freq - p_small) < 4 * math.sqrt(p_small * (1 - p_small) / n) + 1e-3, (power, freq)


def test_ignore_only_frame_gets_a_random_window() -> None:
    boxes = Boxes.create(torch.tensor([[10.0, 0.0, 0.0]]), torch.ones(1, 3), torch.zeros(1), torch.tensor([IGNORE]))
    s = make_sample(num_points=10, boxes=boxes)
    crop = LabelCrop(256, 256)
    wins = [crop.choose_window(s, torch.Generator().manual_seed(i)) for i in range(50)]
    assert all(k == -1 and 0 <= u <= 1242 - 256 and 0 <= v <= 375 - 256 for u, v, k in wins)
    assert len({(u, v) for u, v, _ in wins}) > 25
    assert crop.selection_weights(s)[1].tolist() == [0.0]


def test_disabled_crop_is_identity() -> None:
    s = make_sample(num_points=50)
    assert LabelCrop(enabled=False)(s, torch.Generator()) is s


# ----------------------------------------------------------------------------------------------
# Flip
# ----------------------------------------------------------------------------------------------


def test_flip_hand_computed(hand_sample: Sample) -> None:
    out = flip_sample(hand_sample)
    W = 200
    assert torch.equal(out.image, hand_sample.image.flip(1))
    assert torch.equal(out.image[:, W - 1 - 17], hand_sample.image[:, 17])
    assert torch.equal(out.points[:, 1], -hand_sample.points[:, 1])
    assert torch.equal(out.points[:, [0, 2, 3]], hand_sample.points[:, [0, 2, 3]])
    assert torch.equal(out.boxes.center[:, 1], -hand_sample.boxes.center[:, 1])
    assert torch.allclose(out.boxes.yaw, torch.tensor([-0.3, 0.0, 1.0]))
    assert torch.allclose(out.boxes.box2d[0], torch.tensor([120.0, 35.0, 160.0, 65.0]))
    assert torch.allclose(out.dontcare, torch.tensor([[170.0, 0.0, 200.0, 20.0], [0.0, 100.0, 10.0, 120.0]]))
    F = torch.tensor([[-1.0, 0, W], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
    D = torch.diag(torch.tensor([1.0, -1, 1, 1], dtype=torch.float64))
    assert torch.allclose(out.lidar_to_image, F @ hand_sample.lidar_to_image @ D)
    # The point at (50.5, 40.5) now projects at (149.5, 40.5).
    uv, _ = project(out.points[:1], out.lidar_to_image)
    assert torch.allclose(uv, torch.tensor([[149.5, 40.5]]), atol=1e-4)
    assert out.dropped == {"flip": 0}


def test_flip_twice_is_identity(hand_sample: Sample) -> None:
    twice = flip_sample(flip_sample(hand_sample))
    assert torch.equal(twice.image, hand_sample.image)
    assert torch.equal(twice.points, hand_sample.points)
    assert torch.allclose(twice.lidar_to_image, hand_sample.lidar_to_image, rtol=0, atol=1e-9)
    for f in ("center", "size", "yaw", "label", "box2d"):
        assert torch.equal(getattr(twice.boxes, f), getattr(hand_sample.boxes, f)), f
    assert torch.equal(twice.dontcare, hand_sample.dontcare)


def test_flip_probability() -> None:
    s = make_sample(num_points=10, width=64, height=32)
    g = torch.Generator().manual_seed(0)
    flips = sum(not torch.equal(HorizontalFlip(0.5)(s, g).image, s.image) for _ in range(400))
    assert 160 < flips < 240
    assert HorizontalFlip(0.0)(s, g) is s
    assert torch.equal(HorizontalFlip(1.0)(s, g).image, s.image.flip(1))


# ----------------------------------------------------------------------------------------------
# Consistency: points keep projecting onto the same image content
# ----------------------------------------------------------------------------------------------


def test_crop_and_flip_keep_hand_placed_points_on_their_pixels() -> None:
    """Points at chosen pixels (never on a pixel edge) land on the same colour, exactly."""
    W, H = 300, 200
    P = kitti_like_projection(W, H, f=150.0)
    g = torch.Generator().manual_seed(1)
    n = 500
    uvd = torch.stack(
        [
            torch.randint(0, W, (n,), generator=g) + 0.05 + 0.9 * torch.rand(n, generator=g),
            torch.randint(0, H, (n,), generator=g) + 0.05 + 0.9 * torch.rand(n, generator=g),
            2 + 30 * torch.rand(n, generator=g),
        ],
        dim=1,
    )
    pts, _ = id_points(lidar_from_pixels(uvd, P))
    s = sample_with(pts, P, (H, W))
    for u0, v0 in ((0, 0), (37, 81), (300 - 128, 200 - 96)):
        c = crop_sample(s, u0, v0, 128, 96)
        assert assert_same_content(s, c, edge_eps=0.0) == 0
        inside = ((uvd[:, 0] >= u0) & (uvd[:, 0] < u0 + 128) & (uvd[:, 1] >= v0) & (uvd[:, 1] < v0 + 96)).sum()
        assert c.points.shape[0] == int(inside) and c.dropped["crop"] == n - int(inside)
        f = flip_sample(c)
        assert assert_same_content(s, f, edge_eps=0.0) == 0 and f.dropped["flip"] == 0
        # Hand-computed: a point at (u, v) lands at (128 - (u - u0), v - v0).
        ids = (f.points[:, 3] * 512).long()
        uv, _ = project(f.points, f.lidar_to_image)
        expect = torch.stack([128 - (uvd[ids, 0] - u0), uvd[ids, 1] - v0], dim=1)
        assert torch.allclose(uv, expect, atol=1e-3)


@pytest.mark.parametrize("seed", range(4))
def test_random_samples_stay_consistent_through_the_augmentation(seed: int) -> None:
    W, H = 1242, 375
    base = make_sample(num_points=20000, width=W, height=H, seed=seed)
    pts, _ = id_points(base.points[:, :3])
    s = FovFilter()(base.replace(points=pts, lidar_to_image=rotated_projection(W, H, seed)))
    aug = Augment([LabelCrop(256, 256), HorizontalFlip(1.0)])
    out = aug(s, torch.Generator().manual_seed(seed))
    assert out.image_hw == (256, 256)
    assert out.points.shape[0] + out.dropped["crop"] + out.dropped["flip"] == s.points.shape[0]
    edge = assert_same_content(s, out)
    assert edge <= max(2, out.points.shape[0] // 200)
    # Class boxes still project where they did, mirrored inside the window.
    cuv, cdepth = project(out.boxes.center, out.lidar_to_image)
    cls = out.boxes.label != IGNORE
    assert bool(in_image(cuv[cls], cdepth[cls], out.image_hw).all())


def test_jitter_changes_only_the_image() -> None:
    s = make_sample(num_points=100, width=64, height=48)
    out = ColorJitter(0.4, 0.4, 0.4, 0.1)(s, torch.Generator().manual_seed(0))
    assert not torch.equal(out.image, s.image)
    assert torch.equal(out.points, s.points) and torch.equal(out.lidar_to_image, s.lidar_to_image)
    assert out.boxes is s.boxes and out.image.dtype == torch.uint8 and out.image.shape == s.image.shape
    again = ColorJitter(0.4, 0.4, 0.4, 0.1)(s, torch.Generator().manual_seed(0))
    assert torch.equal(out.image, again.image)
    assert ColorJitter(p=0.0)(s, torch.Generator()) is s


# ----------------------------------------------------------------------------------------------
# Colour jitter on known images
# ----------------------------------------------------------------------------------------------


def test_jitter_image_hand_computed() -> None:
    g = torch.Generator().manual_seed(0)
    img = torch.randint(0, 256, (16, 24, 3), generator=g, dtype=torch.uint8)
    assert torch.equal(jitter_image(img, 1.0, 1.0, 1.0, 0.0), img)
    assert torch.equal(jitter_image(img, 1.0, 1.0, 1.0, 1.0), img)  # a full turn of hue
    flat = torch.full((4, 4, 3), 100, dtype=torch.uint8)
    assert torch.equal(jitter_image(flat, 0.5, 1.0, 1.0, 0.0), torch.full_like(flat, 50))
    assert torch.equal(jitter_image(flat, 3.0, 1.0, 1.0, 0.0), torch.full_like(flat, 255))
    # Contrast 0: every pixel becomes the mean grey (0.299 R + 0.587 G + 0.114 B, averaged).
    two = torch.tensor([[[0, 0, 0], [200, 200, 200]]], dtype=torch.uint8)
    assert torch.equal(jitter_image(two, 1.0, 0.0, 1.0, 0.0), torch.full_like(two, 100))
    assert torch.equal(jitter_image(two, 1.0, 0.5, 1.0, 0.0), torch.tensor([[[50] * 3, [150] * 3]], dtype=torch.uint8))
    # Saturation 0: grey (R = G = B = the HSV value, max of the channels).
    red = torch.tensor([[[255, 0, 0], [10, 200, 40]]], dtype=torch.uint8)
    assert torch.equal(jitter_image(red, 1.0, 1.0, 0.0, 0.0), torch.tensor([[[255] * 3, [200] * 3]], dtype=torch.uint8))
    # Hue + 1/3 turn: red -> green -> blue.
    assert torch.equal(jitter_image(red[:, :1], 1.0, 1.0, 1.0, 1 / 3), torch.tensor([[[0, 255, 0]]], dtype=torch.uint8))
    assert torch.equal(jitter_image(red[:, :1], 1.0, 1.0, 1.0, 2 / 3), torch.tensor([[[0, 0, 255]]], dtype=torch.uint8))


# ----------------------------------------------------------------------------------------------
# Options and configs
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make",
    [
        lambda: LabelCrop(max_shift=0.7),
        lambda: LabelCrop(width=0),
        lambda: HorizontalFlip(p=1.5),
        lambda: ColorJitter(hue=0.7),
        lambda: ColorJitter(brightness=-0.1),
        lambda: Augment([3]),
        lambda: GlobalRotation(max_angle=200),
        lambda: GlobalRotation(p=-0.1),
        lambda: GlobalScaling(low=1.1, high=1.0),
        lambda: GlobalScaling(low=0.0, high=1.0),
    ],
)
def test_bad_options_are_refused(make) -> None:
    with pytest.raises(ConfigError, match="augment option"):
        make()


def test_configs_instantiate_and_run() -> None:
    s = FovFilter()(make_sample(num_points=3000, seed=5))
    none = instantiate(OmegaConf.load(CONF / "none.yaml"))
    assert isinstance(none, Augment) and none.stages == []
    assert none(s, torch.Generator()) is s
    default = instantiate(OmegaConf.load(CONF / "default.yaml"))
    assert [type(x) for x in default.stages] == [LabelCrop, HorizontalFlip, ColorJitter]
    crop, flip, jitter = default.stages
    assert (crop.width, crop.height, crop.volume_power, crop.max_shift, crop.enabled) == (256, 256, 1.0, 0.5, True)
    assert flip.p == 0.5
    assert (jitter.brightness, jitter.contrast, jitter.saturation, jitter.hue, jitter.p) == (0.2, 0.2, 0.2, 0.02, 1.0)
    out = default(s, torch.Generator().manual_seed(0))
    assert out.image_hw == (256, 256) and 0 < out.points.shape[0] < s.points.shape[0]
    cfg = OmegaConf.load(CONF / "default.yaml")
    cfg.stages[0].enabled, cfg.stages[1].p, cfg.stages[2].p = False, 0.0, 0.0
    assert instantiate(cfg)(s, torch.Generator()) is s


def test_global_config_adds_rotation_and_scaling_to_the_paper_stages() -> None:
    glob = instantiate(OmegaConf.load(CONF / "global.yaml"))
    assert [type(x) for x in glob.stages] == [LabelCrop, GlobalRotation, GlobalScaling, HorizontalFlip, ColorJitter]
    rot, scale = glob.stages[1:3]
    assert (rot.max_angle, rot.p, scale.low, scale.high, scale.p) == (22.5, 1.0, 0.95, 1.05, 1.0)
    default = OmegaConf.to_container(OmegaConf.load(CONF / "default.yaml"))["stages"]
    same = OmegaConf.to_container(OmegaConf.load(CONF / "global.yaml"))["stages"]
    assert [same[0], *same[3:]] == default  # the paper's stages, unchanged


# ----------------------------------------------------------------------------------------------
# Global rotation and scaling
# ----------------------------------------------------------------------------------------------


def test_transform_sample_hand_computed(hand_sample: Sample) -> None:
    s = FovFilter()(hand_sample)
    out = transform_sample(s, math.pi / 2, 2.0)
    x, y, z = s.points[:, 0], s.points[:, 1], s.points[:, 2]
    assert torch.allclose(out.points[:, :3], torch.stack([-2 * y, 2 * x, 2 * z], dim=1), atol=1e-4)
    assert torch.equal(out.points[:, 3], s.points[:, 3]) and torch.equal(out.layer, s.layer)
    b, ob = s.boxes, out.boxes
    assert torch.allclose(ob.center, torch.stack([-2 * b.center[:, 1], 2 * b.center[:, 0], 2 * b.center[:, 2]], 1), atol=1e-4)
    assert torch.allclose(ob.size, 2 * b.size)
    # yaw + 90 degrees, wrapped into [-pi, pi)
    assert torch.allclose(ob.yaw, torch.tensor([0.3 + math.pi / 2, math.pi / 2, -1.0 + math.pi / 2]), atol=1e-6)
    assert torch.equal(ob.label, b.label) and torch.equal(ob.box2d, b.box2d) and torch.equal(out.dontcare, s.dontcare)
    assert out.image is s.image and out.dropped == s.dropped
    # every point and box centre keeps its pixel
    for a, c in ((s.points, out.points), (b.center, ob.center)):
        uv0, d0 = project(a, s.lidar_to_image)
        uv1, d1 = project(c, out.lidar_to_image)
        assert torch.allclose(uv0, uv1, atol=1e-3) and torch.allclose(d0, d1, atol=1e-4)  # the homogeneous depth


def test_transform_then_its_inverse_is_identity(hand_sample: Sample) -> None:
    s = FovFilter()(hand_sample)
    back = transform_sample(transform_sample(s, 0.4, 1.05), -0.4, 1 / 1.05)
    assert torch.allclose(back.points, s.points, atol=1e-5)
    assert torch.allclose(back.lidar_to_image, s.lidar_to_image.to(torch.float64), atol=1e-9)
    assert torch.allclose(back.boxes.center, s.boxes.center, atol=1e-5)
    assert torch.allclose(back.boxes.size, s.boxes.size, atol=1e-6)
    assert torch.allclose(back.boxes.yaw, s.boxes.yaw, atol=1e-6)
    with pytest.raises(DataError, match="hand: a global scaling needs a finite factor > 0"):
        transform_sample(s, 0.0, -1.0)


def test_global_stages_draw_within_their_ranges_from_the_generator(hand_sample: Sample) -> None:
    s = FovFilter()(hand_sample)
    rot, scale = GlobalRotation(max_angle=10.0), GlobalScaling(0.9, 1.2)
    angles, factors = [], []
    for seed in range(200):
        r = rot(s, torch.Generator().manual_seed(seed))
        assert torch.equal(r.points, rot(s, torch.Generator().manual_seed(seed)).points)  # the generator decides
        d = torch.remainder(r.boxes.yaw[1] - s.boxes.yaw[1] + math.pi, 2 * math.pi) - math.pi
        angles.append(math.degrees(float(d)))
        factors.append(float(scale(s, torch.Generator().manual_seed(seed)).boxes.size[0, 0] / s.boxes.size[0, 0]))
    assert -10.0 <= min(angles) < -8.0 and 8.0 < max(angles) <= 10.0
    assert 0.9 <= min(factors) < 0.92 and 1.18 < max(factors) <= 1.2
    assert GlobalRotation(p=0.0)(s, torch.Generator()) is s and GlobalScaling(p=0.0)(s, torch.Generator()) is s
    assert GlobalRotation(max_angle=0.0)(s, torch.Generator()) is s


@pytest.mark.parametrize("seed", range(3))
def test_rotated_and_scaled_samples_keep_their_pixels(seed: int) -> None:
    W, H = 1242, 375
    base = make_sample(num_points=20000, width=W, height=H, seed=seed)
    pts, _ = id_points(base.points[:, :3])
    s = FovFilter()(base.replace(points=pts, lidar_to_image=rotated_projection(W, H, seed)))
    out = Augment([GlobalRotation(45.0), GlobalScaling(0.8, 1.25)])(s, torch.Generator().manual_seed(seed))
    assert out.points.shape[0] == s.points.shape[0] and not out.dropped.get("crop")
    assert not torch.allclose(out.points[:, :3], s.points[:, :3], atol=0.1)  # the frame did move
    edge = assert_same_content(s, out)
    assert edge <= max(2, out.points.shape[0] // 200)


def test_image_boxes_fall_back_to_projected_corners() -> None:
    P = kitti_like_projection(200, 100, f=100.0)
    # A 2 x 2 x 2 m cube 10 m ahead: near face at x = 9, corners at y, z = +-1 -> u = 100 -+ 100/9 ...
    boxes = Boxes.create(torch.tensor([[10.0, 0.0, 0.0]]), torch.full((1, 3), 2.0), torch.zeros(1), torch.tensor([0]))
    b = image_boxes(boxes, P)
    expect = torch.tensor([[100 - 100 / 9, 50 - 100 / 9, 100 + 100 / 9, 50 + 100 / 9]])
    assert torch.allclose(b, expect, atol=1e-4)
    behind = boxes.replace(center=torch.tensor([[0.5, 0.0, 0.0]]))
    assert bool(torch.isnan(image_boxes(behind, P)).all())


# ----------------------------------------------------------------------------------------------
# Real data
# ----------------------------------------------------------------------------------------------


def check_reader_consistency(reader, seeds: int = 3) -> int:
    """Every sample of ``reader``: after FovFilter + LabelCrop + GlobalRotation + GlobalScaling +
    HorizontalFlip, every kept point projects inside the crop onto the colour it had; class boxes project
    inside. Returns the count."""
    for i in range(len(reader)):
        raw = reader[i]
        pts, _ = id_points(raw.points[:, :3])
        s = FovFilter()(raw.replace(points=pts))
        for seed in range(seeds):
            stages = [LabelCrop(256, 256), GlobalRotation(22.5), GlobalScaling(0.95, 1.05), HorizontalFlip(1.0)]
            out = Augment(stages)(s, torch.Generator().manual_seed(seed))
            name = f"{raw.info.frame_id} seed {seed}"
            assert out.image_hw == (256, 256), name
            assert out.points.shape[0] + out.dropped["crop"] + out.dropped["flip"] == s.points.shape[0], name
            edge = assert_same_content(s, out)
            assert edge <= max(2, out.points.shape[0] // 200), (name, edge)
            cuv, cdepth = project(out.boxes.center, out.lidar_to_image)
            cls = out.boxes.label != IGNORE
            assert bool(in_image(cuv[cls], cdepth[cls], out.image_hw).all()), name
    return len(reader)


def test_real_kitti_frames_stay_consistent(kitti_root: Path, tmp_path: Path) -> None:
    """Every frame found under ``$RAGNO_REAL_DATA/kitti`` (any subset), three crop windows each."""
    kitti = pytest.importorskip("ragno.data.kitti")
    checked = 0
    for subset in ("training", "testing"):
        ids = sorted(p.stem for p in (kitti_root / subset / "velodyne").glob("*.bin"))
        if ids:
            split = tmp_path / f"all_{subset}.txt"
            split.write_text("\n".join(ids) + "\n")
            checked += check_reader_consistency(kitti.KittiReader(kitti_root, split=str(split), subset=subset))
    assert checked > 0, f"no KITTI frames found under {kitti_root}"


def test_real_nuscenes_samples_stay_consistent(nuscenes_root: Path) -> None:
    """Every camera sample of the nuScenes folder under ``$RAGNO_REAL_DATA`` (the frames whose x axis is the
    camera's viewing direction), three windows each, rotated and scaled."""
    from ragno.data.nuscenes import NuScenesReader

    assert check_reader_consistency(NuScenesReader(nuscenes_root), seeds=2) > 0



def _jitter_per_pixel(image: torch.Tensor, brightness: float, contrast: float, saturation: float, hue: float) -> torch.Tensor:
    """The per-pixel float32 formulas that ``jitter_image`` computes with look-up tables (its former code)."""
    import cv2
    import numpy as np

    x = image.numpy().astype(np.float32) * np.float32(brightness)
    np.clip(x, 0.0, 255.0, out=x)
    mean = float(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).mean())
    x = (x - mean) * np.float32(contrast) + np.float32(mean)
    np.clip(x, 0.0, 255.0, out=x)
    if saturation != 1.0 or hue != 0.0:
        hsv = cv2.cvtColor(x / 255.0, cv2.COLOR_RGB2HSV)
        hsv[..., 1] = np.clip(hsv[..., 1] * np.float32(saturation), 0.0, 1.0)
        hsv[..., 0] = np.mod(hsv[..., 0] + np.float32(hue * 360.0), 360.0)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0
    return torch.from_numpy(np.clip(np.rint(x), 0, 255).astype(np.uint8))


@pytest.mark.parametrize("seed", range(6))
def test_jitter_image_equals_the_per_pixel_formulas(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    h, w = (375, 1242) if seed == 0 else (int(torch.randint(1, 200, (1,), generator=g)), int(torch.randint(1, 300, (1,), generator=g)))
    img = torch.randint(0, 256, (h, w, 3), generator=g, dtype=torch.uint8)
    img[: h // 3] = img[: h // 3] // 8  # dark and saturated parts too
    b, c, s = (0.5 + torch.rand(3, generator=g, dtype=torch.float64)).tolist()
    hue = float(torch.rand(1, generator=g, dtype=torch.float64)) - 0.5
    for args in ((b, c, 1.0, 0.0), (b, c, s, hue), (1.0, 1.0, 0.0, 0.3), (b, 0.0, s, -0.5)):
        got, want = jitter_image(img, *args).int(), _jitter_per_pixel(img, *args).int()
        diff = (got - want).abs()
        # The mean grey is summed in another order: a value within float rounding of .5 may round the other way.
        assert int(diff.max()) <= 1 and float((diff > 0).float().mean()) < 1e-3, (args, int(diff.max()), float((diff > 0).float().mean()))
