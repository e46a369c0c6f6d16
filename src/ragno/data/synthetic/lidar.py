"""Rotating multi-laser LiDAR simulated by ray casting: presets, culling and the scan in KITTI order.

Laser k fires from ``(0, 0, laser_heights[k])`` at elevation ``elevations_deg[k]``, once per azimuth
step ``(j + 1/2) * res`` counter-clockwise from straight ahead, all the way round. The points are
stored laser row after laser row, top laser first, each row in firing order, as a KITTI ``.bin``
scan is, so ``ragno.data.layers.layers_from_order`` recovers the rows.

Returns: first hit within ``max_range`` (and beyond ``min_range``), range noise along the ray,
independent dropouts, intensity ``reflectivity(material) * (0.35 + 0.65 |cos incidence|)`` plus a
little noise (lane markings are retro-reflective).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ragno.data.synthetic.materials import REFLECTIVITY
from ragno.data.synthetic.raycast import Hits, RayGrid, cast, rects_from_bounds, surface
from ragno.data.synthetic.records import SimConfig
from ragno.data.synthetic.scene import Scene
from ragno.data.synthetic.sensors import PRESETS, SensorPreset
from ragno.errors import ConfigError

_ANGLE_MARGIN = math.radians(0.05)  # widen the culling bounds: rays at the boundary must be tested


@dataclass(frozen=True, eq=False)
class LidarScan:
    """One simulated revolution.

    Attributes:
        points (ndarray[P, 4] float32): x, y, z (m), intensity [0, 1], in scan order (row by row, top laser first).
        ring (ndarray[P] int64): laser row, 0 = top.
        point_instance (ndarray[P] int32): object instance hit, -1 for ground / buildings.
        material (ndarray[P] int8): material hit (``materials.MATERIALS``).
        prim (ndarray[P] int32): primitive hit (``raycast.GROUND`` for the ground).
        distance (ndarray[P] float64): true distance from the laser's origin to the surface (m), before noise.
    """

    points: np.ndarray
    ring: np.ndarray
    point_instance: np.ndarray
    material: np.ndarray
    prim: np.ndarray
    distance: np.ndarray


def make_sensor(config: SimConfig) -> SensorPreset:
    """The preset ``config.sensor`` with the config's overrides (elevation table, resolution, noise, dropout)."""
    sensor = PRESETS[config.sensor]
    if config.elevations_deg is not None:
        el = tuple(float(e) for e in config.elevations_deg)
        sensor = replace(sensor, name="custom", elevations_deg=el, laser_heights=(0.0,) * len(el))
    for name in ("azimuth_res_deg", "range_noise", "dropout"):
        value = getattr(config, name)
        if value is not None:
            sensor = replace(sensor, **{name: float(value)})
    if not 0 < sensor.azimuth_res_deg <= 5 or sensor.range_noise < 0 or not 0 <= sensor.dropout < 1:
        raise ConfigError(f"synthetic data config: bad LiDAR settings {sensor}")
    return sensor


def ray_grid(sensor: SensorPreset) -> tuple[RayGrid, np.ndarray, np.ndarray]:
    """The R lasers x C firings as a ``RayGrid`` (float64) in scan order, with the elevations ndarray[R] and
    azimuths ndarray[C] (rad)."""
    el = np.radians(np.asarray(sensor.elevations_deg, dtype=np.float64))
    cols = int(round(360.0 / sensor.azimuth_res_deg))
    az = (np.arange(cols) + 0.5) * (2 * math.pi / cols)
    ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
    d = np.stack(np.broadcast_arrays(ce * np.cos(az), ce * np.sin(az), se))
    origin = np.zeros((el.size, 3))
    origin[:, 2] = np.asarray(sensor.laser_heights)
    return RayGrid(origin=origin, d=np.ascontiguousarray(d)), el, az


