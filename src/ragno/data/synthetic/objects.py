"""What each kind of object is made of: boxes and vertical cylinders inside its labelled 3D box.

Cars: body, glass cabin (painted roof and pillars), four wheels recessed behind the body's sides.
Pedestrians: two legs, torso, two arms, head (hair on top). Cyclists: a bicycle (two thin wheels,
frame, handlebar) and a rider (legs, torso, arms reaching forward, head or helmet). Distractors:
poles (bollards, sign posts with a plate, lamp posts), trees (trunk + canopy), bins (with a lid),
trailers (body, wheels, drawbar) and van-like boxes (body, nose, windscreen) that are not labelled.
Sizes follow KITTI's label statistics; colours vary per instance (palettes with jitter).
"""

from __future__ import annotations

import math

import numpy as np

from ragno.data.synthetic.records import SimObject
from ragno.data.synthetic.materials import M
from ragno.data.synthetic.raycast import BOX, CYLINDER, Primitives

#: KITTI training labels: (mean, std) of length, width, height (m) per class, and clipping bounds.
SIZE_STATS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "Car": ((3.88, 1.63, 1.53), (0.43, 0.10, 0.14)),
    "Pedestrian": ((0.84, 0.66, 1.76), (0.23, 0.14, 0.11)),
    "Cyclist": ((1.76, 0.60, 1.74), (0.18, 0.12, 0.09)),
}
#: (length, width, height) mean and std (m) of the labelled classes per dataset (``SimConfig.object_sizes``):
#: KITTI's (above); nuScenes' means as measured on scene-0523 (docs/results/sim2real.md: cars 4.61 x 2.03 x
#: 1.70, pedestrians 1.03 x 0.73 x 1.89; the 3DTrans statistics give cars 4.63 x 1.96 x 1.74), KITTI's spreads
#: scaled by the means; nuScenes cyclists (none labelled in the scene) from the 3DTrans ratio to KITTI's.
DATASET_SIZE_STATS: dict[str, dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]]] = {
    "kitti": SIZE_STATS,
    "nuscenes": {
        "Car": ((4.61, 2.03, 1.70), (0.51, 0.12, 0.16)),
        "Pedestrian": ((1.03, 0.73, 1.89), (0.28, 0.15, 0.12)),
        "Cyclist": ((1.85, 0.68, 1.78), (0.19, 0.14, 0.09)),
    },
}
CAR_PAINT = np.array([
    [0.92, 0.92, 0.92], [0.08, 0.08, 0.09], [0.62, 0.63, 0.66], [0.35, 0.36, 0.38], [0.70, 0.08, 0.08],
    [0.10, 0.20, 0.55], [0.05, 0.10, 0.25], [0.10, 0.35, 0.15], [0.85, 0.65, 0.10], [0.45, 0.25, 0.15],
])
CLOTH = np.array([
    [0.80, 0.10, 0.10], [0.95, 0.95, 0.95], [0.10, 0.45, 0.15], [0.90, 0.80, 0.10], [0.08, 0.08, 0.08],
    [0.15, 0.30, 0.75], [0.55, 0.20, 0.60], [0.95, 0.50, 0.10], [0.45, 0.45, 0.45], [0.20, 0.65, 0.70],
])
TROUSERS = np.array([[0.12, 0.18, 0.38], [0.06, 0.06, 0.07], [0.35, 0.35, 0.37], [0.60, 0.52, 0.36], [0.30, 0.20, 0.12]])
SKIN = np.array([[0.96, 0.80, 0.69], [0.87, 0.67, 0.52], [0.70, 0.50, 0.36], [0.45, 0.30, 0.20], [0.30, 0.20, 0.13]])
HAIR = np.array([[0.05, 0.04, 0.03], [0.30, 0.18, 0.08], [0.80, 0.68, 0.40], [0.55, 0.55, 0.55], [0.85, 0.20, 0.10]])
PLASTIC = np.array([[0.10, 0.40, 0.15], [0.40, 0.42, 0.45], [0.10, 0.25, 0.60], [0.08, 0.08, 0.08], [0.90, 0.45, 0.05]])
GLASS = np.array([0.10, 0.13, 0.17])


