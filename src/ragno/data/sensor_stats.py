"""Statistics of LiDAR-camera data that tell a simulated sensor from a real one (scripts/sim2real.py).

Every function is vectorised over points, rings and boxes and works on one scan, one sample or on
values already gathered over many; summaries are plain dataclasses of Python numbers (``asdict``
gives JSON). Frames and units as ``ragno.structures``: x forward, y left, z up, metres; rings
(layers) 0 = top laser; angles returned in degrees; intensity in [0, 1].

What is measured, and how
-------------------------
* Points per object (``box_point_counts``, ``points_per_object``): points inside each rotated 3D
  box (boundary included), by class and range bin of the box centre's horizontal distance.
* Rings (``ring_profile``): per ring, the returns, the median elevation ``atan2(z, hypot(x, y))``
  seen from the origin (of the returns square to the travel direction, ``sideways``, where the
  scan is motion-compensated), the least-squares cone ``z = r tan(e) + h`` (lasers above or below the
  origin, as the HDL-64E's two blocks, show up in ``h``), and the azimuth step: the median gap
  between consecutive returns of the ring sorted by azimuth.
* Rays without a return (``no_return_share``): the revolution cut into ``round(360 / step)``
  azimuth bins, aligned per ring on the firing phase (circular mean of the azimuths modulo the
  step, so that jitter and motion compensation smaller than half a step do not move a return
  into its neighbour's bin); the share of bins holding no return.
* Returns that are no returns (``classify_returns``): nuScenes stores every firing; a firing with
  no return is written at the sensor origin and then moved by the per-point ego-motion
  compensation (up to speed x 50 ms: 0.44 m at 8.8 m/s, 98 % with |z| < 0.02 m in scene-0523);
  the ego's own body (roof, bonnet) returns the lowest lasers at 0.4-1.9 m.
* Local ground (``local_ground``): the 5th percentile of z in 2 m x 2 m cells, then the lowest of
  the 3 x 3 cells around: a cell that only holds a wall or a car's side gets its neighbours'
  ground. Height above ground = z minus the ground of the point's cell.
* Intensity (``intensity_summary``), object sizes (``object_sizes``), images (``image_stats``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ragno.data.layers import elevation
from ragno.geometry import points_in_boxes
from ragno.structures import CLASSES, Boxes

#: Range bins (m) of horizontal distance from the LiDAR.
RANGE_EDGES: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0)
#: Height bins (m above the local ground) of the points outside every class box.
HEIGHT_EDGES: tuple[float, ...] = (-math.inf, -0.3, 0.3, 1.0, 2.0, 4.0, math.inf)
#: Points within +-0.3 m of the local ground are ground points (kerbs, 0.10-0.16 m, included).
GROUND_BAND: tuple[float, float] = (-0.3, 0.3)
#: Quantiles reported for intensities.
QUANTILES: tuple[float, ...] = (0.05, 0.25, 0.5, 0.75, 0.95)
#: Return classes of ``classify_returns``.
NO_RETURN, NEAR, SCENE = 0, 1, 2
_CHUNK = 1 << 16  # points per block of the [boxes, points] inside matrix


def range_label(lo: float, hi: float) -> str:
    """Name of a bin, "10-20" (m), "-inf--0.3"."""
    return f"{lo:g}-{hi:g}"


def horizontal_range(xyz: Tensor) -> Tensor:
    """Distance from the z axis, Tensor[N] (m), of points or centres Tensor[N, >=2]."""
    return torch.hypot(xyz[:, 0], xyz[:, 1])


def azimuth(points: Tensor) -> Tensor:
    """Azimuth in [0, 2pi) (rad, counter-clockwise from x), Tensor[P] float64, of points Tensor[P, >=2]."""
    p = points[:, :2].to(torch.float64)
    return torch.remainder(torch.atan2(p[:, 1], p[:, 0]), 2 * math.pi)


def grouped_quantile(values: Tensor, group: Tensor, num_groups: int, q: float | Sequence[float]) -> Tensor:
    """Quantiles of ``values`` within each group, linear interpolation as ``torch.quantile``.

    Args:
        values (Tensor[N]): numbers. group (Tensor[N] long): group of each, in [0, num_groups).
        q: one quantile in [0, 1] or several.

    Returns:
        Tensor[G] float64 for one quantile, Tensor[G, Q] for several; NaN for empty groups.
    """
    qs = torch.tensor([q] if isinstance(q, (int, float)) else list(q), dtype=torch.float64)
    out = torch.full((num_groups, qs.numel()), math.nan, dtype=torch.float64)
    if values.numel():
        v = values.to(torch.float64).cpu()
        g = group.to(torch.long).cpu()
        order = torch.argsort(v, stable=True)
        order = order[torch.argsort(g[order], stable=True)]
        sv = v[order]
        count = torch.bincount(g, minlength=num_groups)
        start = torch.cumsum(count, 0) - count
        pos = (count - 1).clamp(min=0).to(torch.float64)[:, None] * qs[None, :]
        lo, frac = pos.floor().long(), pos - pos.floor()
        hi = torch.minimum(lo + 1, (count - 1).clamp(min=0)[:, None])
        last = sv.numel() - 1
        a = sv[(start[:, None] + lo).clamp(max=last)]
        b = sv[(start[:, None] + hi).clamp(max=last)]
        out = torch.where((count > 0)[:, None], a + (b - a) * frac, out)
    return out[:, 0] if isinstance(q, (int, float)) else out


# ----------------------------------------------------------------------------- objects


def box_point_counts(points: Tensor, boxes: Boxes) -> Tensor:
    """Points inside each rotated 3D box (boundary included), Tensor[M] long.

    Args:
        points (Tensor[P, >=3]): x, y, z (m), same frame as the boxes.
        boxes: M boxes (``center``, ``size`` as l, w, h, ``yaw``).
    """
    counts = torch.zeros(len(boxes), dtype=torch.long)
    if len(boxes) == 0:
        return counts
    xyz = points[:, :3].to(torch.float64)
    c, s, yaw = boxes.center.to(torch.float64), boxes.size.to(torch.float64), boxes.yaw.to(torch.float64)
    for block in xyz.split(_CHUNK):
        counts += points_in_boxes(block, c, s, yaw).sum(dim=1).cpu()
    return counts


def inside_any_box(points: Tensor, boxes: Boxes) -> Tensor:
    """Bool Tensor[P]: the point lies inside at least one of the boxes."""
    if len(boxes) == 0 or points.shape[0] == 0:
        return torch.zeros(points.shape[0], dtype=torch.bool)
    xyz = points[:, :3].to(torch.float64)
    c, s, yaw = boxes.center.to(torch.float64), boxes.size.to(torch.float64), boxes.yaw.to(torch.float64)
    return torch.cat([points_in_boxes(b, c, s, yaw).any(dim=0).cpu() for b in xyz.split(_CHUNK)])


def unique_boxes(boxes: Boxes, decimals: int = 2) -> Boxes:
    """The boxes with duplicates removed (the same object seen by several cameras), first one kept.

    Two boxes are the same when their centres agree after rounding to ``decimals`` (m) and their
    labels agree.
    """
    if len(boxes) == 0:
        return boxes
    key = torch.cat([torch.round(boxes.center.to(torch.float64) * 10**decimals).long(), boxes.label[:, None]], dim=1)
    _, inverse = torch.unique(key, dim=0, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), len(boxes), dtype=torch.long)
    first = first.scatter_reduce(0, inverse, torch.arange(len(boxes)), reduce="amin")
    return boxes.select(first.sort().values)


@dataclass(frozen=True)
class CountSummary:
    """Distribution of a count over objects: how many, share of zeros, quartiles, mean."""

    n: int
    zero_share: float
    q25: float
    median: float
    q75: float
    mean: float


def count_summary(values: Tensor) -> CountSummary:
    """``CountSummary`` of Tensor[N] counts (NaN statistics when N = 0)."""
    n = int(values.numel())
    if n == 0:
        return CountSummary(0, math.nan, math.nan, math.nan, math.nan, math.nan)
    v = values.to(torch.float64)
    q = torch.quantile(v, torch.tensor([0.25, 0.5, 0.75], dtype=torch.float64)).tolist()
    return CountSummary(n, float((v == 0).double().mean()), q[0], q[1], q[2], float(v.mean()))


def points_per_object(
    counts: Tensor,
    label: Tensor,
    distance: Tensor,
    classes: Sequence[str] = CLASSES,
    edges: Sequence[float] = RANGE_EDGES,
) -> dict[str, dict[str, CountSummary]]:
    """Points per object by class and range bin.

    Args:
        counts (Tensor[M] long): points in each box (``box_point_counts``).
        label (Tensor[M] long): class index into ``classes`` (``IGNORE`` and others are left out).
        distance (Tensor[M]): horizontal distance of the box centre (m).
        edges: range bin edges (m); a bin holds ``lo <= d < hi``; "all" holds ``edges[0] <= d < edges[-1]``.

    Returns:
        class name -> bin name ("0-10", ..., "all") -> ``CountSummary``.
    """
    d = distance.to(torch.float64)
    out: dict[str, dict[str, CountSummary]] = {}
    for k, name in enumerate(classes):
        of_class = label == k
        per_bin = {
            range_label(lo, hi): count_summary(counts[of_class & (d >= lo) & (d < hi)]) for lo, hi in zip(edges[:-1], edges[1:])
        }
        per_bin["all"] = count_summary(counts[of_class & (d >= edges[0]) & (d < edges[-1])])
        out[name] = per_bin
    return out


@dataclass(frozen=True)
class SizeSummary:
    """Box sizes of one class: count, mean and std of (l, w, h) (m), distance quartiles (m)."""

    n: int
    mean_lwh: tuple[float, float, float]
    std_lwh: tuple[float, float, float]
    distance_q25_median_q75: tuple[float, float, float]


def object_sizes(size: Tensor, label: Tensor, distance: Tensor, classes: Sequence[str] = CLASSES) -> dict[str, SizeSummary]:
    """Box sizes by class.

    Args:
        size (Tensor[M, 3]): l, w, h (m). label (Tensor[M] long). distance (Tensor[M]): horizontal (m).
    """
    out = {}
    nan3 = (math.nan, math.nan, math.nan)
    for k, name in enumerate(classes):
        m = label == k
        s, d = size[m].to(torch.float64), distance[m].to(torch.float64)
        if s.shape[0] == 0:
            out[name] = SizeSummary(0, nan3, nan3, nan3)
            continue
        std = s.std(dim=0, unbiased=False) if s.shape[0] > 1 else torch.zeros(3, dtype=torch.float64)
        dq = torch.quantile(d, torch.tensor([0.25, 0.5, 0.75], dtype=torch.float64))
        out[name] = SizeSummary(int(s.shape[0]), tuple(s.mean(dim=0).tolist()), tuple(std.tolist()), tuple(dq.tolist()))
    return out


# ----------------------------------------------------------------------------- rings


def classify_returns(
    points: Tensor, no_return_radius: float = 1.0, no_return_height: float = 0.05, near_range: float = 2.5
) -> Tensor:
    """Kind of each stored point of a raw scan, Tensor[P] long: ``NO_RETURN``, ``NEAR`` or ``SCENE``.

    Args:
        points (Tensor[P, >=3]): x, y, z (m), the sensor at the origin.
        no_return_radius, no_return_height: a point nearer than ``no_return_radius`` (3D, m) with
            ``|z| < no_return_height`` (m) is a firing without a return (nuScenes writes those at
            the origin, moved by motion compensation: see the module docstring).
        near_range: other points nearer than this (3D, m) are ``NEAR`` (the ego's own body);
            the rest are ``SCENE`` returns.
    """
    p = points[:, :3].to(torch.float64)
    dist = torch.linalg.vector_norm(p, dim=1)
    kind = torch.full((p.shape[0],), SCENE, dtype=torch.long)
    kind[dist < near_range] = NEAR
    kind[(dist < no_return_radius) & (p[:, 2].abs() < no_return_height)] = NO_RETURN
    return kind


@dataclass(frozen=True)
class RingProfile:
    """Per ring of one scan (Tensor[L] each, ring 0 = top laser).

    Attributes:
        count: returns of the ring. elevation_deg: median elevation seen from the origin (deg).
        fit_elevation_deg, fit_height: least-squares ``z = r tan(e) + h`` (deg, m).
        step_deg: median azimuth gap between consecutive returns (deg).
        all_step_deg: the same median over the gaps of every ring pooled (deg, a number).
    """

    count: Tensor
    elevation_deg: Tensor
    fit_elevation_deg: Tensor
    fit_height: Tensor
    step_deg: Tensor
    all_step_deg: float


def azimuth_gaps(points: Tensor, ring: Tensor) -> tuple[Tensor, Tensor]:
    """Gaps (rad) between consecutive returns of each ring sorted by azimuth, and their ring, Tensor[G] each.

    The wrap-around gap (last return to the first one + 2pi) is left out."""
    az = azimuth(points)
    order = torch.argsort(az, stable=True)
    order = order[torch.argsort(ring[order], stable=True)]
    a, r = az[order], ring[order]
    same = r[1:] == r[:-1]
    return (a[1:] - a[:-1])[same], r[1:][same]


def ring_profile(points: Tensor, ring: Tensor, num_layers: int, elevation_mask: Tensor | None = None) -> RingProfile:
    """``RingProfile`` of one full revolution.

    Args:
        points (Tensor[P, >=3]): returns only (see ``classify_returns``), the sensor's own frame (m).
        ring (Tensor[P] long): laser of each return, 0 = top.
        num_layers: lasers of the sensor.
        elevation_mask (Tensor[P] bool | None): the returns whose median gives ``elevation_deg``
            (default all), e.g. ``sideways(...)`` for motion-compensated scans.
    """
    ring = ring.to(torch.long)
    p = points[:, :3].to(torch.float64)
    count = torch.bincount(ring, minlength=num_layers)
    m = slice(None) if elevation_mask is None else elevation_mask
    el = torch.rad2deg(grouped_quantile(elevation(p[m]), ring[m], num_layers, 0.5))
    r, z = horizontal_range(p), p[:, 2]

    def total(v: Tensor) -> Tensor:
        return torch.zeros(num_layers, dtype=torch.float64).index_add_(0, ring, v)

    n, sr, sz, srr, srz = count.to(torch.float64), total(r), total(z), total(r * r), total(r * z)
    det = n * srr - sr * sr
    slope = (n * srz - sr * sz) / det
    height = (sz - slope * sr) / n
    bad = count < 2
    slope[bad], height[bad] = math.nan, math.nan
    gaps, gap_ring = azimuth_gaps(p, ring)
    step = torch.rad2deg(grouped_quantile(gaps, gap_ring, num_layers, 0.5))
    all_step = math.degrees(float(gaps.median())) if gaps.numel() else math.nan
    return RingProfile(count, el, torch.rad2deg(torch.atan(slope)), height, step, all_step)


def sideways(points: Tensor, travel: tuple[float, float], half_width_deg: float = 30.0) -> Tensor:
    """Bool Tensor[P]: the point's azimuth lies within ``half_width_deg`` of either direction square to ``travel``.

    A scan corrected for the ego's motion (nuScenes) has each point moved along the travel
    direction by up to speed x sweep time: ahead and behind that changes the range, hence the
    elevation seen from the origin (up to ~0.7 deg at 5 m), sideways only the azimuth.

    Args:
        points (Tensor[P, >=2]): x, y (m). travel: the direction of travel (x, y) in the same frame.
    """
    p = points[:, :2].to(torch.float64)
    t = torch.tensor(travel, dtype=torch.float64)
    along = (p @ t).abs() / t.norm()
    return along <= torch.linalg.vector_norm(p, dim=1) * math.sin(math.radians(half_width_deg))


def no_return_share(points: Tensor, ring: Tensor, num_layers: int, step_deg: float) -> Tensor:
    """Share of the azimuth bins of each ring that hold no return, Tensor[L] float64 (1 for an empty ring).

    Args:
        points (Tensor[P, >=2]): the returns of one full revolution (x, y in m).
        ring (Tensor[P] long): 0 = top.
        step_deg: the azimuth step (deg); the revolution has ``round(360 / step_deg)`` bins, each
            ring's bins centred on its own firing phase (module docstring).
    """
    nbins = max(int(round(360.0 / step_deg)), 1)
    ring = ring.to(torch.long)
    theta = azimuth(points) * nbins  # one firing period = 2pi
    sin = torch.zeros(num_layers, dtype=torch.float64).index_add_(0, ring, torch.sin(theta))
    cos = torch.zeros(num_layers, dtype=torch.float64).index_add_(0, ring, torch.cos(theta))
    phase = torch.atan2(sin, cos)  # firings sit at theta = phase + 2pi j
    bins = torch.remainder(torch.round((theta - phase[ring]) / (2 * math.pi)).long(), nbins)
    occupied = torch.bincount(torch.unique(ring * nbins + bins) // nbins, minlength=num_layers)
    return 1.0 - occupied.to(torch.float64) / nbins


# ----------------------------------------------------------------------------- ground, clutter, intensity


def local_ground(points: Tensor, cell: float = 2.0, quantile: float = 0.05, support: Tensor | None = None) -> Tensor:
    """Local ground height under each point, Tensor[P] float64 (m); NaN where no cell nearby has support.

    Args:
        points (Tensor[P, >=3]): x, y, z (m), z up.
        cell: BEV cell side (m).
        quantile: the low quantile of z in a cell taken as its ground.
        support (Tensor[P] bool | None): the points that estimate the ground (e.g. those outside
            every object box); default all.

    The ground of a cell is the ``quantile`` of the z of its support points, then the lowest over
    the 3 x 3 cells around it (a cell holding only a wall's or a car's side takes its neighbours').
    """
    p = points[:, :3].to(torch.float64)
    if p.shape[0] == 0:
        return torch.zeros(0, dtype=torch.float64)
    sup = torch.ones(p.shape[0], dtype=torch.bool) if support is None else support
    ij = torch.floor(p[:, :2] / cell).long()
    lo = ij.min(dim=0).values - 1
    ij = ij - lo
    nx, ny = (ij.max(dim=0).values + 2).tolist()
    flat = ij[:, 0] * ny + ij[:, 1]
    ground = grouped_quantile(p[sup, 2], flat[sup], nx * ny, quantile)
    big = 1e9
    grid = torch.where(torch.isnan(ground), torch.full_like(ground, big), ground).reshape(1, 1, nx, ny)
    lowest = -F.max_pool2d(-grid, kernel_size=3, stride=1, padding=1)
    lowest = lowest.reshape(-1)
    lowest = torch.where(lowest >= big / 2, torch.full_like(lowest, math.nan), lowest)
    return lowest[flat]


def binned_counts(height: Tensor, distance: Tensor, height_edges: Sequence[float] = HEIGHT_EDGES,
                  range_edges: Sequence[float] = RANGE_EDGES) -> Tensor:
    """Points per (height bin, range bin), Tensor[H, R] long; points outside every bin (or NaN) are left out.

    Args:
        height (Tensor[P]): height above the local ground (m). distance (Tensor[P]): horizontal range (m).
    """
    he = torch.tensor(list(height_edges), dtype=torch.float64)
    re = torch.tensor(list(range_edges), dtype=torch.float64)
    h, d = height.to(torch.float64), distance.to(torch.float64)
    ih = torch.bucketize(h, he, right=True) - 1
    ir = torch.bucketize(d, re, right=True) - 1
    ok = (ih >= 0) & (ih < len(he) - 1) & (ir >= 0) & (ir < len(re) - 1) & ~torch.isnan(h)
    flat = ih[ok] * (len(re) - 1) + ir[ok]
    return torch.bincount(flat, minlength=(len(he) - 1) * (len(re) - 1)).reshape(len(he) - 1, len(re) - 1)


@dataclass(frozen=True)
class IntensitySummary:
    """Intensities of a set of points: count, mean, ``QUANTILES``, and a histogram (shares of points per bin)."""

    n: int
    mean: float
    quantiles: tuple[float, ...]
    hist_edges: tuple[float, ...]
    hist: tuple[float, ...]


def intensity_summary(intensity: Tensor, bins: int = 50) -> IntensitySummary:
    """``IntensitySummary`` of Tensor[N] intensities in [0, 1]; the histogram has ``bins`` equal bins over [0, 1]."""
    edges = torch.linspace(0.0, 1.0, bins + 1, dtype=torch.float64)
    v = intensity.to(torch.float64).clamp(0.0, 1.0)
    n = int(v.numel())
    if n == 0:
        return IntensitySummary(0, math.nan, (math.nan,) * len(QUANTILES), tuple(edges.tolist()), (0.0,) * bins)
    q = torch.quantile(v, torch.tensor(QUANTILES, dtype=torch.float64))
    idx = torch.clamp((v * bins).long(), max=bins - 1)
    hist = torch.bincount(idx, minlength=bins).to(torch.float64) / n
    return IntensitySummary(n, float(v.mean()), tuple(q.tolist()), tuple(edges.tolist()), tuple(hist.tolist()))


# ----------------------------------------------------------------------------- images


@dataclass(frozen=True)
class ImageStats:
    """One RGB image's statistics, values in [0, 1] units of 8-bit full scale.

    Attributes:
        mean_rgb, std_rgb: per channel. rms_contrast: std of the luminance.
        saturation: mean HSV saturation ``(max - min) / max`` (0 where max = 0).
        gradient: mean magnitude of the luminance gradient (forward differences, per pixel).
        height, width: pixels.
    """

    mean_rgb: tuple[float, float, float]
    std_rgb: tuple[float, float, float]
    rms_contrast: float
    saturation: float
    gradient: float
    height: int
    width: int


#: Rec. 709 luma weights, applied to the stored (gamma-encoded) values.
LUMA = (0.2126, 0.7152, 0.0722)


def image_stats(image: Tensor) -> ImageStats:
    """``ImageStats`` of an RGB image Tensor[H, W, 3] uint8."""
    x = image.to(torch.float32) / 255.0
    flat = x.reshape(-1, 3)
    y = x @ torch.tensor(LUMA)
    hi, lo = x.max(dim=2).values, x.min(dim=2).values
    sat = torch.where(hi > 0, (hi - lo) / hi.clamp(min=1e-12), torch.zeros_like(hi))
    gx, gy = y[:-1, 1:] - y[:-1, :-1], y[1:, :-1] - y[:-1, :-1]
    grad = torch.sqrt(gx * gx + gy * gy).mean() if gx.numel() else torch.tensor(0.0)
    return ImageStats(
        mean_rgb=tuple(flat.mean(dim=0).tolist()),
        std_rgb=tuple(flat.std(dim=0, unbiased=False).tolist()),
        rms_contrast=float(y.std(unbiased=False)),
        saturation=float(sat.mean()),
        gradient=float(grad),
        height=int(image.shape[0]),
        width=int(image.shape[1]),
    )
