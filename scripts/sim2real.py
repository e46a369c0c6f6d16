"""Simulated against real LiDAR-camera data, side by side: docs/results/sim2real.{md,json,*.png}.

    python scripts/sim2real.py --real /work/shared/data/nuscenes-0523 --real /work/shared/data/kitti \\
        --sim before=/work/tmp_sim2real/nusc_hdl32_before --sim before=/work/tmp_sim2real/kitti_hdl64_before

Each folder is told apart by its layout (``v1.0-*/`` tables: nuScenes, read by ``NuScenesReader``;
``ImageSets/`` + ``training/``: KITTI, read by ``KittiReader``), so real and simulated data go
through the same reader and the same statistics (``ragno.data.sensor_stats``). Datasets of one
layout form one comparison: HDL-32E / nuScenes, HDL-64E / KITTI; ``--sim LABEL=DIR`` adds a
column (several labels for "before / after"). ``--merge`` keeps the datasets already in the JSON
(``--json``) that this run does not recompute, so a later run can add a column alone.

What one "scan" is
------------------
* nuScenes: a keyframe. Rings, elevations, azimuth step and no-return shares come from the raw
  LIDAR_TOP file in the sensor's own frame (``reader.lidar_files()``, ring 0 = lowest there, turned
  into 0 = top). Everything else uses the full revolution moved into the level frame F of the
  keyframe's first camera (origin at the LiDAR, z = ego z, ``calibration(i).lidar_to_f``) and the
  union of the boxes that the six camera samples hold (moved from their F into it, duplicates
  removed): a 360-degree scan with every annotated box around it.
* KITTI: a frame; its velodyne scan is its own level frame; labels exist in the camera's view
  only, so ground, clutter and intensity use the points that project into the image.
Points beyond 50 m (horizontal), firings without return and returns nearer than 2.5 m (the ego's
body) are left out of objects, ground, clutter and intensity.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import torch
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table
from torch import Tensor

from ragno.runtime.console import wide_console
from ragno.data import sensor_stats as ss
from ragno.data.io import read_point_file, write_text_atomic
from ragno.data.kitti import KittiReader
from ragno.data.nuscenes import NUM_LAYERS as NUSC_LAYERS
from ragno.data.nuscenes import NuScenesReader
from ragno.data.quaternion import invert_rigid, transform_points
from ragno.geometry import in_image, project
from ragno.structures import CLASSES, Boxes

GROUPS = {"nuscenes": "HDL-32E / nuScenes", "kitti": "HDL-64E / KITTI"}
MAX_RANGE = 50.0  # m, horizontal: objects, ground, clutter, intensity
NEAR_RANGE = 2.5  # m (3D): returns nearer than this are the ego's body
MOUNT_STRIP = (4.0, 12.0, 1.5)  # m: ground points at 4 <= |x| < 12, |y| < 1.5 (the ego's lane) give the mount height
SCHEMA = 1


# ----------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class Scan:
    """One revolution with its boxes and images.

    Attributes:
        sensor_xyz (Tensor[P, 3]): every stored point in the sensor's own frame (m).
        level (Tensor[P, 4]): the same points in the level frame (x, y, z m, intensity [0, 1]).
        ring (Tensor[P] long): 0 = top laser.
        in_view (Tensor[P] bool): the points whose labels are complete (nuScenes all, KITTI the image's).
        boxes: every annotated box (class and IGNORE) in the level frame.
        images (list[Tensor[H, W, 3] uint8]); objects_per_sample (list[int]): class boxes per camera sample.
        tilt_deg: angle between the sensor's z axis and the level frame's (deg).
        tilt_azimuth_deg: azimuth in the level frame towards which the sensor's z axis leans (deg, 0 = x forward).
        travel: the ego's direction of travel (level frame x) in the sensor frame, (x, y).
    """

    sensor_xyz: Tensor
    level: Tensor
    ring: Tensor
    num_layers: int
    in_view: Tensor
    boxes: Boxes
    images: list[Tensor]
    objects_per_sample: list[int]
    tilt_deg: float
    tilt_azimuth_deg: float
    travel: tuple[float, float]


def detect(root: Path) -> tuple[str, str]:
    """("nuscenes", version) or ("kitti", split) of a dataset folder."""
    versions = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir())
    if versions:
        return "nuscenes", versions[0]
    if (root / "ImageSets").is_dir() and (root / "training").is_dir():
        return "kitti", "trainval"
    raise SystemExit(f"{root}: neither a nuScenes (v1.0-*/) nor a KITTI (ImageSets/, training/) folder")


def _cat_boxes(parts: Sequence[Boxes]) -> Boxes:
    parts = [b for b in parts if len(b)]
    if not parts:
        return Boxes.empty()
    cat = {f.name: torch.cat([getattr(b, f.name) for b in parts]) for f in dataclasses.fields(Boxes) if f.name != "names"}
    return Boxes(**cat, names=tuple(n for b in parts for n in b.names))


def _move_boxes(boxes: Boxes, T: Tensor) -> Boxes:
    """Boxes moved by a rigid transform T (Tensor[4, 4]) that turns only about z."""
    center = transform_points(T, boxes.center.to(torch.float64)).to(torch.float32)
    yaw = boxes.yaw + math.atan2(float(T[1, 0]), float(T[0, 0]))
    return boxes.replace(center=center, yaw=torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi)


def nuscenes_scans(root: Path, version: str, limit: int | None) -> tuple[int, Iterator[Scan]]:
    reader = NuScenesReader(root, version=version)
    files = reader.lidar_files()[:limit]
    cams = len(reader.cameras)

    def scans() -> Iterator[Scan]:
        for k, (_, path) in enumerate(files):
            raw, _ = read_point_file(path, 5)
            ring = (NUSC_LAYERS - 1) - raw[:, 4].to(torch.long)
            calib0, _ = reader.calibration(k * cams)
            to_level = calib0.lidar_to_f
            level = torch.cat([transform_points(to_level, raw[:, :3]).to(torch.float32), raw[:, 3:4] / 255.0], dim=1)
            boxes, per_sample, images = [], [], []
            for c in range(cams):
                s = reader[k * cams + c]
                per_sample.append(int((s.boxes.label >= 0).sum()))
                images.append(s.image)
                to0 = to_level @ invert_rigid(s.info.calib.lidar_to_f)  # F_c -> F_0, a turn about z
                boxes.append(_move_boxes(s.boxes, to0))
            up = to_level[:3, 2]  # the sensor's z axis in the level frame
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(up[2])))))
            toward = math.degrees(math.atan2(float(up[1]), float(up[0])))
            ahead = to_level[0, :2]  # level x in the sensor frame: row 0 of the rotation
            yield Scan(raw[:, :3], level, ring, NUSC_LAYERS, torch.ones(len(raw), dtype=torch.bool),
                       ss.unique_boxes(_cat_boxes(boxes)), images, per_sample, tilt, toward,
                       (float(ahead[0]), float(ahead[1])))

    return len(files), scans()


def kitti_scans(root: Path, split: str, limit: int | None) -> tuple[int, Iterator[Scan]]:
    reader = KittiReader(root, split=split)
    n = len(reader) if limit is None else min(limit, len(reader))

    def scans() -> Iterator[Scan]:
        for i in range(n):
            s = reader[i]
            uv, depth = project(s.points, s.lidar_to_image)
            view = in_image(uv, depth, s.image_hw)
            yield Scan(s.points[:, :3], s.points, s.layer, s.num_layers, view, s.boxes, [s.image],
                       [int((s.boxes.label >= 0).sum())], 0.0, 0.0, (1.0, 0.0))

    return n, scans()


# ----------------------------------------------------------------------------- measuring


@dataclass
class Gathered:
    """What the scans of one dataset give, gathered before summarising."""

    counts: list[Tensor] = dataclasses.field(default_factory=list)
    labels: list[Tensor] = dataclasses.field(default_factory=list)
    dist: list[Tensor] = dataclasses.field(default_factory=list)
    sizes: list[Tensor] = dataclasses.field(default_factory=list)
    rings: list[ss.RingProfile] = dataclasses.field(default_factory=list)
    no_return: list[Tensor] = dataclasses.field(default_factory=list)
    near: list[Tensor] = dataclasses.field(default_factory=list)
    stored_no_return: list[Tensor] = dataclasses.field(default_factory=list)
    count_no_return: list[Tensor] = dataclasses.field(default_factory=list)
    clutter: list[Tensor] = dataclasses.field(default_factory=list)
    intensity: dict[str, list[Tensor]] = dataclasses.field(default_factory=lambda: {"object": [], "ground": [], "rest": []})
    mount: list[float] = dataclasses.field(default_factory=list)
    images: list[ss.ImageStats] = dataclasses.field(default_factory=list)
    per_scan: list[Tensor] = dataclasses.field(default_factory=list)
    per_sample: list[int] = dataclasses.field(default_factory=list)
    returns: list[int] = dataclasses.field(default_factory=list)
    stored: list[int] = dataclasses.field(default_factory=list)
    tilt: list[float] = dataclasses.field(default_factory=list)
    tilt_azimuth: list[float] = dataclasses.field(default_factory=list)


def measure(scan: Scan, g: Gathered) -> None:
    """Add one scan's measures to ``g``."""
    L = scan.num_layers
    kind = ss.classify_returns(scan.sensor_xyz, near_range=NEAR_RANGE)
    ret = kind != ss.NO_RETURN
    scene = scan.sensor_xyz[kind == ss.SCENE]
    prof = ss.ring_profile(scene, scan.ring[kind == ss.SCENE], L, elevation_mask=ss.sideways(scene, scan.travel))
    g.rings.append(prof)
    nbins = round(360.0 / prof.all_step_deg)
    g.no_return.append(ss.no_return_share(scan.sensor_xyz[ret], scan.ring[ret], L, prof.all_step_deg))
    g.near.append(torch.bincount(scan.ring[kind == ss.NEAR], minlength=L).double() / nbins)
    g.stored_no_return.append(torch.bincount(scan.ring[~ret], minlength=L).double() / nbins)
    g.count_no_return.append(1.0 - torch.bincount(scan.ring[ret], minlength=L).double() / nbins)
    g.returns.append(int(ret.sum()))
    g.stored.append(int(len(kind)))
    g.tilt.append(scan.tilt_deg)
    g.tilt_azimuth.append(scan.tilt_azimuth_deg)

    pts = scan.level
    dist = ss.horizontal_range(pts)
    use = (kind == ss.SCENE) & (dist < MAX_RANGE)
    boxes = scan.boxes
    cls = boxes.select(boxes.label >= 0)
    g.counts.append(ss.box_point_counts(pts[use], cls))
    g.labels.append(cls.label)
    g.dist.append(ss.horizontal_range(cls.center))
    g.sizes.append(cls.size)
    g.per_scan.append(torch.bincount(cls.label, minlength=len(CLASSES)))
    g.per_sample.extend(scan.objects_per_sample)

    inside = torch.zeros(len(pts), dtype=torch.bool)
    inside[use] = ss.inside_any_box(pts[use], cls)
    ground_z = torch.full((len(pts),), math.nan, dtype=torch.float64)
    ground_z[use] = ss.local_ground(pts[use], support=~inside[use])
    height = pts[:, 2].double() - ground_z
    region = use & scan.in_view
    outside = region & ~inside
    is_ground = outside & (height >= ss.GROUND_BAND[0]) & (height < ss.GROUND_BAND[1])
    g.clutter.append(ss.binned_counts(height[outside], dist[outside]))
    g.intensity["object"].append(pts[region & inside, 3])
    g.intensity["ground"].append(pts[is_ground, 3])
    g.intensity["rest"].append(pts[outside & ~is_ground, 3])
    ax, ay = pts[:, 0].abs(), pts[:, 1].abs()
    near = use & ~inside & (height >= ss.GROUND_BAND[0]) & (height < ss.GROUND_BAND[1]) & (ax >= MOUNT_STRIP[0]) & \
        (ax < MOUNT_STRIP[1]) & (ay < MOUNT_STRIP[2])
    g.mount.append(-float(pts[near, 2].double().median()) if near.any() else math.nan)
    g.images.extend(ss.image_stats(im) for im in scan.images)


def _nanmedian(rows: list[Tensor]) -> list[float]:
    return torch.stack([r.double() for r in rows]).nanmedian(dim=0).values.tolist()


def _nanmean(rows: list[Tensor]) -> list[float]:
    return torch.stack([r.double() for r in rows]).nanmean(dim=0).tolist()


def summarise(g: Gathered, num_layers: int) -> dict[str, Any]:
    """The JSON-ready statistics of one dataset."""
    counts, labels, dist = torch.cat(g.counts), torch.cat(g.labels), torch.cat(g.dist)
    rings = {
        "returns": _nanmean([r.count for r in g.rings]),
        "elevation_deg": _nanmedian([r.elevation_deg for r in g.rings]),
        "fit_elevation_deg": _nanmedian([r.fit_elevation_deg for r in g.rings]),
        "fit_height_m": _nanmedian([r.fit_height for r in g.rings]),
        "step_deg": _nanmedian([r.step_deg for r in g.rings]),
        "no_return_share": _nanmean(g.no_return),
        "near_share": _nanmean(g.near),
        "stored_no_return_share": _nanmean(g.stored_no_return),
        "count_no_return_share": _nanmean(g.count_no_return),
    }
    step = float(torch.tensor([r.all_step_deg for r in g.rings]).median())
    below = [k for k, e in enumerate(rings["elevation_deg"]) if e is not None and e < 0]
    clutter = torch.stack(g.clutter).double()
    images = {
        f: torch.tensor([getattr(s, f) for s in g.images], dtype=torch.float64) for f in
        ("mean_rgb", "std_rgb", "rms_contrast", "saturation", "gradient")
    }
    per_scan = torch.stack(g.per_scan).double()
    return {
        "scans": len(g.rings),
        "samples": len(g.per_sample),
        "num_layers": num_layers,
        "stored_points_per_scan": sum(g.stored) / len(g.stored),
        "returns_per_scan": sum(g.returns) / len(g.returns),
        "azimuth_step_deg": step,
        "bins_per_revolution": round(360.0 / step),
        "tilt_deg": float(torch.tensor(g.tilt).median()),
        "tilt_azimuth_deg": float(torch.tensor(g.tilt_azimuth).median()),
        "mount_height_m": float(torch.tensor(g.mount).nanmedian()),
        "mount_height_q25_q75": torch.tensor(g.mount, dtype=torch.float64).nanquantile(
            torch.tensor([0.25, 0.75], dtype=torch.float64)).tolist(),
        "rings": rings,
        "below_horizon": below,
        "no_return_below_mean": sum(rings["no_return_share"][k] for k in below) / max(len(below), 1),
        "count_no_return_below_mean": sum(rings["count_no_return_share"][k] for k in below) / max(len(below), 1),
        "near_below_mean": sum(rings["near_share"][k] for k in below) / max(len(below), 1),
        "points_per_object": {c: {b: dataclasses.asdict(v) for b, v in per.items()}
                              for c, per in ss.points_per_object(counts, labels, dist).items()},
        "sizes": {c: dataclasses.asdict(v) for c, v in ss.object_sizes(torch.cat(g.sizes), labels, dist).items()},
        "objects_per_scan": dict(zip(CLASSES, per_scan.mean(dim=0).tolist())),
        "objects_per_sample": sum(g.per_sample) / max(len(g.per_sample), 1),
        "intensity": {k: dataclasses.asdict(ss.intensity_summary(torch.cat(v))) for k, v in g.intensity.items()},
        "clutter": {
            "height_edges": list(ss.HEIGHT_EDGES), "range_edges": list(ss.RANGE_EDGES),
            "points_per_scan": (clutter.sum(dim=0) / len(g.clutter)).tolist(),
        },
        "images": {
            "count": len(g.images),
            "size": [g.images[0].height, g.images[0].width] if g.images else None,
            **{f: v.mean(dim=0).tolist() for f, v in images.items()},
            **{f + "_spread": v.std(dim=0, unbiased=False).tolist() for f, v in images.items()},
        },
    }


def sensor_preset(root: Path) -> dict[str, Any] | None:
    """The simulated LiDAR of a synthetic dataset (its ``ragno_synth.json``), or None for real data."""
    path = root / "ragno_synth.json"
    if not path.is_file():
        return None
    from ragno.data.synthetic.cache import make_sim_config
    from ragno.data.synthetic.lidar import make_sensor

    manifest = json.loads(path.read_text())
    sim = dict(manifest["sim"])
    extra = {k: v for k, v in sim.items() if k not in ("seed", "sensor", "cameras")}
    sensor = make_sensor(make_sim_config(manifest["format"], sim["sensor"], sim["seed"], extra))
    return {"fingerprint": manifest.get("fingerprint"), "frames": manifest.get("frames"), **dataclasses.asdict(sensor)}


def compute(root: Path, limit: int | None) -> tuple[str, dict[str, Any]]:
    fmt, arg = detect(root)
    n, scans = nuscenes_scans(root, arg, limit) if fmt == "nuscenes" else kitti_scans(root, arg, limit)
    g = Gathered()
    layers = NUSC_LAYERS
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=wide_console()) as bar:
        task = bar.add_task(f"{root.name} ({fmt})", total=n)
        for scan in scans:
            measure(scan, g)
            layers = scan.num_layers
            bar.advance(task)
    return fmt, summarise(g, layers)


