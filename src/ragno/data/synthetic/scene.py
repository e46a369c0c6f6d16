"""Random urban street scenes built from boxes, vertical cylinders and a ground height field.

The ego drives along a straight street (slightly rotated, ``Ground.street_yaw``): a road with dashed
lane lines between two raised sidewalks, lined on both sides by building blocks (with the odd
alley) and closed by buildings 60-95 m ahead and behind, so that every laser row of the LiDAR has
returns all around. Objects stand on the road or the sidewalks at 3-50 m without overlapping one
another or the ego: cars, pedestrians and cyclists in ``config.class_weights`` proportions, and
unlabelled distractors (poles, trees, bins, trailers, van-like boxes); ``objects`` builds each
kind from primitives. "Front" objects (``config.front_share``) are placed inside the KITTI
camera's field of view, the others all round.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ragno.data.synthetic.records import DISTRACTOR_KINDS, LABELLED_KINDS, SensorPreset, SimConfig, SimObject
from ragno.data.synthetic.ground import Ground
from ragno.data.synthetic.objects import PartList, jitter, object_parts, object_size, pick
from ragno.data.synthetic.raycast import BOX, Primitives

DISTRACTOR_WEIGHTS: dict[str, float] = {"Pole": 0.3, "Tree": 0.25, "Bin": 0.2, "Trailer": 0.1, "Van-like": 0.15}
#: Half field of view (rad) inside which "front" objects are placed (KITTI's camera sees +-40 deg).
FRONT_HALF_FOV = math.radians(40.0)
#: Ego vehicle footprint in the LiDAR frame: centre x, y, length, width (m); nothing is placed on it.
EGO = (-0.6, 0.0, 4.8, 2.0)
_MARGIN = 0.3  # m kept free between objects
_TRIES = 40
FACADE = np.array([
    [0.85, 0.80, 0.70], [0.70, 0.68, 0.65], [0.62, 0.32, 0.24], [0.92, 0.90, 0.85], [0.90, 0.82, 0.55], [0.55, 0.58, 0.60],
])



@dataclass(frozen=True)
class Lighting:
    """Lighting of a frame, for the cameras.

    Attributes:
        sun (tuple[float, float, float]): unit vector towards the sun (LiDAR frame).
        sun_strength, ambient (float): diffuse and ambient light levels.
        sky_top, sky_horizon (tuple[float, float, float]): sky RGB at the zenith and at the horizon.
        exposure (float): global brightness factor. tint (tuple[float, float, float]): white balance.
        road, walk (tuple[float, float, float]): asphalt and sidewalk RGB of this street.
    """

    sun: tuple[float, float, float]
    sun_strength: float
    ambient: float
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    exposure: float
    tint: tuple[float, float, float]
    road: tuple[float, float, float] = (0.32, 0.32, 0.34)
    walk: tuple[float, float, float] = (0.58, 0.56, 0.52)


@dataclass(frozen=True, eq=False)
class Scene:
    """A street scene: objects (instance i = ``objects[i]``), their primitives and the buildings', the ground, the light."""

    objects: tuple[SimObject, ...]
    prims: Primitives
    ground: Ground
    light: Lighting


