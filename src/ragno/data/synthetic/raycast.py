"""One vectorised first-hit ray caster shared by the LiDAR and the cameras.

A scene is a small set of primitives, oriented boxes (yaw only) and vertical cylinders, on the
ground height field of ``ground``. Rays come as an R x C ``RayGrid`` (LiDAR lasers x firings, image rows x columns).
``cast`` returns, per ray, the distance to the FIRST surface hit, which primitive it was and its
material; ``surface`` adds the hit points and normals. Because the LiDAR and the cameras go
through the same function, image and LiDAR agree on occlusion by construction.

Cost is primitives x rays, so the caller passes, per primitive, the rectangle(s) of the grid that
can possibly hit it (``rects_from_bounds``: the LiDAR rows / columns of its angular bounds, the
pixels of its projected bounding box); the ground is tested on the rows that point low enough.
Geometry is NumPy in the LiDAR / ego frame (x forward, y left, z up, metres), in the grid's
precision: float64 for the LiDAR (points on the surfaces to < 1e-3 m), float32 for the cameras.
Arrays are planar (one array per coordinate): NumPy is several times slower on [N, 3] layouts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ragno.data.synthetic.ground import EPS, Ground, Rays, ground_distance, ground_normal

BOX, CYLINDER = 0, 1
#: ``Hits.prim`` of rays that hit nothing within range, and of rays that hit the ground.
SKY, GROUND = -1, -2
_GROUND_BAND = 1 << 15  # rays per band of the ground test (temporaries stay in cache)


@dataclass(frozen=True, eq=False)
class Primitives:
    """Q boxes and vertical cylinders.

    Attributes:
        kind (ndarray[Q] int8): ``BOX`` or ``CYLINDER``.
        center (ndarray[Q, 3]): centre x, y, z (m).
        half (ndarray[Q, 3]): box: half length, half width, half height along its own axes;
            cylinder: radius, radius, half height (m).
        yaw (ndarray[Q]): box heading around z (rad); 0 for cylinders.
        instance (ndarray[Q] int32): object instance, -1 for buildings.
        material (ndarray[Q] int8): index into ``materials.MATERIALS``.
        color (ndarray[Q, 3] float32): base RGB in [0, 1].
        color2 (ndarray[Q, 3] float32): second RGB for two-tone textures (windows, hair, lights ...).
    """

    kind: np.ndarray
    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    instance: np.ndarray
    material: np.ndarray
    color: np.ndarray
    color2: np.ndarray

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    def footprint(self) -> np.ndarray:
        """Corners of each primitive's ground footprint, ndarray[Q, 4, 2] (m); a cylinder's is its bounding square."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        sign = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
        local = sign[None] * self.half[:, None, :2]
        x = c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
        y = s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
        return np.stack([x, y], axis=-1) + self.center[:, None, :2]

    def corners(self) -> np.ndarray:
        """The 8 corners of each primitive's bounding box, ndarray[Q, 8, 3] (m): bottom 4 then top 4."""
        foot = self.footprint()
        z = self.center[:, 2:3]
        h = self.half[:, 2:3]
        bottom = np.concatenate([foot, np.broadcast_to(z - h, foot.shape[:2])[..., None]], axis=-1)
        top = np.concatenate([foot, np.broadcast_to(z + h, foot.shape[:2])[..., None]], axis=-1)
        return np.concatenate([bottom, top], axis=1)


@dataclass(frozen=True, eq=False)
class Hits:
    """First hit of each of the N = R * C rays of a ``RayGrid`` (flat, row-major).

    Attributes:
        t (ndarray[N]): distance along the (unit) ray (m), ``inf`` for no hit within range; in the
            grid's precision.
        prim (ndarray[N] int32): primitive index, ``GROUND`` or ``SKY``.
        instance (ndarray[N] int32): object instance hit, -1 for ground, buildings and sky.
        material (ndarray[N] int8): index into ``materials.MATERIALS`` (-1 for sky).
        silhouettes (dict[int, int]): when asked, per object instance the number of rays that hit it
            when it is alone in the scene (its unoccluded silhouette).
    """

    t: np.ndarray
    prim: np.ndarray
    instance: np.ndarray
    material: np.ndarray
    silhouettes: dict[int, int]