# ----------------------------------------------------------------------------- JSON


def _clean(x: Any) -> Any:
    """NaN and inf -> None, tuples -> lists: plain JSON."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


# ----------------------------------------------------------------------------- page


def _f(x: Any, d: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{d}f}"


def _pct(x: Any) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return out + ["| " + " | ".join(r) + " |" for r in rows]


def _count_cell(c: dict[str, Any]) -> str:
    if not c or not c["n"]:
        return "-"
    return f"{c['n']} / {_pct(c['zero_share'])} / {_f(c['median'], 0)} [{_f(c['q25'], 0)}-{_f(c['q75'], 0)}]"


def group_section(group: str, entries: list[dict[str, Any]]) -> list[str]:
    """The Markdown section of one comparison (real first, then the simulated labels)."""
    names = [e["label"] for e in entries]
    st = [e["stats"] for e in entries]
    presets = [e.get("preset") for e in entries]
    lines = [f"## {GROUPS[group]}", ""]
    lines += _table(["dataset", "folder", "scans", "camera samples", "images (H x W)"], [
        [e["label"], f"`{e['root']}`", str(s["scans"]), str(s["samples"]),
         f"{s['images']['count']} ({s['images']['size'][0]} x {s['images']['size'][1]})"] for e, s in zip(entries, st)
    ])
    lines += ["", "### Sensor", ""]
    # one preset column per simulated dataset whose preset differs from the one before it ("before" / "after")
    presets: list[tuple[str, dict[str, Any]]] = []
    for e in entries:
        if e.get("preset") and all(e["preset"] != p for _, p in presets):
            presets.append((e["label"], e["preset"]))

    def pcol(fmt: Any) -> list[str]:
        return [fmt(p) for _, p in presets]

    header = ["", *names, *[f"preset of {label} ({p['name']})" for label, p in presets]]
    rows = [
        ["stored points per scan", *[f"{s['stored_points_per_scan']:.0f}" for s in st], *pcol(lambda p: "-")],
        ["returns per scan (no-return firings left out)", *[f"{s['returns_per_scan']:.0f}" for s in st], *pcol(lambda p: "-")],
        ["azimuth step (deg)", *[f"{s['azimuth_step_deg']:.4f}" for s in st], *pcol(lambda p: f"{p['azimuth_res_deg']:.4f}")],
        ["azimuth bins per revolution", *[str(s["bins_per_revolution"]) for s in st],
         *pcol(lambda p: str(round(360 / p["azimuth_res_deg"])))],
        ["mount height (m): -median z of the ego lane's ground points [quartiles over scans]",
         *[f"{_f(s['mount_height_m'], 3)} [{_f(s['mount_height_q25_q75'][0], 2)}-{_f(s['mount_height_q25_q75'][1], 2)}]"
           for s in st], *pcol(lambda p: f"{p['mount_height']:.3f}")],
        ["sensor tilt from the level frame (deg) / leaning towards azimuth (deg, 0 = ahead)",
         *[f"{_f(s['tilt_deg'], 2)} / {_f(s['tilt_azimuth_deg'], 1)}" for s in st], *pcol(lambda p: "0")],
        ["no-return share (bins), mean over rings below the horizon", *[_pct(s["no_return_below_mean"]) for s in st],
         *pcol(lambda p: _pct(p["dropout"]) + " (dropout)")],
        ["no-return share (count), mean over rings below the horizon", *[_pct(s["count_no_return_below_mean"]) for s in st],
         *pcol(lambda p: _pct(p["dropout"]) + " (dropout)")],
        ["ego-body returns (< 2.5 m), mean over rings below the horizon", *[_pct(s["near_below_mean"]) for s in st],
         *pcol(lambda p: "-")],
        ["range noise (m) / min - max range (m)", *["-" for _ in st],
         *pcol(lambda p: f"{p['range_noise']:.3f} / {p['min_range']:g} - {p['max_range']:g}")],
    ]
    lines += _table(header, rows)

    # The cone fit separates the HDL-64E's laser heights (two blocks) from its elevations; on nuScenes it is
    # ill-conditioned (a ground ring sees a narrow band of ranges) and bent by the motion compensation.
    show_fit = group == "kitti"
    key = "fit_elevation_deg" if show_fit else "elevation_deg"
    lines += ["", "### Rings (ring 0 = top laser)", "",
              "Median elevation (deg) seen from the origin; "
              + ("`fit` = least-squares `z = r tan(e) + h` (e deg / h m); " if show_fit else "")
              + "`returns` = returns beyond 2.5 m per scan; `no ret. bins / count` = share of azimuth bins without a return, "
              "and 1 - returns / bins; `body` = returns of the ego's body (< 2.5 m) / bins; "
              f"`- preset` = the {'fit' if show_fit else 'median'} elevation of the first dataset minus the preset's "
              "(the preset lists each laser's own elevation).", ""]
    head = ["ring"]
    for n in names:
        head += [f"{n} elev.", *([f"{n} fit e / h"] if show_fit else []), f"{n} returns", f"{n} no ret. bins / count",
                 f"{n} body"]
    for label, _ in presets:
        head += [f"preset of {label}", f"{names[0]} - preset of {label}"]
    rows = []
    L = st[0]["num_layers"]
    for k in range(L):
        r = [str(k)]
        for s in st:
            R = s["rings"]
            fit = [f"{_f(R['fit_elevation_deg'][k], 3)} / {_f(R['fit_height_m'][k], 3)}"] if show_fit else []
            r += [_f(R["elevation_deg"][k], 3), *fit, _f(R["returns"][k], 0),
                  f"{_pct(R['no_return_share'][k])} / {_pct(R['count_no_return_share'][k])}", _pct(R["near_share"][k])]
        for _, p in presets:
            pe = p["elevations_deg"][k] if k < len(p["elevations_deg"]) else None
            e0 = st[0]["rings"][key][k]
            r += [_f(pe, 3), _f(None if pe is None or e0 is None else e0 - pe, 3)]
        rows.append(r)
    lines += _table(head, rows)

    lines += ["", "### Points per object (inside the rotated 3D box)", "",
              "objects / share with 0 points / median [quartiles]; range = horizontal distance of the box centre.", ""]
    rows = []
    for c in CLASSES:
        for b in [*[ss.range_label(lo, hi) for lo, hi in zip(ss.RANGE_EDGES[:-1], ss.RANGE_EDGES[1:])], "all"]:
            cells = [_count_cell(s["points_per_object"][c][b]) for s in st]
            if any(x != "-" for x in cells):
                rows.append([c, b + (" m" if b != "all" else " (0-50 m)"), *cells])
    lines += _table(["class", "range", *names], rows)

    lines += ["", "### Objects", "", "Size mean ± std (l x w x h, m), distance quartiles (m), objects per scan and per camera sample.", ""]
    rows = []
    for c in CLASSES:
        cells = []
        for s in st:
            z = s["sizes"][c]
            cells.append("-" if not z["n"] else
                         f"{z['n']}: {' x '.join(_f(v) for v in z['mean_lwh'])} (± {' / '.join(_f(v) for v in z['std_lwh'])}); "
                         f"d {' / '.join(_f(v, 1) for v in z['distance_q25_median_q75'])}; {_f(s['objects_per_scan'][c], 2)} per scan")
        rows.append([c, *cells])
    rows.append(["class boxes per camera sample", *[_f(s["objects_per_sample"], 2) for s in st]])
    lines += _table(["class", *names], rows)

    lines += ["", "### Intensity ([0, 1])", "",
              "object = inside a class box; ground = outside, within ±0.3 m of the local ground; rest = the other points outside.", ""]
    rows = []
    for k in ("object", "ground", "rest"):
        for n, s in zip(names, st):
            it = s["intensity"][k]
            rows.append([k, n, str(it["n"]), _f(it["mean"], 3), *[_f(q, 3) for q in it["quantiles"]]])
    lines += _table(["points", "dataset", "n", "mean", *[f"q{int(100 * q):02d}" for q in ss.QUANTILES]], rows)

    lines += ["", "### Ground and clutter: points per scan outside every class box", "",
              "Rows: height above the local ground (m); columns: horizontal range (m). Local ground: 5th percentile "
              "of z in 2 m cells, lowest of the 3 x 3 cells around.", ""]
    he, re_ = ss.HEIGHT_EDGES, ss.RANGE_EDGES
    rows = []
    for i in range(len(he) - 1):
        for n, s in zip(names, st):
            row = s["clutter"]["points_per_scan"][i]
            rows.append([ss.range_label(he[i], he[i + 1]), n, *[f"{v:.0f}" for v in row], f"{sum(row):.0f}"])
    lines += _table(["height", "dataset", *[ss.range_label(a, b) for a, b in zip(re_[:-1], re_[1:])], "0-50"], rows)

    lines += ["", "### Images", "", "Values in [0, 1] of 8-bit full scale, mean over images (spread = std over images).", ""]
    rows = []
    for n, s in zip(names, st):
        im = s["images"]
        rows.append([n, " / ".join(_f(v, 3) for v in im["mean_rgb"]), " / ".join(_f(v, 3) for v in im["std_rgb"]),
                     f"{_f(im['rms_contrast'], 3)} ± {_f(im['rms_contrast_spread'], 3)}",
                     f"{_f(im['saturation'], 3)} ± {_f(im['saturation_spread'], 3)}",
                     f"{_f(im['gradient'], 4)} ± {_f(im['gradient_spread'], 4)}"])
    lines += _table(["dataset", "mean R / G / B", "std R / G / B", "RMS contrast (luma std)", "saturation (HSV)",
                     "gradient (luma / px)"], rows)
    return lines + [""]


METHOD = """\
How each number is computed (``ragno.data.sensor_stats``; scan = nuScenes keyframe, KITTI frame):

