"""Colours of the first hits of camera rays: procedural textures per material, sun + sky light, haze.

Appearance is what lets an image network tell classes apart, so each class has its own look, varied
per instance by the colours drawn in ``scene``: cars have body paint, a dark glass cabin with a
painted roof and pillars, red rear and white front lights, a number plate, black wheels with grey
hubs; persons have trousers / shirt / skin bands with hair or a helmet on top; poles are grey metal
with a highlight; trees have streaked bark and blotchy foliage; buildings have rows of windows
(some lit) and shop fronts; the road has asphalt grain and dashed lane lines, sidewalks paving
joints. Light: ambient (a little more from the sky), the sun's diffuse term, a specular highlight
on paint, glass and metal, and haze towards the horizon colour with distance.

Arrays are planar ([3, N]) and float32: NumPy is several times slower on [N, 3] layouts.
"""

from __future__ import annotations

import numpy as np

from ragno.data.synthetic.materials import M
from ragno.data.synthetic.raycast import GROUND, SKY, Hits, Surface
from ragno.data.synthetic.scene import Scene

_HAZE = 350.0  # m: distance at which 63 % of the colour is the horizon's
F32 = np.float32


def cell_hash(*coords: np.ndarray) -> np.ndarray:
    """A pseudo-random value in [0, 1) per integer cell (integer-valued float arrays, same shape)."""
    s = coords[0] * F32(12.9898)
    for c, k in zip(coords[1:], (78.233, 37.719, 4.581)):
        s = s + c * F32(k)
    v = np.sin(s.astype(F32)) * F32(437.585)
    return v - np.floor(v)


def _mod(x: np.ndarray, m: float) -> np.ndarray:
    """x mod m in [0, m) (``np.mod`` is ~5x slower)."""
    return x - np.floor(x * F32(1.0 / m)) * F32(m)


def _ground(scene: Scene, idx: np.ndarray, p: np.ndarray, mat: np.ndarray, out: np.ndarray) -> None:
    """Write the RGB of ground hits idx (ndarray[G]) into out (ndarray[3, N])."""
    g, light = scene.ground, scene.light
    x, y = p[0, idx], p[1, idx]
    m = mat[idx]
    fine = cell_hash(np.floor(x * F32(8.0)), np.floor(y * F32(8.0)))
    coarse = cell_hash(np.floor(x * F32(0.33)), np.floor(y * F32(0.33)), np.ones_like(x))
    tone = F32(0.82) + F32(0.25) * fine + F32(0.12) * coarse
    rgb = np.stack([F32(c) * tone for c in light.road])
    mark = m == M["marking"]
    rgb[:, mark] = F32(0.88) * (F32(0.93) + F32(0.07) * fine[mark])
    kerb = m == M["kerb"]
    rgb[:, kerb] = np.array([0.70, 0.70, 0.68], dtype=F32)[:, None] * (F32(0.9) + F32(0.1) * fine[kerb])
    walk = np.flatnonzero(m == M["sidewalk"])
    if walk.size:
        s, lat = g.along(x[walk], y[walk]), g.lateral(x[walk], y[walk])
        joint = (_mod(s, 0.5) < 0.03) | (_mod(lat, 0.5) < 0.03)
        tile = cell_hash(np.floor(s * F32(2.0)), np.floor(lat * F32(2.0)), np.full_like(s, 2.0))
        shade = (F32(0.9) + F32(0.15) * tile) * np.where(joint, F32(0.7), F32(1.0))
        rgb[:, walk] = np.array(light.walk, dtype=F32)[:, None] * shade
    out[:, idx] = rgb


