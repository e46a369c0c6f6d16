"""Laser layer (ring) of each point of a spinning-LiDAR scan that does not store it (KITTI).

Two ways, both vectorised:

* ``layers_from_order``: KITTI stores a scan laser row after laser row, top laser first, each row
  sweeping counter-clockwise from azimuth 0 (straight ahead) once round. Taken in [0, 2pi) the
  azimuth rises through a row and drops by ~2pi where the next row begins; tiny back-steps
  (< 0.03 deg in real frames) happen inside rows. The row of a point is the NET number of such
  seam crossings before it: a jittering point that steps back across the seam (a rise by ~2pi)
  and forward again (a drop) adds and removes a crossing, so it cannot start a row, where
  counting drops alone, or any back-step, would. Real frames put points exactly on the seam: a
  row's last point can have y = -0.0 and the next row's first y = +0.0, so the sign of zero
  decides (-0.0 ends a turn), as measured against the elevation labels.
* ``layers_from_elevation``: for clouds whose order was lost. Each point goes to the laser whose
  modelled elevation at the point's range is nearest. The HDL-64E's lasers sit above the LiDAR
  origin (upper block ~0.20 m, lower block ~0.12 m), so a laser's apparent elevation seen from the
  origin is ``atan(tan(e_k) + h_k / r)``: up to a degree higher at 5 m than far away, more than the
  0.3-0.6 deg between neighbouring lasers. A table of elevations alone (or clustering elevations)
  cannot separate the rows at short range (measured on the real frames: 41-82 % agreement with
  the order labels using each frame's own per-row median elevations); the two-parameter model
  (fit residual ~0.002 deg) agrees on every point of the six real frames, also when fitted on
  three of them and checked on the other three. The default table ``HDL64E_TABLE`` is that
  model, fitted by least squares (``z = r tan(e_k) + h_k``) on the order-recovered rows of the six
  real KITTI frames; it spans the sensor's specified +2 to -24.9 deg field of view.

``recover_layers`` picks between them: order when the scan holds exactly ``num_layers``
plausible rows (row mean elevations strictly decreasing), else elevation.
"""

from __future__ import annotations

import logging
import math

import torch
from torch import Tensor

from ragno.errors import DataError

log = logging.getLogger(__name__)

TWO_PI = 2.0 * math.pi

#: KITTI's Velodyne HDL-64E, top laser first: (elevation e_k in degrees, height h_k in metres of the
#: laser above the LiDAR origin), so that a laser's return at horizontal range r has z = r tan(e_k) + h_k.
HDL64E_TABLE: tuple[tuple[float, float], ...] = (
    (1.9367, 0.2091), (1.5740, 0.2086), (1.3048, 0.2083), (0.8716, 0.2077),
    (0.5788, 0.2073), (0.1806, 0.2068), (-0.0888, 0.2065), (-0.4518, 0.2060),
    (-0.8032, 0.2056), (-1.2012, 0.2051), (-1.4939, 0.2048), (-1.8332, 0.2044),
    (-2.2076, 0.2040), (-2.5466, 0.2036), (-2.8737, 0.2032), (-3.2359, 0.2028),
    (-3.5393, 0.2025), (-3.9359, 0.2021), (-4.2155, 0.2018), (-4.5881, 0.2014),
    (-4.9138, 0.2011), (-5.2508, 0.2008), (-5.6106, 0.2005), (-5.9583, 0.2001),
    (-6.3289, 0.1998), (-6.6757, 0.1995), (-6.9990, 0.1992), (-7.2873, 0.1990),
    (-7.6787, 0.1986), (-8.0581, 0.1984), (-8.3104, 0.1981), (-8.7114, 0.1978),
    (-9.0260, 0.1258), (-9.5736, 0.1254), (-10.0624, 0.1250), (-10.4706, 0.1247),
    (-10.9567, 0.1244), (-11.5992, 0.1240), (-12.1149, 0.1236), (-12.5621, 0.1233),
    (-13.0408, 0.1229), (-13.4848, 0.1226), (-14.0483, 0.1223), (-14.5982, 0.1219),
    (-15.1884, 0.1215), (-15.6567, 0.1212), (-16.1767, 0.1209), (-16.5542, 0.1207),
    (-17.1871, 0.1203), (-17.7302, 0.1200), (-18.3230, 0.1196), (-18.7974, 0.1194),
    (-19.3203, 0.1191), (-19.7364, 0.1188), (-20.2224, 0.1186), (-20.7880, 0.1183),
    (-21.3175, 0.1179), (-21.9353, 0.1176), (-22.4382, 0.1174), (-22.8567, 0.1172),
    (-23.3225, 0.1169), (-23.9709, 0.1166), (-24.5061, 0.1163), (-24.9998, 0.1161),
)

METHODS = ("auto", "order", "elevation")
_CHUNK = 1 << 16  # points per block of the [points, lasers] distance matrix (bounded memory)


def elevation(points: Tensor) -> Tensor:
    """Elevation angle seen from the LiDAR origin, Tensor[P] float64 (rad), for points Tensor[P, >=3]."""
    p = points[:, :3].to(torch.float64)
    return torch.atan2(p[:, 2], torch.hypot(p[:, 0], p[:, 1]))