class PartList:
    """Collects the primitives of a scene (boxes and cylinders given in an object's own frame)."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, kind: int, center: np.ndarray, half: np.ndarray, yaw: float, instance: int, material: str,
            color: np.ndarray, color2: np.ndarray | None = None) -> None:
        self.rows.append((kind, np.asarray(center, float), np.asarray(half, float), yaw, instance, M[material],
                          np.asarray(color, float), np.asarray(color if color2 is None else color2, float)))

    def part(self, obj_center: np.ndarray, obj_yaw: float, kind: int, local_center: tuple[float, float, float],
             half: tuple[float, float, float], instance: int, material: str, color: np.ndarray,
             color2: np.ndarray | None = None) -> None:
        """Add a primitive whose centre is given in the object's frame (x along its heading, z from its centre)."""
        c, s = math.cos(obj_yaw), math.sin(obj_yaw)
        lx, ly, lz = local_center
        center = obj_center + np.array([c * lx - s * ly, s * lx + c * ly, lz])
        self.add(kind, center, np.array(half), obj_yaw if kind == BOX else 0.0, instance, material, color, color2)

    def build(self) -> Primitives:
        cols = list(zip(*self.rows)) if self.rows else [[] for _ in range(8)]
        return Primitives(
            kind=np.array(cols[0], dtype=np.int8),
            center=np.array(cols[1], dtype=np.float64).reshape(-1, 3),
            half=np.array(cols[2], dtype=np.float64).reshape(-1, 3),
            yaw=np.array(cols[3], dtype=np.float64),
            instance=np.array(cols[4], dtype=np.int32),
            material=np.array(cols[5], dtype=np.int8),
            color=np.clip(np.array(cols[6], dtype=np.float32).reshape(-1, 3), 0, 1),
            color2=np.clip(np.array(cols[7], dtype=np.float32).reshape(-1, 3), 0, 1),
        )


def jitter(rng: np.random.Generator, color: np.ndarray, amount: float = 0.06) -> np.ndarray:
    return np.clip(color * rng.uniform(1 - amount, 1 + amount) + rng.normal(0, amount / 3, 3), 0, 1)


def pick(rng: np.random.Generator, palette: np.ndarray) -> np.ndarray:
    return jitter(rng, palette[rng.integers(len(palette))])


def object_size(rng: np.random.Generator, kind: str, sizes: str = "kitti") -> np.ndarray:
    """A box size (length, width, height) (m) for a kind; the labelled classes with the statistics of the
    dataset ``sizes`` ("kitti" or "nuscenes", ``DATASET_SIZE_STATS``)."""
    stats = DATASET_SIZE_STATS[sizes]
    if kind in stats:
        mean, std = (np.array(v) for v in stats[kind])
        return np.clip(rng.normal(mean, std), mean - 2.5 * std, mean + 2.5 * std)
    if kind == "Pole":
        style = rng.choice(3, p=[0.3, 0.4, 0.3])
        r = [rng.uniform(0.08, 0.12), rng.uniform(0.04, 0.07), rng.uniform(0.08, 0.14)][style]
        h = [rng.uniform(0.8, 1.2), rng.uniform(1.9, 3.2), rng.uniform(4.5, 8.0)][style]
        wide = 0.6 if style == 1 else 2 * r  # sign plate
        return np.array([2 * r, wide, h])
    if kind == "Tree":
        rc = rng.uniform(0.7, 1.6)
        return np.array([2 * rc, 2 * rc, rng.uniform(1.8, 3.2) + rng.uniform(1.5, 3.5)])
    if kind == "Bin":
        return np.array([rng.uniform(0.5, 1.2), rng.uniform(0.5, 0.9), rng.uniform(0.8, 1.3)])
    if kind == "Trailer":
        return np.array([rng.uniform(2.5, 6.0), rng.uniform(1.6, 2.3), rng.uniform(1.2, 2.8)])
    if kind == "Van-like":
        return np.array([rng.uniform(4.8, 6.2), rng.uniform(1.9, 2.15), rng.uniform(2.0, 2.7)])
    raise ValueError(f"unknown object kind {kind!r}")