@dataclass(frozen=True, eq=False)
class RayGrid:
    """R x C rays, e.g. LiDAR lasers x firings or image rows x columns.

    Attributes:
        origin (ndarray[R, 3]): origin of each row's rays (m).
        d (ndarray[3, R, C]): x, y, z components of the unit directions; float32 or float64, the
            precision the cast runs in.
    """

    origin: np.ndarray
    d: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.d.shape[1]), int(self.d.shape[2])





def _sub(grid: RayGrid, r0: int, r1: int, c0: int, c1: int) -> tuple[Rays, Rays]:
    """Origins ((rows, 1) each) and directions ((rows, cols) each) of a rectangle of the grid."""
    o = grid.origin[r0:r1].astype(grid.d.dtype)
    d = grid.d[:, r0:r1, c0:c1]
    return (o[:, 0:1], o[:, 1:2], o[:, 2:3]), (d[0], d[1], d[2])


def box_distance(o: Rays, d: Rays, center: np.ndarray, half: np.ndarray, yaw: float) -> np.ndarray:
    """Entry distance of rays into an oriented box (``inf`` for a miss, or a box behind or around the origin).

    Args:
        o, d: origin and unit direction components (broadcastable arrays, m).
        center (ndarray[3]), half (ndarray[3]): box centre and half sizes along its own axes (m). yaw: heading (rad).
    """
    c, s = math.cos(yaw), math.sin(yaw)
    cx, cy, cz = (float(v) for v in center)  # Python floats keep float32 rays in float32
    hx, hy, hz = (float(v) for v in half)
    rx, ry, rz = o[0] - cx, o[1] - cy, o[2] - cz
    lox, loy = c * rx + s * ry, c * ry - s * rx
    with np.errstate(divide="ignore", invalid="ignore"):
        ix = 1.0 / (c * d[0] + s * d[1])
        iy = 1.0 / (c * d[1] - s * d[0])
        iz = 1.0 / d[2]
        a1, a2 = (-hx - lox) * ix, (hx - lox) * ix
        enter, leave = np.minimum(a1, a2), np.maximum(a1, a2)
        a1, a2 = (-hy - loy) * iy, (hy - loy) * iy
        np.maximum(enter, np.minimum(a1, a2), out=enter)
        np.minimum(leave, np.maximum(a1, a2), out=leave)
        a1, a2 = (-hz - rz) * iz, (hz - rz) * iz
        np.maximum(enter, np.minimum(a1, a2), out=enter)
        np.minimum(leave, np.maximum(a1, a2), out=leave)
        enter[(enter > leave) | (enter <= EPS)] = np.inf
    return enter