def lidar_rects(scene: Scene, sensor: SensorPreset, el: np.ndarray, cols: int) -> np.ndarray:
    """Per primitive, the rectangle(s) of (laser rows, firing columns) inside its angular bounding box seen from
    the lasers, as ``rects_from_bounds`` rows."""
    prims = scene.prims
    if len(prims) == 0:
        return np.zeros((0, 5), dtype=np.int64)
    foot = prims.footprint()  # (Q, 4, 2)
    az_c = np.arctan2(prims.center[:, 1], prims.center[:, 0])
    rel = np.angle(np.exp(1j * (np.arctan2(foot[..., 1], foot[..., 0]) - az_c[:, None])))
    # Horizontal distance from the z axis to the footprint (0 when it surrounds the axis).
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    lx = np.abs(c * prims.center[:, 0] + s * prims.center[:, 1])
    ly = np.abs(s * prims.center[:, 0] - c * prims.center[:, 1])
    r_min = np.hypot(np.maximum(lx - prims.half[:, 0], 0), np.maximum(ly - prims.half[:, 1], 0))
    r_max = np.linalg.norm(foot, axis=-1).max(axis=1)
    around = r_min < 0.5
    step = 2 * math.pi / cols
    a_lo = az_c + rel.min(axis=1) - _ANGLE_MARGIN
    a_hi = az_c + rel.max(axis=1) + _ANGLE_MARGIN
    col_lo = np.where(around, 0, np.ceil(a_lo / step - 0.5)).astype(np.int64)
    col_hi = np.where(around, cols - 1, np.floor(a_hi / step - 0.5)).astype(np.int64)
    h = np.asarray(sensor.laser_heights)
    top = prims.center[:, 2] + prims.half[:, 2] - h.min()
    bottom = prims.center[:, 2] - prims.half[:, 2] - h.max()
    r_lo = np.maximum(r_min, 1e-3)
    e_hi = np.where(top > 0, np.arctan2(top, r_lo), np.arctan2(top, r_max)) + _ANGLE_MARGIN
    e_lo = np.where(bottom < 0, np.arctan2(bottom, r_lo), np.arctan2(bottom, r_max)) - _ANGLE_MARGIN
    e_hi = np.where(around, math.pi / 2, e_hi)
    e_lo = np.where(around, -math.pi / 2, e_lo)
    # Rows are sorted by decreasing elevation: row_lo is the first with el <= e_hi, row_hi the last with el >= e_lo.
    row_lo = np.searchsorted(-el, -e_hi, side="left")
    row_hi = np.searchsorted(-el, -e_lo, side="right") - 1
    return rects_from_bounds(row_lo, row_hi, col_lo, col_hi, (el.size, cols), wrap=True)


def cast_lidar(scene: Scene, sensor: SensorPreset) -> tuple[Hits, RayGrid]:
    """First hits of every laser ray (no noise, no dropout): ``Hits`` of the R*C rays in scan order, and the rays."""
    grid, el, az = ray_grid(sensor)
    rects = lidar_rects(scene, sensor, el, az.size)
    return cast(grid, scene.prims, scene.ground, rects, t_max=sensor.max_range), grid


def scan(scene: Scene, sensor: SensorPreset, rng: np.random.Generator, object_return: tuple[float, float] | None = None,
         intensity_scale: float = 1.0) -> LidarScan:
    """One revolution of ``sensor`` in ``scene``: noisy returns in KITTI scan order.

    Args:
        object_return: ``(dark_fraction, falloff_m)``: the ray drop on objects of ``SimConfig.object_return``
            (per object a factor q, a ray at range r returns with probability q exp(-r / falloff_m)); None: off.
        intensity_scale: factor on every intensity (before clipping to [0, 1]).

    Raises:
        ConfigError: a laser row has no return at all (an elevation table that looks only at the sky),
            which would make the rows unrecoverable from the scan order.
    """
    hits, grid = cast_lidar(scene, sensor)
    cols = grid.shape[1]
    returned = np.flatnonzero(np.isfinite(hits.t) & (hits.t >= sensor.min_range))
    idx = returned[rng.random(returned.size) >= sensor.dropout]
    if object_return is not None:
        dark, falloff = object_return
        n_obj = len(scene.objects)
        q = np.where(rng.random(n_obj) < dark, rng.uniform(0.0, 0.15, n_obj), rng.uniform(0.5, 1.0, n_obj))
        inst = hits.instance[idx]
        on = (inst >= 0) & (inst < n_obj)
        keep = np.ones(idx.size, dtype=bool)
        keep[on] = rng.random(int(on.sum())) < q[inst[on]] * np.exp(-hits.t[idx][on] / falloff)
        idx = idx[keep]
    ring = idx // cols
    empty = np.flatnonzero(np.bincount(ring, minlength=sensor.num_layers) == 0)
    if empty.size:
        raise ConfigError(
            f"synthetic LiDAR {sensor.name}: laser rows {empty.tolist()} (elevations "
            f"{[sensor.elevations_deg[i] for i in empty]} deg) have no return in this scene"
        )
    t = hits.t[idx]
    noisy = t + rng.standard_normal(idx.size) * sensor.range_noise
    surf = surface(grid, hits, scene.prims, scene.ground, idx)
    d = [grid.d[k].ravel()[idx] for k in range(3)]
    points = np.empty((idx.size, 4), dtype=np.float32)
    for k in range(3):
        points[:, k] = grid.origin[ring, k] + noisy * d[k]
    cos_inc = np.abs(surf.n[0] * d[0] + surf.n[1] * d[1] + surf.n[2] * d[2])
    glint = rng.standard_normal(idx.size, dtype=np.float32) * np.float32(0.03)
    points[:, 3] = np.clip((REFLECTIVITY[hits.material[idx]] * (0.35 + 0.65 * cos_inc) + glint) * np.float32(intensity_scale), 0.0, 1.0)
    return LidarScan(
        points=points,
        ring=ring.astype(np.int64),
        point_instance=hits.instance[idx].astype(np.int32),
        material=hits.material[idx],
        prim=hits.prim[idx],
        distance=t,
    )