def layers_from_order(points: Tensor) -> Tensor:
    """Layer of each point of a full 360-degree scan stored row after row (KITTI), Tensor[P] long.

    Args:
        points (Tensor[P, >=2]): x, y (m) in scan order.

    Returns:
        Row index of each point, 0 for the first row stored (KITTI: the topmost laser): the net
        number of forward seam crossings before it. The number of rows is ``max + 1``; check it
        (``rows_are_plausible``) before trusting it.
    """
    if points.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=points.device)
    xy = points[:, :2].to(torch.float64)
    az = torch.atan2(xy[:, 1], xy[:, 0])  # (-pi, pi]; -0.0 when y == -0.0
    # Azimuth measured from the seam at 0 into [0, 2pi]; negative zero goes to 2pi (end of a turn).
    phase = torch.where(torch.signbit(az), az + TWO_PI, az)
    step = phase.diff()
    crossing = (step < -math.pi).to(torch.long) - (step > math.pi).to(torch.long)
    return torch.cat([crossing.new_zeros(1), torch.cumsum(crossing, 0)])


def _table(num_layers: int, elevation_table: Tensor | None, device: torch.device) -> tuple[Tensor, Tensor]:
    """(tan e_k, h_k) Tensor[L] float64 each, from a Tensor[L] (deg) or Tensor[L, 2] (deg, m) table."""
    if elevation_table is None:
        if num_layers != len(HDL64E_TABLE):
            raise ValueError(
                f"no default elevation table for {num_layers} layers (the default is KITTI's 64-laser "
                "HDL-64E): pass elevation_table"
            )
        table = torch.tensor(HDL64E_TABLE, dtype=torch.float64)
    else:
        table = torch.as_tensor(elevation_table, dtype=torch.float64)
        if table.ndim == 1:
            table = torch.stack([table, torch.zeros_like(table)], dim=1)
    if table.ndim != 2 or table.shape != (num_layers, 2):
        raise ValueError(
            f"elevation_table must have shape [{num_layers}] or [{num_layers}, 2], got {tuple(table.shape)}"
        )
    if not bool((table[1:, 0] < table[:-1, 0]).all()):
        raise ValueError("elevation_table must list the lasers top first (strictly decreasing elevation)")
    table = table.to(device)
    return torch.tan(torch.deg2rad(table[:, 0])), table[:, 1]


def layers_from_elevation(points: Tensor, num_layers: int, elevation_table: Tensor | None = None) -> Tensor:
    """Layer of each point from its elevation, for clouds in any order, Tensor[P] long.

    Args:
        points (Tensor[P, >=3]): x, y, z (m).
        num_layers: lasers of the sensor.
        elevation_table (Tensor[L] or Tensor[L, 2] | None): per laser, top first, elevation (deg)
            and optionally its height above the origin (m); default ``HDL64E_TABLE`` (64 layers).

    Returns:
        Index of the laser (0 = topmost) whose modelled height ``r tan(e_k) + h_k`` at the point's
        horizontal range r is nearest to the point's z: the nearest modelled elevation
        ``atan2(r tan(e_k) + h_k, r)``, compared as slopes.
    """
    tan_e, height = _table(num_layers, elevation_table, points.device)
    p = points[:, :3].to(torch.float64)
    inv_r = 1.0 / torch.hypot(p[:, 0], p[:, 1]).clamp(min=1e-6)
    # Compared as slopes z / r (tangents of the elevations): no atan2 on the [P, L] matrix, and for
    # lasers >= 0.25 deg apart the nearest slope is the nearest angle but within ~0.001 deg of a
    # midpoint. float32 holds the slopes to ~1e-7, far below the 4e-3 between lasers.
    slope, inv_r = (p[:, 2] * inv_r).float(), inv_r.float()
    tan_e, height = tan_e.float(), height.float()
    out = [
        (s_c[:, None] - tan_e - height * i_c[:, None]).abs_().argmin(dim=1)
        for s_c, i_c in zip(slope.split(_CHUNK), inv_r.split(_CHUNK))
    ]
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.long, device=points.device)


def rows_are_plausible(points: Tensor, layer: Tensor, num_layers: int) -> bool:
    """True when ``layer`` (Tensor[P] long) holds exactly rows 0..num_layers-1, each non-empty, and
    the rows' mean elevations strictly decrease (top laser first)."""
    if layer.numel() == 0 or int(layer.min()) != 0 or int(layer.max()) != num_layers - 1:
        return False
    count = torch.bincount(layer, minlength=num_layers)
    if bool((count == 0).any()):
        return False
    mean = torch.zeros(num_layers, dtype=torch.float64, device=points.device).index_add_(0, layer, elevation(points))
    mean = mean / count
    return bool((mean[1:] < mean[:-1]).all())


def recover_layers(
    points: Tensor, num_layers: int, method: str = "auto", elevation_table: Tensor | None = None
) -> Tensor:
    """Layer of each point, Tensor[P] long, 0 = topmost laser.

    Args:
        points (Tensor[P, >=3]): x, y, z (m), in the sensor's storage order for ``"order"``.
        num_layers: lasers of the sensor (KITTI 64).
        method: ``"order"`` (scan order; DataError unless it yields ``num_layers`` plausible rows),
            ``"elevation"`` (``layers_from_elevation``), or ``"auto"`` (order when plausible, else
            elevation).
        elevation_table: see ``layers_from_elevation``.

    Raises:
        DataError: ``method="order"`` on a cloud whose order does not give the rows.
        ValueError: unknown method.
    """
    if method not in METHODS:
        raise ValueError(f"layer method must be one of {METHODS}, got {method!r}")
    if method in ("auto", "order"):
        layer = layers_from_order(points)
        if rows_are_plausible(points, layer, num_layers):
            return layer
        if method == "order":
            found = int(layer.max()) + 1 if layer.numel() else 0
            raise DataError(
                f"scan order gives {found} rows, not {num_layers} laser rows with decreasing elevation "
                "(order lost?): use layer_method=elevation or auto"
            )
        log.debug("scan order gives no %d plausible rows: layers from elevation", num_layers)
    return layers_from_elevation(points, num_layers, elevation_table)