def cylinder_distance(o: Rays, d: Rays, center: np.ndarray, radius: float, half_height: float) -> np.ndarray:
    """Entry distance of rays into a vertical cylinder, caps included (``inf`` for a miss); arguments as ``box_distance``."""
    rx, ry, rz = o[0] - float(center[0]), o[1] - float(center[1]), o[2] - float(center[2])
    radius, half_height = float(radius), float(half_height)
    dx, dy = d[0], d[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        a = dx * dx + dy * dy
        bh = rx * dx + ry * dy
        cc = rx * rx + ry * ry - radius * radius
        root = np.sqrt(bh * bh - a * cc)  # NaN where the ray's line misses the circle
        enter = (-bh - root) / a
        leave = (-bh + root) / a
        iz = 1.0 / d[2]
        a1, a2 = (-half_height - rz) * iz, (half_height - rz) * iz
        np.maximum(enter, np.minimum(a1, a2), out=enter)
        np.minimum(leave, np.maximum(a1, a2), out=leave)
        enter[~(enter <= leave) | ~(enter > EPS)] = np.inf
    return enter


def rects_from_bounds(row_lo: np.ndarray, row_hi: np.ndarray, col_lo: np.ndarray, col_hi: np.ndarray,
                      shape: tuple[int, int], wrap: bool) -> np.ndarray:
    """Per-primitive rectangles of a ray grid from inclusive index bounds, as rows (q, r0, r1, c0, c1), half-open.

    Args:
        row_lo, row_hi, col_lo, col_hi (ndarray[Q] int): inclusive bounds (any range; empty when lo > hi).
        shape: (R, C) of the grid.
        wrap: columns wrap round (a 360-degree LiDAR row): a rectangle across the seam becomes two;
            otherwise they are clipped to the grid.

    Returns:
        ndarray[K, 5] int64, sorted by q; primitives whose rectangle is empty have no row.
    """
    n_rows, n_cols = shape
    q = np.arange(row_lo.size)
    r0, r1 = np.maximum(row_lo, 0), np.minimum(row_hi, n_rows - 1) + 1
    if not wrap:
        c0, c1 = np.maximum(col_lo, 0), np.minimum(col_hi, n_cols - 1) + 1
        out = np.stack([q, r0, r1, c0, c1], axis=1)
    else:
        full = col_hi - col_lo + 1 >= n_cols
        c0 = np.where(full, 0, np.mod(col_lo, n_cols))
        span = np.where(full, n_cols, col_hi - col_lo + 1)
        end = c0 + span
        first = np.stack([q, r0, r1, c0, np.minimum(end, n_cols)], axis=1)
        second = np.stack([q, r0, r1, np.zeros_like(c0), end - n_cols], axis=1)[end > n_cols]
        out = np.concatenate([first, second])
        out = out[np.argsort(out[:, 0], kind="stable")]
    keep = (out[:, 2] > out[:, 1]) & (out[:, 4] > out[:, 3])
    return out[keep].astype(np.int64)


def cast(grid: RayGrid, prims: Primitives, ground: Ground, rects: np.ndarray, t_max: float,
         silhouettes: bool = False) -> Hits:
    """First hit of every ray of the grid among the ground and the primitives.

    Args:
        grid: the R x C rays.
        prims: the Q primitives.
        ground: the street surface, tested on every row with a ray low enough to reach it.
        rects (ndarray[K, 5] int): (q, r0, r1, c0, c1): primitive q is tested only on rows r0:r1, columns
            c0:c1 (``rects_from_bounds``); together they must cover every ray that hits it.
        t_max: hits farther than this (m) do not count.
        silhouettes: also count, per object instance, the rays that hit it when it is alone.

    Returns:
        ``Hits`` of the R * C rays, row-major.
    """
    n_rows, n_cols = grid.shape
    dtype = grid.d.dtype
    best = np.full((n_rows, n_cols), np.inf, dtype=dtype)
    prim = np.full((n_rows, n_cols), SKY, dtype=np.int32)
    material = np.full((n_rows, n_cols), -1, dtype=np.int8)
    # The ground, in bands of rows, on the rows with a ray low enough to reach the steepest uphill stretch.
    low = np.flatnonzero(grid.d[2].min(axis=1) < ground.max_gradient() + 1e-6)
    band = max(1, _GROUND_BAND // n_cols)
    for start in range(0, low.size, band):
        rows = low[start:start + band]
        r0, r1 = int(rows[0]), int(rows[-1]) + 1
        o, d = _sub(grid, r0, r1, 0, n_cols)
        tg, mg = ground_distance(ground, o, d, t_max)
        hit = np.isfinite(tg)
        best[r0:r1][hit], prim[r0:r1][hit], material[r0:r1][hit] = tg[hit], GROUND, mg[hit]
    limit = np.where(np.isfinite(best), best, np.asarray(t_max, dtype=dtype))
    masks: dict[int, tuple[np.ndarray, int, int]] = {}
    if silhouettes:
        inst = prims.instance[rects[:, 0]] if rects.size else np.zeros(0, dtype=np.int32)
        for k in np.unique(inst[inst >= 0]):
            r = rects[inst == k]
            r0, c0 = int(r[:, 1].min()), int(r[:, 3].min())
            masks[int(k)] = (np.zeros((int(r[:, 2].max()) - r0, int(r[:, 4].max()) - c0), dtype=bool), r0, c0)
    for q, r0, r1, c0, c1 in rects.tolist():
        o, d = _sub(grid, r0, r1, c0, c1)
        if prims.kind[q] == BOX:
            t = box_distance(o, d, prims.center[q], prims.half[q], float(prims.yaw[q]))
        else:
            t = cylinder_distance(o, d, prims.center[q], float(prims.half[q, 0]), float(prims.half[q, 2]))
        if silhouettes and prims.instance[q] >= 0:
            mask, mr, mc = masks[int(prims.instance[q])]
            mask[r0 - mr:r1 - mr, c0 - mc:c1 - mc] |= t <= t_max
        lim = limit[r0:r1, c0:c1]
        win = t < lim
        lim[win] = t[win]
        prim[r0:r1, c0:c1][win] = q
    counts = {k: int(m.sum()) for k, (m, _, _) in masks.items()}
    solid = prim >= 0
    best[solid] = limit[solid]
    if len(prims):
        q = np.maximum(prim, 0)
        material = np.where(solid, prims.material[q], material)
        instance = np.where(solid, prims.instance[q], -1).astype(np.int32)
    else:
        instance = np.full(prim.shape, -1, dtype=np.int32)
    return Hits(best.ravel(), prim.ravel(), instance.ravel(), material.ravel(), counts)


@dataclass(frozen=True, eq=False)
class Surface:
    """Geometry at the first hits of N rays, planar (one array per coordinate).

    Attributes:
        p (ndarray[3, N]): hit point (m); the ray origin for rays that hit nothing.
        n (ndarray[3, N]): unit outward normal (0 for no hit).
        local (ndarray[3, N]): hit point in the primitive's own frame divided by its half sizes, in
            [-1, 1] (0 for the ground and no hit).
        local_normal (ndarray[3, N]): normal in the primitive's own frame (0 for the ground and no hit).
    """

    p: np.ndarray
    n: np.ndarray
    local: np.ndarray
    local_normal: np.ndarray


def surface(grid: RayGrid, hits: Hits, prims: Primitives, ground: Ground, rays: np.ndarray | None = None) -> Surface:
    """Points, normals and primitive-frame coordinates of the first hits (``Hits`` of ``grid``).

    Args:
        rays (ndarray[M] int | None): flat indices of the rays wanted (default all N); the ``Surface``
            arrays then have M columns.
    """
    n_rows, n_cols = grid.shape
    dtype = grid.d.dtype
    if rays is None:  # all rays: views, no gathers
        prim, mat, tr = hits.prim, hits.material, hits.t
        d = grid.d.reshape(3, -1)
        same = bool((grid.origin == grid.origin[0]).all())
        o = [grid.origin[0, k] if same else np.repeat(grid.origin[:, k], n_cols) for k in range(3)]
    else:
        prim, mat, tr = hits.prim[rays], hits.material[rays], hits.t[rays]
        d = [grid.d[k].ravel()[rays] for k in range(3)]
        o = [grid.origin[rays // n_cols, k] for k in range(3)]
    t = np.where(np.isfinite(tr), tr, 0).astype(dtype)
    p = np.stack([np.asarray(o[k], dtype=dtype) + t * d[k] for k in range(3)])
    n = np.zeros_like(p)
    local = np.zeros_like(p)
    nl = np.zeros_like(p)
    obj = np.flatnonzero(prim >= 0)
    if obj.size:
        q = prim[obj].astype(np.intp)
        c, s = np.cos(prims.yaw).astype(dtype)[q], np.sin(prims.yaw).astype(dtype)[q]
        center, half = prims.center.T.astype(dtype), prims.half.T.astype(dtype)  # (3, Q): 1-D takes are fast
        rx, ry, rz = (p[k, obj] - center[k][q] for k in range(3))
        ux, uy, uz = (c * rx + s * ry) / half[0][q], (c * ry - s * rx) / half[1][q], rz / half[2][q]
        ax, ay, az = np.abs(ux), np.abs(uy), np.abs(uz)
        # Box: the face is the saturated local coordinate.
        isx = (ax >= ay) & (ax >= az)
        isy = ~isx & (ay >= az)
        isz = ~(isx | isy)
        mx, my, mz = isx * np.sign(ux), isy * np.sign(uy), isz * np.sign(uz)
        cyl = prims.kind[q] == CYLINDER
        if cyl.any():  # cylinder (yaw 0): a cap when the height is more saturated than the radius
            rho = np.hypot(ux[cyl], uy[cyl])
            cap = az[cyl] > rho
            safe = np.maximum(rho, 1e-12)
            mx[cyl] = np.where(cap, 0, ux[cyl] / safe)
            my[cyl] = np.where(cap, 0, uy[cyl] / safe)
            mz[cyl] = np.where(cap, np.sign(uz[cyl]), 0)
        local[0, obj], local[1, obj], local[2, obj] = ux, uy, uz
        nl[0, obj], nl[1, obj], nl[2, obj] = mx, my, mz
        n[0, obj], n[1, obj], n[2, obj] = c * mx - s * my, s * mx + c * my, mz
    g = np.flatnonzero(prim == GROUND)
    if g.size:
        n[:, g] = ground_normal(ground, p[:, g], mat[g])
    return Surface(p=p, n=n, local=local, local_normal=nl)