def object_parts(parts: PartList, rng: np.random.Generator, obj: SimObject) -> None:
    """The primitives of one object, inside its box (object frame: x along the heading, z from the box centre)."""
    l, w, h = obj.size
    c, yaw, k = obj.center, obj.yaw, obj.instance
    add = parts.part
    zb = -h / 2  # bottom of the box in the object frame

    def wheels(xs: tuple[float, ...], radius: float, width: float) -> None:
        # Recessed 2 cm behind the body's side: no coplanar faces (they would flicker between the two).
        for x in xs:
            for side in (1, -1):
                add(c, yaw, BOX, (x, side * (w / 2 - 0.02 - width / 2), zb + radius), (radius, width / 2, radius), k,
                    "tyre", np.array([0.06, 0.06, 0.06]))

    if obj.kind == "Car":
        paint = pick(rng, CAR_PAINT)
        r = 0.21 * h
        wheels((0.31 * l, -0.31 * l), r, 0.2)
        add(c, yaw, BOX, (0, 0, zb + 0.40 * h), (l / 2, w / 2, 0.22 * h), k, "paint", paint, paint)
        cab = rng.uniform(0.45, 0.6) * l
        add(c, yaw, BOX, (-0.06 * l, 0, zb + 0.81 * h), (cab / 2, 0.43 * w, 0.19 * h), k, "glass", jitter(rng, GLASS), paint)
    elif obj.kind == "Van-like":
        paint = pick(rng, CAR_PAINT[[0, 0, 2, 3, 5]])
        r = 0.15 * h
        wheels((0.32 * l, -0.32 * l), r, 0.2)
        body = 0.8 * l
        add(c, yaw, BOX, (-l / 2 + body / 2, 0, zb + 0.575 * h), (body / 2, w / 2, 0.425 * h), k, "paint", paint, paint)
        add(c, yaw, BOX, (l / 2 - 0.1 * l - 0.001, 0, zb + 0.37 * h), (0.1 * l, w / 2 - 0.02, 0.22 * h), k, "paint", paint, paint)
        add(c, yaw, BOX, (l / 2 - 0.2 * l - 0.05, 0, zb + 0.75 * h), (0.06, w / 2 - 0.05, 0.16 * h), k, "glass", jitter(rng, GLASS))
    elif obj.kind == "Trailer":
        paint = pick(rng, np.array([[0.85, 0.85, 0.85], [0.4, 0.4, 0.42], [0.15, 0.3, 0.15], [0.6, 0.45, 0.3]]))
        r = min(0.3, 0.2 * h)
        wheels((0.0,), r, 0.24)
        body = 0.8 * l
        add(c, yaw, BOX, (-l / 2 + body / 2, 0, zb + 0.6 * h), (body / 2, w / 2, 0.4 * h), k, "plastic", paint, paint * 0.7)
        add(c, yaw, BOX, (l / 2 - 0.1 * l, 0, zb + 0.22 * h), (0.1 * l, 0.05, 0.04), k, "metal", np.array([0.3, 0.3, 0.3]))
    elif obj.kind in ("Pedestrian", "Cyclist"):
        _person_parts(add, rng, obj)
    elif obj.kind == "Pole":
        r = l / 2
        metal = jitter(rng, np.array([0.55, 0.57, 0.6]), 0.1)
        if w > 2 * r + 1e-9:  # sign post: a plate at the top
            add(c, yaw, CYLINDER, (0, 0, 0), (r, r, h / 2), k, "metal", metal)
            sign = pick(rng, np.array([[0.8, 0.1, 0.1], [0.1, 0.25, 0.7], [0.95, 0.95, 0.95], [0.95, 0.8, 0.1]]))
            add(c, yaw, BOX, (0, 0, h / 2 - 0.3), (0.02, w / 2, 0.3), k, "metal", sign)
        else:
            add(c, yaw, CYLINDER, (0, 0, 0), (r, r, h / 2), k, "metal", metal)
    elif obj.kind == "Tree":
        rc = l / 2
        trunk_h = h * rng.uniform(0.4, 0.6)
        rt = rng.uniform(0.1, 0.25)
        add(c, yaw, CYLINDER, (0, 0, zb + trunk_h / 2), (rt, rt, trunk_h / 2), k, "bark", jitter(rng, np.array([0.35, 0.24, 0.15])))
        canopy = h - trunk_h + 0.2
        green = jitter(rng, np.array([0.2, 0.42, 0.15]), 0.15)
        add(c, yaw, CYLINDER, (0, 0, h / 2 - canopy / 2), (rc, rc, canopy / 2), k, "foliage", green, green * 0.6)
    elif obj.kind == "Bin":
        color = pick(rng, PLASTIC)
        add(c, yaw, BOX, (0, 0, 0), (l / 2, w / 2, h / 2), k, "plastic", color, color * 0.55)
    else:
        raise ValueError(f"unknown object kind {obj.kind!r}")


