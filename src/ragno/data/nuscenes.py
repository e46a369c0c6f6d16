"""nuScenes reader: one ``Sample`` per (keyframe, camera), LIDAR_TOP points in that camera's frustum.

Layout (v1.0-mini / v1.0-trainval)::

    ROOT/<version>/{scene,sample,sample_data,calibrated_sensor,sensor,ego_pose,
                    sample_annotation,instance,category}.json   (attribute.json optional)
    ROOT/samples/LIDAR_TOP/*.pcd.bin    float32 x, y, z, intensity (0-255), ring (0 = lowest laser)
    ROOT/samples/CAM_*/*.jpg

The frame F of a (keyframe, camera) sample
------------------------------------------
F is rigidly attached to the ego vehicle at the LiDAR's timestamp. Its origin is the LiDAR's
position (the LIDAR_TOP ``calibrated_sensor`` translation); its z axis is the ego z axis (up);
its x axis is the ego x axis rotated about ego z by ``psi``, the yaw of the camera's optical axis:
the camera's z axis expressed in the ego frame at the LiDAR's timestamp (through the camera's
``calibrated_sensor`` rotation and the ego motion between the two timestamps), projected on the
ego xy plane. So x is horizontal and looks where the camera looked, y points to its left, and the
camera's principal ray (through the principal point) has y = 0 in F.

Points reach the image through the full chain
``lidar -> ego(t_lidar) -> global -> ego(t_camera) -> camera -> pixels``; ``Sample.lidar_to_image``
is ``K @ T_F->camera`` so projecting an F-frame point with it equals projecting the raw point
through that chain. Boxes (global frame) go ``global -> ego(t_lidar) -> F``.

Labels (PAPER.md): vehicle.car -> Car; human.pedestrian.* -> Pedestrian; vehicle.bicycle with
attribute cycle.with_rider -> Cyclist; every other category, and a bicycle whose rider cannot be
known because the attribute table is absent, is an ``IGNORE`` box keeping its category name.
A box belongs to a camera sample when its projection, clipped at the near plane, overlaps the image.
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from ragno.data.io import read_image, read_point_file, read_text
from ragno.data.quaternion import invert_rigid, quaternion_to_matrix, rigid_transform, transform_points, yaw_of
from ragno.errors import ConfigError, DataError
from ragno.geometry import box_corners, in_image, project
from ragno.structures import IGNORE, Boxes, FrameInfo, Sample

log = logging.getLogger(__name__)

#: Laser layers of the Velodyne HDL-32E on LIDAR_TOP.
NUM_LAYERS = 32
LIDAR_CHANNEL = "LIDAR_TOP"
DEFAULT_CAMERAS: tuple[str, ...] = (
    "CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
)  # fmt: skip
RIDER_ATTRIBUTE = "cycle.with_rider"
#: Near plane (m) for points and box projections, the same as ``geometry.in_image``'s default.
MIN_DEPTH = 0.1
#: The 12 edges of a box as corner pairs, in ``geometry.box_corners`` order (bottom face, top face).
_EDGES = torch.tensor([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


@dataclass(frozen=True)
class NuScenesCalib:
    """Calibration of one (keyframe, camera) sample, to write results back in nuScenes frames.

    Attributes:
        intrinsic (Tensor[3, 3], float64): camera matrix K (px).
        f_to_camera (Tensor[4, 4], float64): F -> camera (at the camera's timestamp), metres.
        f_to_global (Tensor[4, 4], float64): F -> nuScenes global frame (boxes are submitted there).
        lidar_to_f (Tensor[4, 4], float64): raw LIDAR_TOP sensor frame -> F.
    """

    intrinsic: Tensor
    f_to_camera: Tensor
    f_to_global: Tensor
    lidar_to_f: Tensor


def category_class(category: str, attributes: Sequence[str] | None) -> str | None:
    """Paper class of a nuScenes annotation, or ``None`` for an ``IGNORE`` box.

    Args:
        category: category name ("vehicle.car", "human.pedestrian.adult", ...).
        attributes: the annotation's attribute names; ``None`` when the attribute table is absent.
    """
    if category == "vehicle.car":
        return "Car"
    if category.startswith("human.pedestrian."):
        return "Pedestrian"
    if category == "vehicle.bicycle" and attributes is not None and RIDER_ATTRIBUTE in attributes:
        return "Cyclist"
    return None


_TOKEN = re.compile(r"[0-9a-f]{32}")
_RANGE = re.compile(r"(\d+)(?:-(\d*))?")


@dataclass(frozen=True)
class KeyframeSelection:
    """One entry of a nuScenes split (``data.splits.NAME`` or ``split=``): a whole scene, a range of a
    scene's keyframes, or one keyframe by its sample token.

    Attributes:
        scene (str | None): scene name ("scene-0523"); None for a sample token.
        first, last (int | None): keyframe indices in the scene, 0 = its first keyframe in time,
            inclusive; ``last`` None = to the scene's end; both None = the whole scene.
        token (str | None): a sample token (32 hexadecimal digits).
    """

    scene: str | None = None
    first: int | None = None
    last: int | None = None
    token: str | None = None

    @classmethod
    def parse(cls, entry: str) -> "KeyframeSelection":
        """``scene-0523`` | ``scene-0523:0-29`` (keyframes 0 to 29) | ``scene-0523:30-`` (30 to the end) |
        ``scene-0523:7`` (keyframe 7) | a sample token.

        Raises:
            ConfigError: an empty entry, a malformed range or one whose end lies before its start.
        """
        entry = str(entry).strip()
        if _TOKEN.fullmatch(entry):
            return cls(token=entry)
        name, sep, span = entry.rpartition(":")
        if not sep:
            name, span = entry, ""
        if not name:
            raise ConfigError(f"nuScenes split entry {entry!r}: give a scene name, scene:FIRST-LAST or a sample token")
        if not span:
            return cls(scene=name)
        m = _RANGE.fullmatch(span)
        if m is None:
            raise ConfigError(
                f"nuScenes split entry {entry!r}: the keyframe range must read FIRST-LAST, FIRST- or K "
                "(0-based, inclusive), e.g. scene-0523:0-29"
            )
        first = int(m.group(1))
        last = first if m.group(2) is None else (int(m.group(2)) if m.group(2) else None)
        if last is not None and last < first:
            raise ConfigError(f"nuScenes split entry {entry!r}: the range ends before it starts")
        return cls(scene=name, first=first, last=last)

    def keeps(self, index: int) -> bool:
        """Whether keyframe ``index`` of its scene is selected (scene entries only)."""
        lo = 0 if self.first is None else self.first
        return index >= lo and (self.last is None or index <= self.last)


def parse_selection(spec: str | Sequence[str] | None) -> list[KeyframeSelection] | None:
    """A split's entries: None (every scene), a list of entries, or one string of comma-separated ones."""
    if spec is None:
        return None
    items = spec.split(",") if isinstance(spec, str) else [str(e) for e in spec]
    return [KeyframeSelection.parse(e) for e in items if str(e).strip()]


def camera_frame(lidar_to_ego: Tensor, camera_to_ego: Tensor) -> Tensor:
    """The F -> ego (at the LiDAR's timestamp) transform, Tensor[4, 4] float64 (module docstring).

    Args:
        lidar_to_ego (Tensor[4, 4]): LIDAR_TOP calibrated_sensor pose; gives F's origin.
        camera_to_ego (Tensor[4, 4]): camera -> ego at the LiDAR's timestamp; gives F's yaw.

    Raises:
        ValueError: a camera looking straight up or down (no viewing direction on the ground).
    """
    axis = camera_to_ego[:3, 2]  # optical axis in the ego frame
    if math.hypot(float(axis[0]), float(axis[1])) < 1e-6:
        raise ValueError("camera looks straight up or down: its viewing direction has no yaw")
    psi = math.atan2(float(axis[1]), float(axis[0]))
    c, s = math.cos(psi), math.sin(psi)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return rigid_transform(R, lidar_to_ego[:3, 3])


def clipped_box2d(corners_cam: Tensor, intrinsic: Tensor, hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Image rectangles of boxes, clipped at the near plane and then to the image.

    The part of a box in front of the plane ``depth = MIN_DEPTH`` is a convex polytope whose
    vertices are the corners in front and the points where edges cross the plane; its projection's
    bounding rectangle is that of those vertices' projections.

    Args:
        corners_cam (Tensor[N, 8, 3]): corners in the camera frame (z = depth, m), box_corners order.
        intrinsic (Tensor[3, 3]): K.
        hw: image (height, width).

    Returns:
        box2d (Tensor[N, 4], float64): (u1, v1, u2, v2) clipped to ``[0, W] x [0, H]``, NaN where not visible.
        visible (Tensor[N], bool): the clipped projection overlaps the image with positive area.
    """
    h, w = hw
    c = corners_cam.to(torch.float64)
    a, b = c[:, _EDGES[:, 0]], c[:, _EDGES[:, 1]]  # [N, 12, 3]
    da, db = a[..., 2] - MIN_DEPTH, b[..., 2] - MIN_DEPTH
    crossing = (da * db) < 0
    t = torch.where(crossing, da / torch.where(crossing, da - db, torch.ones_like(da)), torch.zeros_like(da))
    cut = a + t.unsqueeze(-1) * (b - a)
    cand = torch.cat([c, cut], dim=1)  # [N, 20, 3]
    valid = torch.cat([c[..., 2] >= MIN_DEPTH, crossing], dim=1)
    hom = cand @ intrinsic.to(torch.float64).T
    uv = hom[..., :2] / hom[..., 2:].clamp(min=MIN_DEPTH * 0.5)
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    lo = torch.where(valid.unsqueeze(-1), uv, inf).amin(dim=1)
    hi = torch.where(valid.unsqueeze(-1), uv, -inf).amax(dim=1)
    visible = valid.any(dim=1) & (hi[:, 0] > 0) & (lo[:, 0] < w) & (hi[:, 1] > 0) & (lo[:, 1] < h)
    box2d = torch.stack(
        [lo[:, 0].clamp(0, w), lo[:, 1].clamp(0, h), hi[:, 0].clamp(0, w), hi[:, 1].clamp(0, h)], dim=1
    )
    return torch.where(visible.unsqueeze(1), box2d, torch.full_like(box2d, float("nan"))), visible


def _load_table(folder: Path, name: str, required: bool = True) -> list[dict[str, Any]] | None:
    path = folder / f"{name}.json"
    if not required and not path.is_file():
        return None
    try:
        records = json.loads(read_text(path, f"nuScenes {name} table"))
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise DataError(f"{path}: a nuScenes table must be a JSON list of records")
    return records


def _index(records: list[dict[str, Any]], path: Path, fields: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Records by token, after checking each has ``fields``."""
    need = ("token", *fields)
    for r in records:
        missing = [f for f in need if f not in r]
        if missing:
            raise DataError(f"{path}: record {r.get('token', '?')} lacks field(s) {missing}")
    return {r["token"]: r for r in records}


def _lookup(table: Mapping[str, Any], token: str, path: Path, by: str) -> Any:
    rec = table.get(token)
    if rec is None:
        raise DataError(f"{path}: no record with token {token!r} (referenced by {by})")
    return rec


def _f64(values: Any) -> Tensor:
    # float64 from the start: global coordinates (~1e3 m) lose ~1e-4 m in float32
    return torch.tensor(values, dtype=torch.float64)


@dataclass(frozen=True)
class _KeyframeBoxes:
    """A keyframe's annotations in the global frame (all of them, before any camera's selection)."""

    geom: Tensor  # [N, 10] float64: centre x, y, z; size w, l, h; rotation quaternion w, x, y, z
    names: tuple[str, ...]  # category names
    label: Tensor  # [N] long, class index or IGNORE
    few_points: Tensor  # [N] bool, fewer num_lidar_pts than min_lidar_points: dropped
    unknown_rider: Tensor  # [N] bool, bicycle made IGNORE for want of the attribute table


@dataclass(frozen=True)
class _SensorView:
    """One keyframe sample_data record, resolved: file, poses and (cameras) intrinsics."""

    file: Path
    sensor_to_ego: Tensor  # [4, 4] float64
    ego_to_global: Tensor  # [4, 4] float64
    intrinsic: Tensor | None  # [3, 3] float64, cameras only
    hw: tuple[int, int]  # (height, width), (0, 0) when the table does not say


class NuScenesReader:
    """Map-style dataset over nuScenes keyframes x cameras.

    Args:
        root: dataset folder holding ``<version>/`` and ``samples/``.
        version: table folder name ("v1.0-mini", "v1.0-trainval").
        cameras: camera channels; each keyframe gives one sample per camera, in this order.
        day_only: keep scenes whose description does not contain "night" (case-insensitive).
        scenes: what to keep (default every scene), combined with ``day_only``: a list of entries (or one
            string of comma-separated entries), each a scene name (``scene-0523``), a range of a scene's
            keyframes in time order, 0-based and inclusive (``scene-0523:0-29``, ``scene-0523:30-``), or a
            sample token (``KeyframeSelection``). Splits inside one scene: train ``[scene-0523:0-29]``,
            val ``[scene-0523:30-39]``.
        classes: detection classes in label order, a subset of ("Car", "Pedestrian", "Cyclist");
            boxes of the others become ``IGNORE``.
        min_lidar_points: drop annotations with fewer ``num_lidar_pts`` (counted in ``box_counts``).

    Attributes:
        frame_ids (list[str]): "<sample_token>/<CAM_NAME>" of each sample.
        box_counts (dict[str, int]): over the selected keyframes' annotations,
            "few_lidar_points": dropped for ``min_lidar_points``;
            "unknown_rider": bicycles made ``IGNORE`` because the attribute table is absent.
            Each sample's ``dropped_boxes`` holds the same counts over the boxes its camera sees.

    Raises:
        DataError: missing folder or table (the message names the file), malformed records,
            dangling tokens, cameras or scenes that the tables do not have.
        ConfigError: classes nuScenes does not map to, or a camera named twice.
    """

    def __init__(
        self,
        root: str | Path,
        version: str = "v1.0-mini",
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        day_only: bool = True,
        scenes: str | Sequence[str] | None = None,
        classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
        min_lidar_points: int = 0,
    ) -> None:
        self.root = Path(root)
        self.version = version
        self.cameras = tuple(cameras)
        self.classes = tuple(classes)
        unknown = [c for c in self.classes if c not in ("Car", "Pedestrian", "Cyclist")]
        if unknown:
            raise ConfigError(f"classes: nuScenes maps only to Car, Pedestrian, Cyclist; got {unknown}")
        if len(set(self.cameras)) != len(self.cameras) or not self.cameras:
            raise ConfigError(f"cameras: need distinct camera channels, got {self.cameras}")
        folder = self.root / version
        if not folder.is_dir():
            raise DataError(f"{folder}: nuScenes table folder not found (root {self.root}, version {version!r})")
        self._folder = folder
        t = {n: _load_table(folder, n) for n in (
            "scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose",
            "sample_annotation", "instance", "category",
        )}  # fmt: skip
        attribute = _load_table(folder, "attribute", required=False)
        p = {n: folder / f"{n}.json" for n in (*t, "attribute")}

        scene = _index(t["scene"], p["scene"], ("name", "description"))
        samples = _index(t["sample"], p["sample"], ("timestamp", "scene_token"))
        selection = parse_selection(scenes)
        names = self._scene_names(selection, scene, samples, p)
        chosen = self._choose_scenes(scene, p["scene"], day_only, names)
        keyframes = sorted(
            (s for s in samples.values() if s["scene_token"] in chosen),
            key=lambda s: (chosen[s["scene_token"]], s["timestamp"]),
        )
        if selection is not None:
            keyframes = self._select_keyframes(keyframes, selection, scene, p["sample"])
        self._views = self._resolve_views(t, p, {s["token"] for s in keyframes})
        self._keyframes = [s["token"] for s in keyframes]
        for tok in self._keyframes:
            for ch in (LIDAR_CHANNEL, *self.cameras):
                if (tok, ch) not in self._views:
                    raise DataError(f"{p['sample_data']}: keyframe {tok} has no {ch} sample_data record")
        self._items = [(k, cam) for k in range(len(self._keyframes)) for cam in self.cameras]
        self.frame_ids = [f"{self._keyframes[k]}/{cam}" for k, cam in self._items]
        self.has_labels = len(t["sample_annotation"]) > 0
        self.box_counts: dict[str, int] = {"few_lidar_points": 0, "unknown_rider": 0}
        self._load_annotations(t, p, attribute, set(self._keyframes), min_lidar_points)

    @staticmethod
    def _scene_names(
        selection: list[KeyframeSelection] | None, scene: dict[str, dict[str, Any]],
        samples: dict[str, dict[str, Any]], p: dict[str, Path],
    ) -> list[str] | None:
        """The scene names a selection draws from (a token's scene included); None for every scene."""
        if selection is None:
            return None
        names = []
        for sel in selection:
            if sel.token is None:
                names.append(sel.scene)
                continue
            rec = samples.get(sel.token)
            if rec is None:
                raise DataError(f"scenes: sample token {sel.token} is not in {p['sample']}")
            names.append(_lookup(scene, rec["scene_token"], p["scene"], f"sample {sel.token}")["name"])
        return names

    @staticmethod
    def _select_keyframes(
        keyframes: list[dict[str, Any]], selection: list[KeyframeSelection], scene: dict[str, dict[str, Any]], path: Path
    ) -> list[dict[str, Any]]:
        """The keyframes (scene order, then time) that some entry of ``selection`` keeps.

        Raises:
            DataError: a range past its scene's last keyframe (naming the scene's count).
        """
        index: dict[str, int] = {}
        per_scene: dict[str, int] = {}
        for s in keyframes:
            name = scene[s["scene_token"]]["name"]
            index[s["token"]] = per_scene.get(name, 0)
            per_scene[name] = index[s["token"]] + 1
        for sel in selection:
            n = per_scene.get(sel.scene or "", 0)
            if sel.scene is not None and sel.first is not None and n and max(sel.first, sel.last or 0) >= n:
                raise DataError(
                    f"scenes: {sel.scene}:{sel.first}-{'' if sel.last is None else sel.last} reaches past the scene's "
                    f"{n} keyframes (0-{n - 1}) in {path}"
                )
        tokens = {sel.token for sel in selection if sel.token is not None}
        return [
            s for s in keyframes
            if s["token"] in tokens
            or any(sel.scene == scene[s["scene_token"]]["name"] and sel.keeps(index[s["token"]]) for sel in selection)
        ]  # fmt: skip

    @staticmethod
    def _choose_scenes(
        scene: dict[str, dict[str, Any]], path: Path, day_only: bool, names: Sequence[str] | None
    ) -> dict[str, int]:
        """Selected scene tokens -> their order in the scene table."""
        by_name = {s["name"]: tok for tok, s in scene.items()}
        if names is not None:
            missing = sorted(set(names) - set(by_name))
            if missing:
                raise DataError(f"scenes: {missing} not in {path}")
        order = {}
        for i, (tok, s) in enumerate(scene.items()):
            if names is not None and s["name"] not in names:
                continue
            if day_only and "night" in str(s["description"]).lower():
                continue
            order[tok] = i
        return order

    def _resolve_views(
        self, t: dict[str, list[dict[str, Any]]], p: dict[str, Path], keyframes: set[str]
    ) -> dict[tuple[str, str], _SensorView]:
        """(sample token, channel) -> the keyframe sample_data of that channel, resolved."""
        sensor = _index(t["sensor"], p["sensor"], ("channel",))
        calib = _index(t["calibrated_sensor"], p["calibrated_sensor"], ("sensor_token", "translation", "rotation"))
        pose = _index(t["ego_pose"], p["ego_pose"], ("translation", "rotation"))
        fields = ("sample_token", "ego_pose_token", "calibrated_sensor_token", "filename", "is_key_frame")
        data = _index(t["sample_data"], p["sample_data"], fields)
        channels = {s["channel"] for s in sensor.values()}
        missing = [c for c in (LIDAR_CHANNEL, *self.cameras) if c not in channels]
        if missing:
            raise DataError(f"cameras: channel(s) {missing} not in {p['sensor']}")
        wanted = {LIDAR_CHANNEL, *self.cameras}
        views: dict[tuple[str, str], _SensorView] = {}
        for sd in data.values():
            if not sd["is_key_frame"] or sd["sample_token"] not in keyframes:
                continue
            cs = _lookup(calib, sd["calibrated_sensor_token"], p["calibrated_sensor"], f"sample_data {sd['token']}")
            ch = _lookup(sensor, cs["sensor_token"], p["sensor"], f"calibrated_sensor {cs['token']}")["channel"]
            if ch not in wanted:
                continue
            key = (sd["sample_token"], ch)
            if key in views:
                raise DataError(f"{p['sample_data']}: two {ch} keyframe records for sample {sd['sample_token']}")
            ep = _lookup(pose, sd["ego_pose_token"], p["ego_pose"], f"sample_data {sd['token']}")
            intrinsic = None
            if ch != LIDAR_CHANNEL:
                k = _f64(cs.get("camera_intrinsic") or [])
                if k.shape != (3, 3):
                    raise DataError(
                        f"{p['calibrated_sensor']}: record {cs['token']} ({ch}) has no 3x3 camera_intrinsic"
                    )
                intrinsic = k
            try:
                sensor_to_ego = rigid_transform(_f64(cs["rotation"]), _f64(cs["translation"]))
                ego_to_global = rigid_transform(_f64(ep["rotation"]), _f64(ep["translation"]))
            except (ValueError, TypeError) as e:
                raise DataError(f"{p['sample_data']}: bad pose for sample_data {sd['token']} ({e})") from None
            hw = (int(sd.get("height") or 0), int(sd.get("width") or 0))
            views[key] = _SensorView(self.root / sd["filename"], sensor_to_ego, ego_to_global, intrinsic, hw)
        return views

    def _load_annotations(
        self,
        t: dict[str, list[dict[str, Any]]],
        p: dict[str, Path],
        attribute: list[dict[str, Any]] | None,
        keyframes: set[str],
        min_lidar_points: int,
    ) -> None:
        """Global-frame boxes of the selected keyframes, grouped by sample token."""
        category = _index(t["category"], p["category"], ("name",))
        instance = _index(t["instance"], p["instance"], ("category_token",))
        attr_name = None if attribute is None else {
            tok: a["name"] for tok, a in _index(attribute, p["attribute"], ("name",)).items()
        }
        fields = ("sample_token", "instance_token", "translation", "size", "rotation")
        rows: dict[str, list[tuple[list[float], str, int, bool, bool]]] = {k: [] for k in keyframes}
        for a in _index(t["sample_annotation"], p["sample_annotation"], fields).values():
            if a["sample_token"] not in keyframes:
                continue
            few = int(a.get("num_lidar_pts", 0)) < min_lidar_points
            self.box_counts["few_lidar_points"] += few
            inst = _lookup(instance, a["instance_token"], p["instance"], f"sample_annotation {a['token']}")
            name = _lookup(category, inst["category_token"], p["category"], f"instance {inst['token']}")["name"]
            attrs = None
            if attr_name is not None:
                attrs = [_lookup(attr_name, tok, p["attribute"], f"sample_annotation {a['token']}")
                         for tok in a.get("attribute_tokens", [])]
            unknown_rider = attr_name is None and name == "vehicle.bicycle" and not few
            self.box_counts["unknown_rider"] += unknown_rider
            cls = category_class(name, attrs)
            label = self.classes.index(cls) if cls in self.classes else IGNORE
            geom = [*a["translation"], *a["size"], *a["rotation"]]
            ok = len(geom) == 10 and all(isinstance(v, (int, float)) and math.isfinite(v) for v in geom)
            if not ok or min(geom[3:6]) <= 0:
                raise DataError(
                    f"{p['sample_annotation']}: record {a['token']} needs finite translation (3), positive size (3)"
                    " and rotation (4)"
                )
            rows[a["sample_token"]].append((geom, name, label, few, unknown_rider))
        if attribute is None:
            log.warning(
                "%s: no attribute table; %d bicycle annotation(s) cannot be told ridden or parked: IGNORE boxes",
                self._folder / "attribute.json",
                self.box_counts["unknown_rider"],
            )
        self._boxes: dict[str, _KeyframeBoxes] = {}
        for tok, r in rows.items():
            self._boxes[tok] = _KeyframeBoxes(
                geom=torch.tensor(np.array([row[0] for row in r], dtype=np.float64).reshape(-1, 10)),
                names=tuple(row[1] for row in r),
                label=torch.tensor([row[2] for row in r], dtype=torch.long),
                few_points=torch.tensor([row[3] for row in r], dtype=torch.bool),
                unknown_rider=torch.tensor([row[4] for row in r], dtype=torch.bool),
            )

    def __len__(self) -> int:
        return len(self._items)

    def lidar_files(self) -> list[tuple[str, Path]]:
        """(sample token, LIDAR_TOP file) of every selected keyframe, in keyframe order."""
        return [(tok, self._views[(tok, LIDAR_CHANNEL)].file) for tok in self._keyframes]

    def calibration(self, i: int) -> tuple[NuScenesCalib, tuple[int, int]]:
        """Calibration of sample ``i`` and its image (height, width) per the tables ((0, 0) if unknown)."""
        k, cam = self._items[i]
        tok = self._keyframes[k]
        lidar, camera = self._views[(tok, LIDAR_CHANNEL)], self._views[(tok, cam)]
        assert camera.intrinsic is not None
        camera_to_global = camera.ego_to_global @ camera.sensor_to_ego
        f_to_ego = camera_frame(lidar.sensor_to_ego, invert_rigid(lidar.ego_to_global) @ camera_to_global)
        f_to_global = lidar.ego_to_global @ f_to_ego
        # F -> ego(t_lidar) -> global -> ego(t_camera) -> camera
        f_to_camera = invert_rigid(camera_to_global) @ f_to_global
        lidar_to_f = invert_rigid(f_to_ego) @ lidar.sensor_to_ego
        return NuScenesCalib(camera.intrinsic, f_to_camera, f_to_global, lidar_to_f), camera.hw

    def __getitem__(self, i: int) -> Sample:
        """Sample ``i``: points (F frame, in the camera's frustum; intensity 0-255 scaled to [0, 1]),
        layers (31 - ring), image, ``lidar_to_image`` (F -> pixels) and the boxes seen by the camera."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample index {i} out of range for {len(self)} samples")
        i %= len(self)
        k, cam = self._items[i]
        tok = self._keyframes[k]
        calib, hw_table = self.calibration(i)
        lidar_file, image_file = self._views[(tok, LIDAR_CHANNEL)].file, self._views[(tok, cam)].file

        raw, n_nonfinite = read_point_file(lidar_file, 5)
        ring = raw[:, 4]
        if bool(((ring < 0) | (ring > NUM_LAYERS - 1) | (ring != ring.round())).any()):
            raise DataError(f"{lidar_file}: ring index (5th field) must be an integer in 0-{NUM_LAYERS - 1}")
        image = read_image(image_file)
        hw = (int(image.shape[0]), int(image.shape[1]))
        if hw_table != (0, 0) and hw_table != hw:
            raise DataError(
                f"{image_file}: image is {hw[1]}x{hw[0]} but sample_data says {hw_table[1]}x{hw_table[0]}"
            )

        lidar_to_image = calib.intrinsic @ calib.f_to_camera[:3]
        xyz = transform_points(calib.lidar_to_f, raw[:, :3]).to(torch.float32)
        # select with the stored float32 points so that every kept point projects inside the image
        uv, depth = project(xyz, lidar_to_image)
        boxes, box_counts = self._camera_boxes(tok, calib, hw)
        sample = Sample(
            points=torch.cat([xyz, raw[:, 3:4] / 255.0], dim=1),
            layer=(NUM_LAYERS - 1) - ring.to(torch.long),
            num_layers=NUM_LAYERS,
            image=image,
            lidar_to_image=lidar_to_image,
            boxes=boxes,
            dontcare=torch.zeros(0, 4),
            has_labels=self.has_labels,
            info=FrameInfo(
                dataset="nuscenes",
                frame_id=self.frame_ids[i],
                files={"lidar": str(lidar_file), "image": str(image_file)},
                camera=cam,
                calib=calib,
                image_size=hw,
            ),
            dropped={"nonfinite": n_nonfinite},
            dropped_boxes=box_counts,
        )
        return sample.keep_points(in_image(uv, depth, hw, MIN_DEPTH), "outside_image")

    def _camera_boxes(self, tok: str, calib: NuScenesCalib, hw: tuple[int, int]) -> tuple[Boxes, dict[str, int]]:
        """The keyframe's boxes moved into F, restricted to those visible in this camera, and the counts
        of visible boxes dropped ("few_lidar_points") or made ``IGNORE`` ("unknown_rider")."""
        kb = self._boxes[tok]
        geom, names, label = kb.geom, kb.names, kb.label
        if len(names) == 0:
            return Boxes.empty(), {"few_lidar_points": 0, "unknown_rider": 0}
        global_to_f = invert_rigid(calib.f_to_global)
        center = transform_points(global_to_f, geom[:, 0:3])
        size = geom[:, [4, 3, 5]]  # nuScenes (w, l, h) -> (l, w, h)
        rot = global_to_f[:3, :3] @ quaternion_to_matrix(geom[:, 6:10])  # box -> F, [N, 3, 3]
        n = len(names)
        local = box_corners(torch.zeros(n, 3, dtype=torch.float64), size, torch.zeros(n, dtype=torch.float64))
        corners = local @ rot.transpose(1, 2) + center.unsqueeze(1)  # exact corners in F, [N, 8, 3]
        corners_cam = corners @ calib.f_to_camera[:3, :3].T + calib.f_to_camera[:3, 3]
        box2d, visible = clipped_box2d(corners_cam, calib.intrinsic, hw)
        boxes = Boxes.create(center, size, yaw_of(rot), label, box2d=box2d, names=names)
        counts = {
            "few_lidar_points": int((visible & kb.few_points).sum()),
            "unknown_rider": int((visible & kb.unknown_rider).sum()),
        }
        return boxes.select(visible & ~kb.few_points), counts