def _objects(scene: Scene, hits: Hits, surf: Surface, out: np.ndarray) -> None:
    """Write the RGB (albedo) of primitive hits into out (ndarray[3, N]), material by material."""
    prims = scene.prims
    mat = hits.material
    obj = hits.prim >= 0
    q = np.maximum(hits.prim, 0)
    color = prims.color.T.astype(F32)
    color2 = prims.color2.T.astype(F32)
    half = prims.half.T.astype(F32)
    for k in range(3):
        out[k] = np.where(obj, color[k][q], out[k])
    u, nl = surf.local, surf.local_normal

    def take(m: str) -> np.ndarray:
        return np.flatnonzero(obj & (mat == M[m]))

    idx = take("facade")
    if idx.size:
        qi = q[idx]
        side = np.abs(nl[2, idx]) < 0.5
        across = np.where(np.abs(nl[1, idx]) > 0.5, u[0, idx] * half[0][qi], u[1, idx] * half[1][qi])
        above = (u[2, idx] + F32(1.0)) * half[2][qi] - F32(1.0)  # the block starts 1 m under the ground
        floor_z = _mod(above, 3.1)
        a27 = _mod(across, 2.7)
        a60 = _mod(across, 6.0)
        upper = (above > 3.3) & (floor_z > 0.9) & (floor_z < 2.3) & (a27 > 0.7) & (a27 < 1.9)
        shop = (above > 0.5) & (above < 2.8) & (a60 > 0.6) & (a60 < 4.6)
        win = side & (upper | shop)
        lit = cell_hash(np.floor(across * F32(1 / 2.7)), np.floor(above * F32(1 / 3.1)), qi.astype(F32))
        grain = F32(0.92) + F32(0.08) * cell_hash(np.floor(across * F32(3.3)), np.floor(above * F32(3.3)))
        factor = np.where(side, grain, F32(0.55))
        glass = F32(0.7) + F32(0.8) * lit
        for k in range(3):
            out[k, idx] = np.where(win, color2[k][qi] * glass, out[k, idx] * factor)

    idx = take("paint")
    if idx.size:
        uy, uz, nx = u[1, idx], u[2, idx], nl[0, idx]
        lamp = (np.abs(uy) > 0.55) & (uz > 0.1) & (uz < 0.7)
        plate = (np.abs(uy) < 0.22) & (uz > -0.55) & (uz < -0.15)
        front, rear = nx > 0.7, nx < -0.7
        col = out[:, idx]
        col[:, (front | rear) & plate] = np.array([[0.9], [0.9], [0.85]], dtype=F32)
        col[:, front & lamp] = np.array([[0.95], [0.95], [0.85]], dtype=F32)
        col[:, rear & lamp] = np.array([[0.75], [0.05], [0.05]], dtype=F32)
        col[:, uz < -0.75] *= F32(0.45)  # dark sill / bumper
        out[:, idx] = col

    idx = take("glass")
    if idx.size:
        ux, uz, ny, nz = u[0, idx], u[2, idx], nl[1, idx], nl[2, idx]
        pillar = (nz > 0.7) | (np.abs(ux) > 0.92) | (uz < -0.82) | ((np.abs(ny) > 0.7) & (np.abs(ux) < 0.06))
        for k in range(3):
            out[k, idx] = np.where(pillar, color2[k][q[idx]], out[k, idx])

    idx = take("tyre")
    if idx.size:
        r = np.hypot(u[0, idx], u[2, idx])
        thin = half[1][q[idx]] < 0.05  # a bicycle wheel: a ring with spokes, not a solid disc with a hub
        hub = (np.abs(nl[1, idx]) > 0.7) & (r < np.where(thin, F32(0.82), F32(0.45)))
        spokes = thin & (cell_hash(np.floor(np.arctan2(u[2, idx], u[0, idx]) * F32(5.0)), np.ones_like(r)) > 0.5)
        out[:, idx[hub & ~spokes]] = F32(0.55)
        out[:, idx[hub & spokes]] = F32(0.75)

    for name, top in (("skin", 0.2), ("plastic", 0.82)):  # hair / helmet; a bin's lid
        idx = take(name)
        if idx.size:
            up = idx[u[2, idx] > top]
            out[:, up] = color2[:, q[up]]

    idx = take("cloth")
    if idx.size:
        p = surf.p[:, idx] * F32(25.0)
        out[:, idx] *= F32(0.88) + F32(0.2) * cell_hash(np.floor(p[0]), np.floor(p[1]), np.floor(p[2]))

    idx = take("bark")
    if idx.size:
        ang = np.arctan2(u[1, idx], u[0, idx])
        streak = cell_hash(np.floor(ang * F32(6.0)), np.floor(surf.p[2, idx] * F32(2.9)), q[idx].astype(F32))
        out[:, idx] *= F32(0.6) + F32(0.6) * streak

    idx = take("foliage")
    if idx.size:
        p = surf.p[:, idx] * F32(4.0)
        blob = cell_hash(np.floor(p[0]), np.floor(p[1]), np.floor(p[2]))
        out[:, idx] = out[:, idx] * (1 - blob) + color2[:, q[idx]] * blob


def _sky(scene: Scene, d: np.ndarray) -> np.ndarray:
    """Sky RGB ndarray[3, S] for unit directions d (ndarray[3, S]): horizon colour fading to the zenith's, soft clouds."""
    light = scene.light
    up = np.clip(d[2] * F32(3.0), 0.0, 1.0)
    cloud = cell_hash(np.floor(np.arctan2(d[1], d[0]) * F32(12.0)), np.floor(d[2] * F32(25.0)), np.full_like(up, 3.0))
    bright = F32(0.05) * cloud * up
    return np.stack([F32(h) + (F32(t) - F32(h)) * up + bright for h, t in zip(light.sky_horizon, light.sky_top)])


def shade(scene: Scene, hits: Hits, surf: Surface, d: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] of each of N rays, ndarray[3, N] float32, before sensor noise.

    Args:
        hits: first hits of the rays; surf: their ``surface``; d (ndarray[3, N]): unit ray directions.
    """
    light = scene.light
    albedo = np.zeros((3, d.shape[1]), dtype=F32)
    ground = np.flatnonzero(hits.prim == GROUND)
    if ground.size:
        _ground(scene, ground, surf.p, hits.material, albedo)
    if len(scene.prims):
        _objects(scene, hits, surf, albedo)
    n = surf.n
    sun = [F32(c) for c in light.sun]
    diffuse = np.maximum(n[0] * sun[0] + n[1] * sun[1] + n[2] * sun[2], F32(0.0))
    shading = F32(light.ambient) * (F32(0.8) + F32(0.2) * n[2]) + F32(light.sun_strength) * diffuse
    t = np.where(np.isfinite(hits.t), hits.t, F32(0.0)).astype(F32)
    keep = np.exp(t * F32(-1.0 / _HAZE))
    rgb = np.empty_like(albedo)
    for k in range(3):
        rgb[k] = albedo[k] * shading * keep + F32(light.sky_horizon[k]) * (F32(1.0) - keep)
    shiny = np.flatnonzero(np.isin(hits.material, (M["paint"], M["glass"], M["metal"])))
    if shiny.size:
        half = np.stack([F32(sun[k]) - d[k, shiny] for k in range(3)])
        half /= np.sqrt((half * half).sum(axis=0))
        c = np.clip((n[:, shiny] * half).sum(axis=0), 0.0, 1.0)
        c2 = c * c
        c8 = (c2 * c2) * (c2 * c2)
        rgb[:, shiny] += F32(0.35 * light.sun_strength) * c8 * c8 * c8 * keep[shiny]
    sky = np.flatnonzero(hits.prim == SKY)
    if sky.size:
        rgb[:, sky] = _sky(scene, d[:, sky])
    gain = np.array(light.tint, dtype=F32)[:, None] * F32(light.exposure)
    return np.clip(rgb * gain, 0.0, 1.0)