def _person_parts(add, rng: np.random.Generator, obj: SimObject) -> None:
    """Legs, torso, arms and head of a pedestrian, or a rider on a bicycle for a cyclist."""
    l, w, h = obj.size
    c, yaw, k = obj.center, obj.yaw, obj.instance
    zb = -h / 2
    shirt, trousers, skin, hair = pick(rng, CLOTH), pick(rng, TROUSERS), pick(rng, SKIN), pick(rng, HAIR)
    head_r = min(0.1, w / 4)
    torso_w = min(0.44, w - 0.2)  # the arms beside it stay inside the box
    if obj.kind == "Pedestrian":
        stride = rng.uniform(0.0, max(l / 2 - 0.12, 0.0))
        for side, step in ((1, stride), (-1, -stride)):
            add(c, yaw, BOX, (step * 0.5, side * 0.09, zb + 0.235 * h), (0.08, 0.07, 0.235 * h), k, "cloth", trousers)
        add(c, yaw, BOX, (0, 0, zb + 0.65 * h), (0.12, torso_w / 2, 0.18 * h), k, "cloth", shirt)
        swing = rng.uniform(-1, 1) * max(l / 2 - 0.1, 0.0)
        for side in (1, -1):
            sleeve = shirt if rng.random() < 0.5 else skin
            add(c, yaw, BOX, (side * swing * 0.4, side * (torso_w / 2 + 0.045), zb + 0.64 * h), (0.05, 0.04, 0.15 * h), k,
                "cloth", sleeve)
        add(c, yaw, CYLINDER, (0, 0, zb + 0.92 * h), (head_r, head_r, 0.08 * h), k, "skin", skin, hair)
        return
    # Cyclist: bicycle (two wheels, frame, handlebar) and a rider leaning forward.
    frame = pick(rng, np.array([[0.7, 0.1, 0.1], [0.1, 0.1, 0.1], [0.2, 0.3, 0.7], [0.8, 0.8, 0.8], [0.1, 0.5, 0.2]]))
    wheel_r = min(0.34, l / 5)
    for x in (l / 2 - wheel_r, -l / 2 + wheel_r):
        add(c, yaw, BOX, (x, 0, zb + wheel_r), (wheel_r, 0.03, wheel_r), k, "tyre", np.array([0.05, 0.05, 0.05]))
    add(c, yaw, BOX, (0, 0, zb + 0.5 * wheel_r * 2), (l / 2 - wheel_r, 0.03, 0.06), k, "metal", frame)
    add(c, yaw, BOX, (l / 2 - wheel_r - 0.05, 0, zb + 0.56 * h), (0.03, min(0.28, w / 2), 0.02), k, "metal", frame * 0.6)
    add(c, yaw, BOX, (-0.12 * l, 0, zb + 0.45 * h), (0.15, 0.12, 0.13 * h), k, "cloth", trousers)
    add(c, yaw, BOX, (-0.05 * l, 0, zb + 0.72 * h), (0.13, torso_w / 2, 0.14 * h), k, "cloth", shirt)
    add(c, yaw, BOX, (0.1 * l, 0, zb + 0.70 * h), (0.12 * l, torso_w / 2 - 0.03, 0.03), k, "cloth", shirt)
    helmet = pick(rng, CLOTH) if rng.random() < 0.6 else hair
    add(c, yaw, CYLINDER, (0.02 * l, 0, zb + 0.93 * h), (head_r, head_r, 0.07 * h), k, "skin", skin, helmet)
