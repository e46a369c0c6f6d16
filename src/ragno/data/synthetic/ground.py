"""The street surface: a sloped, gently undulating road between raised sidewalks, and its ray intersection.

The height field is smooth except at the two kerbs, so a ray's first hit is the first valid one of:
the road surface (Newton's method from the tilted plane, valid where the hit is on the road), the
kerb face (a vertical plane, valid between road and sidewalk height) and the sidewalk surface
(Newton again, beyond the kerb plane). A ray that left the road laterally did so through a kerb
plane and cannot come back, since the origin lies above the road.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ragno.data.synthetic.materials import M

Rays = tuple[np.ndarray, np.ndarray, np.ndarray]  # x, y, z components, mutually broadcastable
EPS = 1e-6  # smallest accepted hit distance (m): a ray does not hit the surface it starts on
_NEWTON_STEPS = 5
_NEWTON_TOL = 1e-6  # m: float64 ground hits must lie this close to the height field
_FLOAT32_TOL = 2e-3  # m: the same in float32 (which resolves heights to ~1e-5 of the range)


@dataclass(frozen=True)
class Ground:
    """The street surface: a gently sloped, undulating road between two raised sidewalks.

    Road height ``base(x, y) = z0 + sx x + sy y + a (sin(kx x + px) - sin px) + b (sin(ky y + py) - sin py)``
    (so ``base(0, 0) = z0``, the ground under the LiDAR). The road spans lateral street coordinate
    ``l = -x sin(street_yaw) + y cos(street_yaw)`` in ``[road_min, road_max]``; outside it the surface
    is ``kerb_height`` higher (sidewalks up to the buildings), with vertical kerb faces in between.

    Attributes:
        z0 (float): road height under the origin (m), minus the LiDAR mount height.
        slope (tuple[float, float]): sx, sy (rise / run).
        wave (tuple[float, ...]): a, kx, px, b, ky, py (m, rad/m, rad, m, rad/m, rad).
        street_yaw (float): direction of the street axis (rad).
        road_min, road_max (float): lateral extent of the road (m); the origin must lie inside it.
        kerb_height (float): sidewalk height above the road (m).
        lane_lines (tuple[float, ...]): lateral positions of the dashed lane markings (m).
    """

    z0: float
    slope: tuple[float, float]
    wave: tuple[float, float, float, float, float, float]
    street_yaw: float
    road_min: float
    road_max: float
    kerb_height: float
    lane_lines: tuple[float, ...] = ()

    def base(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Road-level height at (x, y), same shape (m)."""
        a, kx, px, b, ky, py = self.wave
        return (self.z0 + self.slope[0] * x + self.slope[1] * y
                + a * (np.sin(kx * x + px) - math.sin(px)) + b * (np.sin(ky * y + py) - math.sin(py)))

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(d base / dx, d base / dy) at (x, y)."""
        a, kx, px, b, ky, py = self.wave
        return self.slope[0] + a * kx * np.cos(kx * x + px), self.slope[1] + b * ky * np.cos(ky * y + py)

    def max_gradient(self) -> float:
        """Upper bound of |d base / dx| + |d base / dy| anywhere."""
        a, kx, _, b, ky, _ = self.wave
        return abs(self.slope[0]) + abs(self.slope[1]) + abs(a * kx) + abs(b * ky)

    def lateral(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Lateral street coordinate l (m, left positive)."""
        return -x * math.sin(self.street_yaw) + y * math.cos(self.street_yaw)

    def along(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Street coordinate s along the street axis (m)."""
        return x * math.cos(self.street_yaw) + y * math.sin(self.street_yaw)

    def on_road(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True where (x, y) lies on the road (not a sidewalk)."""
        lat = self.lateral(x, y)
        return (lat >= self.road_min) & (lat <= self.road_max)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Surface height at (x, y) including the sidewalks (m)."""
        return self.base(x, y) + np.where(self.on_road(x, y), 0.0, self.kerb_height)

    def marking(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True on the dashed lane lines (0.15 m wide, 3 m dashes every 9 m) of the road."""
        if not self.lane_lines:
            return np.zeros(np.shape(x), dtype=bool)
        lat = self.lateral(x, y)
        near = np.zeros(np.shape(lat), dtype=bool)
        for line in self.lane_lines:
            near |= np.abs(lat - line) < 0.075
        return near & (np.mod(self.along(x, y), 9.0) < 3.0)


def _newton(ground: Ground, o: Rays, d: Rays, offset: float | np.ndarray, t: np.ndarray, steps: int,
            tol: float, early: float | None = None) -> np.ndarray:
    """Refine ray distances t to the root of ``z(t) - base(x(t), y(t)) - offset``: up to ``steps`` Newton
    steps (fewer once every residual is below ``early``, default ``tol``), then NaN where the residual
    is above ``tol`` (m)."""
    early = tol if early is None else early
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for step in range(steps + 1):
            x, y = o[0] + t * d[0], o[1] + t * d[1]
            f = o[2] + t * d[2] - ground.base(x, y) - offset
            if step == steps or not (np.abs(f) > early).any():  # NaN (no root) does not count
                break
            gx, gy = ground.gradient(x, y)
            t = t - f / (d[2] - gx * d[0] - gy * d[1])
        t[~(np.abs(f) <= tol)] = np.nan
    return t


def _plane_start(ground: Ground, o: Rays, d: Rays, offset: float) -> np.ndarray:
    """Distance to the tilted plane ``z0 + offset + sx x + sy y`` (NaN when the ray moves away from it)."""
    sx, sy = ground.slope
    denom = sx * d[0] + sy * d[1] - d[2]
    num = o[2] - ground.z0 - offset - sx * o[0] - sy * o[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / denom
    t[~(denom > 1e-9)] = np.nan
    return t


def ground_distance(ground: Ground, o: Rays, d: Rays, t_max: float) -> tuple[np.ndarray, np.ndarray]:
    """First hit of rays with the ground (road, kerb faces, sidewalks).

    Solved in float32 (vectorised trigonometry is several times faster), then, for float64 rays,
    refined in float64 to a height residual below ``_NEWTON_TOL``.

    Args:
        o, d: origin and unit direction components (broadcastable; d sets the shape S); the origins'
            lateral coordinates must lie on the road, above it.
        t_max: largest distance of interest (m).

    Returns:
        t (ndarray[S], ``inf`` for no hit within t_max) and material (ndarray[S] int8: asphalt, marking,
        kerb or sidewalk).
    """
    if d[2].dtype == np.float32:
        return _ground_float32(ground, o, d, t_max, _FLOAT32_TOL)
    # Converged as far as float32 goes, one float64 step then reaches ~1e-8 m.
    t32, mat = _ground_float32(ground, tuple(np.asarray(a, np.float32) for a in o),
                               tuple(np.asarray(a, np.float32) for a in d), t_max, 2e-5)
    shape = d[2].shape
    out = np.full(shape, np.inf)
    hit = np.flatnonzero(np.isfinite(t32).ravel())
    if hit.size:
        oh = tuple(np.broadcast_to(a, shape).ravel()[hit] for a in o)
        dh = tuple(a.ravel()[hit] for a in d)
        m = mat.ravel()[hit]
        t = t32.ravel()[hit].astype(np.float64)
        kerb = m == M["kerb"]
        sw, cw = math.sin(ground.street_yaw), math.cos(ground.street_yaw)
        dl = -dh[0] * sw + dh[1] * cw
        edge = np.where(dl > 0, ground.road_max, ground.road_min)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(kerb, (edge - (-oh[0] * sw + oh[1] * cw)) / dl, t)  # a vertical plane: exact
        flat = np.flatnonzero(~kerb)
        offset = np.where(m[flat] == M["sidewalk"], ground.kerb_height, 0.0)
        t[flat] = _newton(ground, tuple(a[flat] for a in oh), tuple(a[flat] for a in dh), offset, t[flat], 1, _NEWTON_TOL)
        out.ravel()[hit] = np.where(np.isfinite(t) & (t <= t_max), t, np.inf)
    return out, mat


def _ground_float32(ground: Ground, o: Rays, d: Rays, t_max: float, early: float) -> tuple[np.ndarray, np.ndarray]:
    """``ground_distance`` in float32: hits within ``_FLOAT32_TOL`` of the height field, Newton steps until every
    residual is below ``early`` (m) or the steps run out."""
    shape = d[2].shape
    t = _newton(ground, o, d, 0.0, _plane_start(ground, o, d, 0.0), _NEWTON_STEPS, _FLOAT32_TOL, early)
    ox, oy = np.broadcast_to(o[0], shape), np.broadcast_to(o[1], shape)
    with np.errstate(invalid="ignore"):
        road = (t > EPS) & (t <= t_max) & ground.on_road(ox + t * d[0], oy + t * d[1])
    out = np.where(road, t, np.float32(np.inf))
    mat = np.full(shape, M["asphalt"], dtype=np.int8)
    # Rays that left the road (through a kerb plane, so they cannot come back to it): the kerb face or a sidewalk.
    rest = ~road
    if rest.any():
        oz = np.broadcast_to(o[2], shape)
        orr = (ox[rest], oy[rest], oz[rest])
        dr = (d[0][rest], d[1][rest], d[2][rest])
        sw, cw = math.sin(ground.street_yaw), math.cos(ground.street_yaw)
        l0 = -orr[0] * sw + orr[1] * cw
        dl = -dr[0] * sw + dr[1] * cw
        edge = np.where(dl > 0, np.float32(ground.road_max), np.float32(ground.road_min))
        with np.errstate(divide="ignore", invalid="ignore"):
            tk = (edge - l0) / dl
            above = orr[2] + tk * dr[2] - ground.base(orr[0] + tk * dr[0], orr[1] + tk * dr[1])
            ok = (tk > EPS) & (tk <= t_max)
            kerb = ok & (above >= 0) & (above < ground.kerb_height)
            up = np.flatnonzero(ok & (above >= ground.kerb_height))
        tr = np.full(tk.shape, np.inf, dtype=np.float32)
        mr = np.full(tk.shape, M["asphalt"], dtype=np.int8)
        tr[kerb], mr[kerb] = tk[kerb], M["kerb"]
        if up.size:
            ou, du = tuple(a[up] for a in orr), tuple(a[up] for a in dr)
            start = np.fmax(_plane_start(ground, ou, du, ground.kerb_height), tk[up])
            ts = _newton(ground, ou, du, ground.kerb_height, start, _NEWTON_STEPS, _FLOAT32_TOL, early)
            with np.errstate(invalid="ignore"):
                good = (ts >= tk[up] - 1e-4) & (ts <= t_max)
            tr[up[good]], mr[up[good]] = ts[good], M["sidewalk"]
        out[rest], mat[rest] = tr, mr
    hit = np.flatnonzero((mat == M["asphalt"]).ravel() & np.isfinite(out).ravel())
    if hit.size and ground.lane_lines:
        th = out.ravel()[hit]
        x = ox.ravel()[hit] + th * d[0].ravel()[hit]
        y = oy.ravel()[hit] + th * d[1].ravel()[hit]
        mat.ravel()[hit[ground.marking(x, y)]] = M["marking"]
    return out, mat


def ground_normal(ground: Ground, p: np.ndarray, material: np.ndarray) -> np.ndarray:
    """Upward unit normals ndarray[3, G] of the ground surface at points p (ndarray[3, G]); kerb faces face the road."""
    gx, gy = ground.gradient(p[0], p[1])
    inv = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
    n = np.stack([-gx * inv, -gy * inv, inv])
    kerb = np.flatnonzero(material == M["kerb"])
    if kerb.size:
        lat = ground.lateral(p[0, kerb], p[1, kerb])
        side = np.where(lat > (ground.road_min + ground.road_max) / 2, -1.0, 1.0)  # towards the road
        n[0, kerb] = side * -math.sin(ground.street_yaw)
        n[1, kerb] = side * math.cos(ground.street_yaw)
        n[2, kerb] = 0.0
    return n