- Stored points: every point of the file; nuScenes stores every firing, those without a return
  near the origin (within 1 m, |z| < 5 cm: moved there by the motion compensation); they are left
  out of everything but the stored count. Returns nearer than 2.5 m are the ego's body ("body").
- Elevation of a ring: median of `atan2(z, hypot(x, y))` over its returns beyond 2.5 m in the
  sensor's own frame within ±30 deg of the directions square to the ego's travel, per scan, then
  the median over scans. nuScenes scans are motion-compensated: each point is moved along the
  travel direction by up to 0.44 m, which ahead and behind changes the range and so the apparent
  elevation (scene-0523: rings below -10 deg read 0.2-0.75 deg lower ahead than sideways, 0.1-0.25
  deg higher behind), sideways only the azimuth (left and right agree within 0.03-0.05 deg).
  `fit`: least squares `z = r tan(e) + h` over all the ring's returns (KITTI only).
- Azimuth step: median gap between consecutive returns of a ring sorted by azimuth (gaps of all
  rings pooled, per scan; median over scans). No-return share, two estimates, mean over scans:
  "bins" = share of the `round(360 / step)` azimuth bins (aligned on each ring's firing phase)
  holding no return; "count" = 1 - returns / bins. On nuScenes the motion compensation moves
  returns near the ego by up to 0.44 m, tens of degrees at the ego's body (< 2 m), some degrees at
  3-10 m, so the bins estimate there overstates the share: use "count" (nuScenes stores every
  firing, so counts are exact). Real KITTI holds ~3 % more returns than bins in its middle rings
  (pairs of returns half a step apart), where "count" understates: use "bins".
- Mount height: minus the median z (level frame) of the ground points in the ego's lane ahead and
  behind (4 m <= |x| < 12 m, |y| < 1.5 m).
  Sensor tilt: the angle between the sensor's z axis and the level frame's (nuScenes calibration;
  KITTI's velodyne frame is taken as level, so 0 by construction).
- Points per object: points (beyond 2.5 m, within 50 m) inside the rotated 3D box, boundary
  included; class boxes only (Car, Pedestrian, Cyclist; nuScenes bicycles are IGNORE without the
  attribute table); nuScenes boxes of the six cameras merged, duplicates removed.
- Local ground: 5th percentile of z of the points outside class boxes in 2 m x 2 m cells, then the
  lowest of the 3 x 3 cells around. Ground points: within ±0.3 m of it.
"""


def write_page(path: Path, data: dict[str, Any], figures: Sequence[str]) -> None:
    entries = data["datasets"]
    lines = ["# Simulated against real LiDAR-camera data", "", "Produced by:", "", "```", data["command"], "```", ""]
    older = sorted({e["command"] for e in entries if e["command"] != data["command"]})
    if older:
        lines += ["Columns kept from earlier runs (`--merge`), made by:", "", "```", *older, "```", ""]
    lines += [METHOD, ""]
    lines += [f"![{Path(f).stem}]({Path(f).name})" for f in figures] + [""]
    for group in GROUPS:
        members = [e for e in entries if e["format"] == group]
        members.sort(key=lambda e: (e["role"] != "real", e["created"]))
        if members:
            lines += group_section(group, members)
    write_text_atomic(path, "\n".join(lines))


# ----------------------------------------------------------------------------- figures


def _save(fig: Any, path: Path) -> None:
    """Write a figure atomically, as ``ragno.pictures.plots`` does (temporary name, then rename)."""
    import matplotlib.pyplot as plt

    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def _finish(fig: Any, out: Path, name: str) -> str:
    """Grid and legend on every panel, then write the figure as ``out / name``; returns ``name``."""
    for ax in fig.axes:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, out / name)
    return name


def figures(data: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    groups = [(g, sorted([e for e in data["datasets"] if e["format"] == g], key=lambda e: (e["role"] != "real", e["created"])))
              for g in GROUPS]
    groups = [(g, m) for g, m in groups if m]
    written = []
    centres = [(a + b) / 2 for a, b in zip(ss.RANGE_EDGES[:-1], ss.RANGE_EDGES[1:])]
    bins = [ss.range_label(a, b) for a, b in zip(ss.RANGE_EDGES[:-1], ss.RANGE_EDGES[1:])]

    # points per object against range, and the share of objects with no point
    fig, axes = plt.subplots(2 * len(groups), 3, figsize=(14, 6.2 * len(groups)), squeeze=False)
    for gi, (g, members) in enumerate(groups):
        for ci, c in enumerate(CLASSES):
            ax, az = axes[2 * gi][ci], axes[2 * gi + 1][ci]
            for j, e in enumerate(members):
                per = e["stats"]["points_per_object"][c]
                x = [centres[i] for i, b in enumerate(bins) if per[b]["n"]]
                if not x:
                    continue
                med = [max(per[b]["median"], 0.5) for b in bins if per[b]["n"]]
                lo = [max(per[b]["q25"], 0.5) for b in bins if per[b]["n"]]
                hi = [max(per[b]["q75"], 0.5) for b in bins if per[b]["n"]]
                style = "-" if e["role"] == "real" else "--"
                (line,) = ax.plot(x, med, style, marker="o", color=f"C{j}", label=f"{e['label']} (median, quartiles)")
                ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.15)
                az.plot(x, [100 * per[b]["zero_share"] for b in bins if per[b]["n"]], style, marker="s", color=f"C{j}",
                        label=e["label"])
            ax.set_yscale("log")
            ax.set_title(f"{GROUPS[g]}: {c}, points per object", fontsize=10)
            az.set_title(f"{c}: objects with 0 points (%)", fontsize=10)
            for a in (ax, az):
                a.set_xlabel("range of the box centre (m)")
                a.set_xlim(0, 50)
            az.set_ylim(0, 100)
    written.append(_finish(fig, out, "sim2real_objects.png"))

    # rings: elevation, its difference to the preset, no-return and body shares
    fig, axes = plt.subplots(len(groups), 3, figsize=(16, 4.8 * len(groups)), squeeze=False)
    for gi, (g, members) in enumerate(groups):
        ax, ad, an = axes[gi]
        first = next((e for e in members if e.get("preset")), None)
        preset = first["preset"] if first else None
        diff_key = "fit_elevation_deg" if g == "kitti" else "elevation_deg"  # as the page's table (group_section)
        for j, e in enumerate(members):
            R = e["stats"]["rings"]
            k = list(range(len(R["elevation_deg"])))
            style = "-" if e["role"] == "real" else "--"
            ax.plot(k, [v if v is not None else math.nan for v in R["elevation_deg"]], style, marker=".", color=f"C{j}",
                    label=f"{e['label']} measured")
            el = [v if v is not None else math.nan for v in R["elevation_deg"]]
            an.plot(el, [100 * (v or 0) for v in R["no_return_share"]], style, marker=".", color=f"C{j}",
                    label=f"{e['label']} no return (bins)")
            an.plot(el, [100 * (v or 0) for v in R.get("count_no_return_share", R["no_return_share"])], style, marker="+",
                    linewidth=0.8, color=f"C{j}", alpha=0.6, label=f"{e['label']} no return (count)")
            if any(R["near_share"]):
                an.plot(el, [100 * (v or 0) for v in R["near_share"]], ":", marker="x", color=f"C{j}",
                        label=f"{e['label']} ego body (< 2.5 m)")
            if preset:
                pe = preset["elevations_deg"]
                fit = R[diff_key]
                ad.plot(k[: len(pe)], [(v if v is not None else math.nan) - p for v, p in zip(fit, pe)], style,
                        marker=".", color=f"C{j}", label=f"{e['label']} - preset of {first['label']}")
        if preset:
            ax.plot(range(len(preset["elevations_deg"])), preset["elevations_deg"], "k:",
                    label=f"preset of {first['label']} ({preset['name']})")
        ax.set_title(f"{GROUPS[g]}: ring elevation (deg)")
        ax.set_xlabel("ring (0 = top laser)")
        ad.set_title(f"measured{' cone fit' if g == 'kitti' else ''} - preset elevation (deg)")
        ad.set_xlabel("ring (0 = top laser)")
        ad.axhline(0, color="k", linewidth=0.8)
        an.set_title("share of azimuth bins (%)")
        an.set_xlabel("ring elevation (deg)")
        an.set_ylim(0, 100)
    written.append(_finish(fig, out, "sim2real_rings.png"))

    # intensity histograms
    fig, axes = plt.subplots(len(groups), 3, figsize=(15, 4.2 * len(groups)), squeeze=False)
    for gi, (g, members) in enumerate(groups):
        for ki, k in enumerate(("object", "ground", "rest")):
            ax = axes[gi][ki]
            for j, e in enumerate(members):
                it = e["stats"]["intensity"][k]
                if not it["n"]:
                    continue
                edges = it["hist_edges"]
                ax.stairs([100 * v for v in it["hist"]], edges, color=f"C{j}", linestyle="-" if e["role"] == "real" else "--",
                          label=f"{e['label']} (median {_f(it['quantiles'][2], 3)})")
            ax.set_yscale("log")
            ax.set_title(f"{GROUPS[g]}: intensity of {k} points")
            ax.set_xlabel("intensity")
            ax.set_ylabel("% of points per bin")
    written.append(_finish(fig, out, "sim2real_intensity.png"))

    # ground and clutter: points per scan by height above the ground, and by range
    fig, axes = plt.subplots(len(groups), 2, figsize=(13, 4.2 * len(groups)), squeeze=False)
    he = ss.HEIGHT_EDGES
    hl = [ss.range_label(a, b) for a, b in zip(he[:-1], he[1:])]
    for gi, (g, members) in enumerate(groups):
        ah, ar = axes[gi]
        w = 0.8 / len(members)
        for j, e in enumerate(members):
            m = torch.tensor(e["stats"]["clutter"]["points_per_scan"], dtype=torch.float64)
            ah.bar([i + j * w for i in range(len(hl))], m.sum(dim=1).tolist(), width=w, color=f"C{j}", label=e["label"])
            ar.plot(centres, m[2:].sum(dim=0).tolist(), "-" if e["role"] == "real" else "--", marker="o", color=f"C{j}",
                    label=f"{e['label']} above 0.3 m")
            ar.plot(centres, m[1].tolist(), ":", marker="x", color=f"C{j}", label=f"{e['label']} ground")
        ah.set_xticks([i + 0.4 - w / 2 for i in range(len(hl))], hl)
        ah.set_yscale("log")
        ah.set_title(f"{GROUPS[g]}: points per scan outside class boxes", fontsize=10)
        ah.set_xlabel("height above the local ground (m)")
        ar.set_title("points per scan outside class boxes, by range", fontsize=10)
        ar.set_xlabel("horizontal range (m), bin centre")
        ar.set_yscale("log")
    written.append(_finish(fig, out, "sim2real_clutter.png"))
    return written


# ----------------------------------------------------------------------------- terminal


def print_summary(data: dict[str, Any]) -> None:
    table = Table(title="sim2real: headline numbers")
    for col in ("comparison", "dataset", "cars 20-30 m: n / 0 pts / median", "zero-pt cars (all)", "az. step", "mount",
                "no-return < horizon (bins / count)", "intensity median (ground)", "ground pts/scan", "clutter pts/scan", "image gradient"):
        table.add_column(col)
    for e in sorted(data["datasets"], key=lambda e: (e["format"], e["role"] != "real", e["created"])):
        s = e["stats"]
        car = s["points_per_object"]["Car"]
        cl = s["clutter"]["points_per_scan"]
        table.add_row(GROUPS[e["format"]], e["label"], _count_cell(car["20-30"]), _pct(car["all"]["zero_share"]),
                      f"{s['azimuth_step_deg']:.4f}", _f(s["mount_height_m"], 3),
                      f"{_pct(s['no_return_below_mean'])} / {_pct(s['count_no_return_below_mean'])}",
                      _f(s["intensity"]["ground"]["quantiles"][2], 3), f"{sum(cl[1]):.0f}", f"{sum(sum(r) for r in cl[2:]):.0f}",
                      _f(s["images"]["gradient"], 4))
    wide_console().print(table)


# ----------------------------------------------------------------------------- main


def _named(values: Sequence[str], default: str) -> list[tuple[str, Path]]:
    out = []
    for v in values:
        label, sep, path = v.partition("=")
        out.append((label, Path(path)) if sep else (default, Path(v)))
    return out


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", action="append", default=[], metavar="[LABEL=]DIR", help="a real dataset (label 'real')")
    ap.add_argument("--sim", action="append", default=[], metavar="LABEL=DIR", help="a simulated dataset (label 'sim')")
    ap.add_argument("--frames", type=int, default=None, help="at most this many scans per dataset (default all)")
    ap.add_argument("--json", type=Path, default=Path("docs/results/sim2real.json"), help="raw statistics, read with --merge")
    ap.add_argument("--page", type=Path, default=Path("docs/results/sim2real.md"), help="the Markdown page; figures beside it")
    ap.add_argument("--merge", action="store_true", help="keep the datasets of --json that this run does not recompute")
    args = ap.parse_args(argv)
    command = "python scripts/sim2real.py " + shlex.join(sys.argv[1:] if argv is None else list(argv))

    kept: list[dict[str, Any]] = []
    if args.merge and args.json.is_file():
        kept = json.loads(args.json.read_text())["datasets"]
    todo = [("real", label, p) for label, p in _named(args.real, "real")] + \
           [("sim", label, p) for label, p in _named(args.sim, "sim")]
    if not todo and not kept:
        ap.error("nothing to do: give --real / --sim datasets (or --merge with an existing --json)")
    new = []
    for role, label, root in todo:
        root = root.resolve()
        fmt, stats = compute(root, args.frames)
        new.append({"label": label, "role": role, "format": fmt, "root": str(root), "command": command,
                    "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "preset": sensor_preset(root), "stats": stats})
    replaced = {(e["format"], e["label"]) for e in new}
    entries = [e for e in kept if (e["format"], e["label"]) not in replaced] + new
    data = _clean({"schema": SCHEMA, "command": command, "datasets": entries})
    write_text_atomic(args.json, json.dumps(data, indent=1))
    args.page.parent.mkdir(parents=True, exist_ok=True)
    figs = figures(data, args.page.parent)
    write_page(args.page, data, figs)
    print_summary(data)
    print(f"wrote {args.page}, {args.json} and {', '.join(figs)} in {args.page.parent}")


if __name__ == "__main__":
    main()