def footprint(center: np.ndarray, size: np.ndarray, yaw: float) -> np.ndarray:
    """Corners of a box footprint, ndarray[4, 2] (m), counter-clockwise."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = size[0] / 2, size[1] / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return local @ np.array([[c, s], [-s, c]]) + center[:2]


def overlaps(a: np.ndarray, others: np.ndarray, margin: float) -> np.ndarray:
    """Whether footprint a (ndarray[4, 2]) comes closer than ``margin`` to each of others (ndarray[K, 4, 2]).

    Separating-axis test on the 4 edge normals of the two rectangles, ndarray[K] bool.
    """
    if others.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    b = others
    a_b = np.broadcast_to(a, b.shape)
    axes = np.concatenate([a_b[:, [1, 2]] - a_b[:, [0, 1]], b[:, [1, 2]] - b[:, [0, 1]]], axis=1)  # (K, 4, 2)
    axes = np.stack([-axes[..., 1], axes[..., 0]], axis=-1)
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    pa = np.einsum("kad,kcd->kac", axes, a_b)
    pb = np.einsum("kad,kcd->kac", axes, b)
    gap = np.maximum(pb.min(-1) - pa.max(-1), pa.min(-1) - pb.max(-1))  # (K, 4)
    return ~(gap > margin).any(axis=1)


def _street(rng: np.random.Generator, config: SimConfig, sensor: SensorPreset) -> tuple[Ground, float, float]:
    """The ground and the sidewalk widths (right, left) (m)."""
    right = rng.uniform(1.8, 4.5)  # road edge to the ego's right (the ego keeps to the right lane)
    left = rng.uniform(3.5, 10.0)
    width = right + left
    lanes = max(int(round(width / 3.3)), 1)
    lane_lines = tuple(-right + width * k / lanes for k in range(1, lanes))
    kx = 2 * math.pi / rng.uniform(12.0, 30.0)
    ky = 2 * math.pi / rng.uniform(12.0, 30.0)
    a = config.roughness * rng.uniform(0.3, 1.0)
    b = config.roughness * rng.uniform(0.3, 1.0)
    ground = Ground(
        z0=-sensor.mount_height,
        slope=(rng.uniform(-config.max_slope, config.max_slope), rng.uniform(-config.max_slope, config.max_slope) / 2),
        wave=(a, kx, rng.uniform(0, 2 * math.pi), b, ky, rng.uniform(0, 2 * math.pi)),
        street_yaw=rng.uniform(-0.06, 0.06),
        road_min=-right,
        road_max=left,
        kerb_height=rng.uniform(0.10, 0.16),
        lane_lines=lane_lines,
    )
    return ground, rng.uniform(2.0, 5.0), rng.uniform(2.0, 5.0)


def _street_to_xy(ground: Ground, s: np.ndarray | float, l: np.ndarray | float) -> np.ndarray:
    c, sn = math.cos(ground.street_yaw), math.sin(ground.street_yaw)
    return np.stack([np.asarray(s) * c - np.asarray(l) * sn, np.asarray(s) * sn + np.asarray(l) * c], axis=-1)


def _building(parts: PartList, rng: np.random.Generator, ground: Ground, s: float, l: float, length: float,
              depth: float, height: float) -> None:
    """A building block centred at street coordinates (s, l), as a box from below the ground to its roof."""
    xy = _street_to_xy(ground, s, l)
    corners = footprint(np.array([*xy, 0.0]), np.array([length, depth]), ground.street_yaw)
    low = float(ground.base(corners[:, 0], corners[:, 1]).min()) - 1.0
    top = float(ground.base(np.array(xy[0]), np.array(xy[1]))) + ground.kerb_height + height
    color = pick(rng, FACADE)
    window = jitter(rng, np.array([0.16, 0.20, 0.26]), 0.2)
    parts.add(BOX, np.array([xy[0], xy[1], (low + top) / 2]), np.array([length / 2, depth / 2, (top - low) / 2]),
              ground.street_yaw, -1, "facade", color, window)


def _buildings(parts: PartList, rng: np.random.Generator, ground: Ground, walk_right: float, walk_left: float,
               open_fraction: float = 0.0) -> None:
    """Blocks along both sides of the street, and across it ahead and behind.

    ``open_fraction``: the chance that a block is left out (open ground behind the sidewalk: a car park,
    a plaza, a side street), drawn per block after its size; 0 draws nothing more, so the scenes of a
    seed are the closed street canyons they always were.
    """
    def left_out() -> bool:
        return open_fraction > 0 and rng.random() < open_fraction

    for side, edge in ((1.0, ground.road_max + walk_left), (-1.0, ground.road_min - walk_right)):
        s = -115.0
        while s < 115.0:
            length = rng.uniform(8.0, 30.0)
            setback = rng.uniform(0.0, 1.5) if rng.random() < 0.4 else 0.0
            depth = rng.uniform(8.0, 16.0)
            height = rng.uniform(7.0, 25.0)
            if not left_out():
                _building(parts, rng, ground, s + length / 2, edge + side * (setback + depth / 2), length, depth, height)
            s += length + (rng.uniform(1.5, 4.0) if rng.random() < 0.25 else 0.0)
    span = ground.road_max - ground.road_min + walk_left + walk_right + 60.0
    middle = (ground.road_max + walk_left + ground.road_min - walk_right) / 2
    for s_end in (rng.uniform(62.0, 95.0), -rng.uniform(62.0, 95.0)):
        depth = 15.0
        height = rng.uniform(12.0, 30.0)
        if not left_out():
            _building(parts, rng, ground, s_end + math.copysign(depth / 2, s_end), middle, depth, span, height)


def _zone(rng: np.random.Generator, kind: str, ground: Ground, walk_right: float, walk_left: float,
          width: float) -> tuple[float, float, bool]:
    """(lateral position, yaw relative to the street, on_road) for a kind."""
    lo, hi = ground.road_min, ground.road_max
    aligned = (0.0 if rng.random() < 0.6 else math.pi) + rng.normal(0, 0.06)
    left_side = rng.random() < walk_left / (walk_left + walk_right)

    def sidewalk(near_kerb: bool) -> float:
        if near_kerb:
            off = rng.uniform(0.35, 0.9) + width / 2
        else:
            off = rng.uniform(width / 2 + 0.2, max(width / 2 + 0.25, (walk_left if left_side else walk_right) - width / 2 - 0.1))
        return hi + off if left_side else lo - off

    def road_edge() -> float:
        return lo + width / 2 + rng.uniform(0.15, 0.4) if rng.random() < 0.5 else hi - width / 2 - rng.uniform(0.15, 0.4)

    if kind in ("Car", "Van-like", "Trailer"):
        if rng.random() < 0.4 or kind != "Car":
            return road_edge(), aligned, True
        yaw = aligned if rng.random() < 0.85 else rng.uniform(-math.pi, math.pi)
        return rng.uniform(lo + width / 2 + 0.2, hi - width / 2 - 0.2), yaw, True
    if kind == "Cyclist":
        if rng.random() < 0.7:
            return road_edge(), aligned + rng.normal(0, 0.15), True
        return rng.uniform(lo + 0.6, hi - 0.6), aligned + rng.normal(0, 0.3), True
    if kind == "Pedestrian":
        if rng.random() < 0.75:
            return sidewalk(False), rng.uniform(-math.pi, math.pi), False
        return rng.uniform(lo + 0.5, hi - 0.5), rng.uniform(-math.pi, math.pi), True
    if kind in ("Pole", "Tree"):
        return sidewalk(rng.random() < 0.75), rng.uniform(-math.pi, math.pi), False
    return sidewalk(rng.random() < 0.4), rng.uniform(-math.pi, math.pi), False  # Bin


def _fits(ground: Ground, corners: np.ndarray, on_road: bool, walk_right: float, walk_left: float) -> bool:
    """The footprint lies entirely on the road, or entirely on a sidewalk (clear of the buildings)."""
    lat = ground.lateral(corners[:, 0], corners[:, 1])
    if on_road:
        return bool(((lat > ground.road_min + 0.05) & (lat < ground.road_max - 0.05)).all())
    left = (lat > ground.road_max + 0.05) & (lat < ground.road_max + walk_left - 0.05)
    right = (lat < ground.road_min - 0.05) & (lat > ground.road_min - walk_right + 0.05)
    return bool(left.all() or right.all())


def _place(rng: np.random.Generator, config: SimConfig, kinds: list[str], ground: Ground, walk_right: float,
           walk_left: float) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    """(kind, centre, size, yaw) of every object that found a free spot."""
    ego = footprint(np.array([EGO[0], EGO[1]]), np.array([EGO[2], EGO[3]]), 0.0)
    taken = [ego]
    placed = []
    for kind in kinds:
        size = object_size(rng, kind, config.object_sizes)
        front = rng.random() < config.front_share
        for _ in range(_TRIES):
            lat, rel_yaw, on_road = _zone(rng, kind, ground, walk_right, walk_left, size[1])
            if front:
                r = rng.uniform(config.min_distance, config.max_distance)
                az = rng.uniform(-FRONT_HALF_FOV, FRONT_HALF_FOV)
                along = ground.along(np.array(r * math.cos(az)), np.array(r * math.sin(az)))
            else:
                along = rng.uniform(-config.max_distance, config.max_distance)
            xy = _street_to_xy(ground, float(along), lat)
            dist = float(np.hypot(*xy))
            if not config.min_distance <= dist <= config.max_distance:
                continue
            if front and abs(math.atan2(xy[1], xy[0])) > FRONT_HALF_FOV:
                continue
            yaw = float(np.angle(np.exp(1j * (ground.street_yaw + rel_yaw))))
            corners = footprint(np.array([*xy, 0.0]), size, yaw)
            if not _fits(ground, corners, on_road, walk_right, walk_left):
                continue
            if overlaps(corners, np.stack(taken), _MARGIN).any():
                continue
            bottom = float(ground.height(corners[:, 0], corners[:, 1]).min())
            taken.append(corners)
            placed.append((kind, np.array([xy[0], xy[1], bottom + size[2] / 2]), size, yaw))
            break
    return placed


def _lighting(rng: np.random.Generator) -> Lighting:
    az = rng.uniform(0, 2 * math.pi)
    el = math.radians(rng.uniform(15.0, 65.0))
    overcast = rng.random() < 0.3
    top = np.array([0.72, 0.74, 0.78]) if overcast else np.array([0.30, 0.50, 0.85])
    horizon = np.array([0.85, 0.86, 0.88]) if overcast else np.array([0.75, 0.83, 0.92])
    return Lighting(
        sun=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)),
        sun_strength=rng.uniform(0.25, 0.45) if overcast else rng.uniform(0.55, 0.9),
        ambient=rng.uniform(0.45, 0.6) if overcast else rng.uniform(0.25, 0.4),
        sky_top=tuple(jitter(rng, top, 0.05)),
        sky_horizon=tuple(jitter(rng, horizon, 0.03)),
        exposure=rng.uniform(0.85, 1.15),
        tint=tuple(rng.uniform(0.94, 1.06, 3)),
        road=tuple(jitter(rng, np.array([0.30, 0.30, 0.32]) * rng.uniform(0.8, 1.2), 0.03)),
        walk=tuple(jitter(rng, np.array([0.60, 0.57, 0.52]) * rng.uniform(0.85, 1.1), 0.05)),
    )


def flat_ground(mount_height: float = 1.73, road_half_width: float = 60.0) -> Ground:
    """A level road without undulation, kerbs far away: the ground of hand-made test scenes."""
    return Ground(z0=-mount_height, slope=(0.0, 0.0), wave=(0.0, 1.0, 0.0, 0.0, 1.0, 0.0), street_yaw=0.0,
                  road_min=-road_half_width, road_max=road_half_width, kerb_height=0.12)


def build_scene(objects: tuple[SimObject, ...], ground: Ground, rng: np.random.Generator,
                light: Lighting | None = None) -> Scene:
    """A scene of the given objects (their ``instance`` must be their index) with no buildings: for tests
    and hand-made cases. The objects' parts and colours are drawn from ``rng``."""
    for i, obj in enumerate(objects):
        if obj.instance != i:
            raise ValueError(f"object {i} has instance {obj.instance}: instances must be 0..{len(objects) - 1} in order")
    parts = PartList()
    for obj in objects:
        object_parts(parts, rng, obj)
    return Scene(objects=tuple(objects), prims=parts.build(), ground=ground, light=light or _lighting(rng))


def make_scene(config: SimConfig, sensor: SensorPreset, rng: np.random.Generator) -> Scene:
    """A random street scene for ``config``, with the ground ``sensor.mount_height`` below the LiDAR.

    The draws do not depend on ``sensor`` (only the ground height does), so a seed gives the same
    street for every LiDAR.
    """
    ground, walk_right, walk_left = _street(rng, config, sensor)
    parts = PartList()
    _buildings(parts, rng, ground, walk_right, walk_left, config.open_fraction)
    weights = np.asarray(config.class_weights, dtype=float)
    n_lab = int(rng.integers(config.num_labelled[0], config.num_labelled[1] + 1))
    n_dis = int(rng.integers(config.num_distractors[0], config.num_distractors[1] + 1))
    kinds = list(rng.choice(LABELLED_KINDS, size=n_lab, p=weights / weights.sum()))
    dw = np.array([DISTRACTOR_WEIGHTS[k] for k in DISTRACTOR_KINDS])
    kinds += list(rng.choice(DISTRACTOR_KINDS, size=n_dis, p=dw / dw.sum()))
    placed = _place(rng, config, [str(k) for k in kinds], ground, walk_right, walk_left)
    objects = tuple(
        SimObject(kind=kind, center=center, size=size, yaw=yaw, labelled=kind in LABELLED_KINDS, instance=i)
        for i, (kind, center, size, yaw) in enumerate(placed)
    )
    for obj in objects:
        object_parts(parts, rng, obj)
    return Scene(objects=objects, prims=parts.build(), ground=ground, light=_lighting(rng))
