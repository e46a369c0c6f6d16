"""Simulated frames written in the nuScenes layout (v1.0-mini style), read back by ``NuScenesReader``.

Layout::

    ROOT/<version>/{scene,sample,sample_data,calibrated_sensor,sensor,ego_pose,sample_annotation,
                    instance,category,attribute,visibility,log}.json
    ROOT/samples/LIDAR_TOP/<name>.pcd.bin   float32 x, y, z, intensity (0-255), ring (0 = lowest laser)
    ROOT/samples/CAM_*/<name>.jpg

Frames
------
* Every frame is one keyframe (sample); ``frames_per_scene`` consecutive frames make a scene. The
  ego drives straight through a scene at 10 m/s, a keyframe every 0.5 s (5 m), each scene starting
  at its own place and heading of the global frame. The simulated street is drawn anew at every
  keyframe (the frames are independent), so each annotation is its own instance.
* LIDAR_TOP is mounted as on the nuScenes car: 0.986 m ahead of the ego origin (rear axle, on the
  ground), at the sensor's mount height, its x axis to the right and y forward (a -90 degree yaw);
  the simulator's LiDAR frame (x forward, y left) is turned into it: ``(x, y, z) -> (-y, x, z)``.
  Rings: ``ring = num_layers - 1 - row`` (nuScenes counts from the lowest laser).
* The cameras are the simulator's six (CAM_FRONT, ...); their ``calibrated_sensor`` is
  camera -> ego from ``CameraModel.lidar_to_cam``. LiDAR and cameras of a keyframe share one
  timestamp and one ego pose (the simulated scene is a single instant); each sample_data still
  has its own ego_pose record, as in nuScenes.
* Annotations: every labelled object of the scene (all around the ego, with its LiDAR point
  count, also 0), box in the global frame (``size`` = w, l, h; ``rotation`` = quaternion w, x, y, z).
  Car -> vehicle.car, Pedestrian -> human.pedestrian.adult, Cyclist -> vehicle.bicycle with
  ``cycle.with_rider`` (the box holds bicycle and rider, as nuScenes draws it). Distractors are
  not annotated (see ``write_kitti``). Visibility: the best camera's visible fraction, in
  nuScenes' four bins.

Resuming: each frame's records are kept in ``.ragno_synth/nuscenes/%06d.json`` (the frame's marker,
written after its point cloud and images); ``finish`` links them (prev / next, scenes) into the
tables, written into a temporary folder that then replaces ``ROOT/<version>``, and writes the scene
names of the train / val splits to ``ROOT/ragno_scene_splits.json``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ragno.data.nuscenes import DEFAULT_CAMERAS, LIDAR_CHANNEL, NUM_LAYERS, RIDER_ATTRIBUTE
from ragno.data.synthetic.files import STATE_DIR, TMP_SUFFIX, split_frames, write_atomic, write_text_if_changed
from ragno.data.synthetic.lidar import make_sensor
from ragno.data.synthetic.records import SimConfig, SimFrame, SimObject
from ragno.errors import ConfigError

#: LIDAR_TOP position on the ego (m, ego frame), as on the nuScenes car; z is the sensor's mount height.
LIDAR_XY = (0.985793, 0.0)
#: Simulator LiDAR axes (x forward, y left) -> nuScenes LIDAR_TOP axes (x right, y forward).
SIM_TO_LIDAR_TOP = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
KEYFRAME_INTERVAL_US = 500_000
SPEED = 10.0  # m/s along a scene
FIRST_TIMESTAMP_US = 1_600_000_000_000_000
SCENE_INTERVAL_US = 100_000_000
JPEG_QUALITY = 92
#: Scene names of the train and val splits (nuScenes keeps its splits in code; ``data.splits`` takes them).
SPLITS = "ragno_scene_splits.json"
CATEGORIES: dict[str, tuple[str, str]] = {
    "Car": ("vehicle.car", "Vehicle designed primarily for personal use."),
    "Pedestrian": ("human.pedestrian.adult", "Adult subcategory."),
    "Cyclist": ("vehicle.bicycle", "Human powered 2-wheeled vehicle; the box holds the rider, if any."),
}
ATTRIBUTES: tuple[str, ...] = (
    "vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
    "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving",
)  # fmt: skip
#: Attributes of an object that no camera sees, as the simulator gives them to the seen ones (per camera label).
DEFAULT_ATTRIBUTES: dict[str, tuple[str, ...]] = {
    "Car": ("vehicle.parked",),
    "Pedestrian": ("pedestrian.moving",),
    "Cyclist": (RIDER_ATTRIBUTE,),
}
#: nuScenes visibility tokens "1".."4": upper bounds of the visible fraction of each bin.
VISIBILITY = (("1", "v0-40", 0.4), ("2", "v40-60", 0.6), ("3", "v60-80", 0.8), ("4", "v80-100", 1.0))
_TABLES = (
    "scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "sample_annotation",
    "instance", "category", "attribute", "visibility", "log",
)  # fmt: skip


def matrix_to_quaternion(R: np.ndarray) -> list[float]:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix (ndarray[3, 3]),
    the inverse of ``ragno.data.quaternion.quaternion_to_matrix`` (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)
    t = np.trace(m)
    cands = np.array([t, m[0, 0], m[1, 1], m[2, 2]])
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    qa = np.array(q) / np.linalg.norm(q)
    return (qa if qa[0] >= 0 else -qa).tolist()


def rotation_z(angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) around z, ndarray[3, 3]."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def lidar_top_points(points: np.ndarray, ring: np.ndarray, num_layers: int) -> np.ndarray:
    """A ``.pcd.bin`` point array (ndarray[P, 5] float32: x, y, z in LIDAR_TOP axes, intensity 0-255,
    ring with 0 = lowest laser) of simulator points (ndarray[P, 4], intensity in [0, 1]) and rows (0 = top)."""
    out = np.empty((points.shape[0], 5), dtype=np.float32)
    out[:, :3] = points[:, :3].astype(np.float64) @ SIM_TO_LIDAR_TOP.T
    out[:, 3] = points[:, 3] * 255.0
    out[:, 4] = (num_layers - 1) - ring
    return out


def lidar_to_ego(mount_height: float) -> np.ndarray:
    """LIDAR_TOP sensor frame -> ego frame, ndarray[4, 4]."""
    T = np.eye(4)
    T[:3, :3] = SIM_TO_LIDAR_TOP.T
    T[:3, 3] = (*LIDAR_XY, mount_height)
    return T


def sim_to_ego(mount_height: float) -> np.ndarray:
    """Simulator LiDAR frame -> ego frame, ndarray[4, 4] (same axes; the LiDAR's position)."""
    T = np.eye(4)
    T[:3, 3] = (*LIDAR_XY, mount_height)
    return T


def ego_pose(index: int, frames_per_scene: int) -> tuple[np.ndarray, int, int]:
    """Ego -> global transform (ndarray[4, 4]), timestamp (µs) and scene number of frame ``index``."""
    scene, k = divmod(index, frames_per_scene)
    heading = math.radians((scene * 47) % 360 - 180)
    origin = np.array([500.0 + 400.0 * (scene % 8), 500.0 + 400.0 * (scene // 8), 0.0])
    step = SPEED * KEYFRAME_INTERVAL_US * 1e-6
    T = np.eye(4)
    T[:3, :3] = rotation_z(heading)
    T[:3, 3] = origin + k * step * np.array([math.cos(heading), math.sin(heading), 0.0])
    return T, FIRST_TIMESTAMP_US + scene * SCENE_INTERVAL_US + k * KEYFRAME_INTERVAL_US, scene


def annotation_box(obj: SimObject, sim_to_global: np.ndarray) -> tuple[list[float], list[float], list[float]]:
    """A simulated object's nuScenes box: translation (global, m), size (w, l, h), rotation (w, x, y, z)."""
    center = sim_to_global[:3, :3] @ np.asarray(obj.center, dtype=np.float64) + sim_to_global[:3, 3]
    l, w, h = (float(v) for v in obj.size)
    rot = sim_to_global[:3, :3] @ rotation_z(float(obj.yaw))
    return center.tolist(), [w, l, h], matrix_to_quaternion(rot)


def visibility_token(fraction: float) -> str:
    """nuScenes visibility bin ("1": 0-40 %, ..., "4": 80-100 %) of a visible fraction in [0, 1]."""
    for token, _, upper in VISIBILITY:
        if fraction <= upper:
            return token
    return VISIBILITY[-1][0]


def jpeg_bytes(image: np.ndarray) -> bytes:
    """JPEG file bytes of an RGB uint8 image (ndarray[H, W, 3])."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise OSError("could not encode JPEG")
    return buf.tobytes()


class NuScenesWriter:
    """Writes simulated frames into ``root`` in the nuScenes layout (module docstring).

    Args:
        root: the dataset folder.
        config: the simulator config; its cameras must be "nuscenes" and its sensor have 32 lasers
            (``NuScenesReader`` reads HDL-32E rings 0-31).
        version: table folder name.
        frames_per_scene: keyframes per scene.
    """

    format = "nuscenes"

    def __init__(self, root: Path, config: SimConfig, version: str = "v1.0-mini", frames_per_scene: int = 10) -> None:
        if config.cameras != "nuscenes":
            raise ValueError(f"NuScenesWriter needs SimConfig(cameras='nuscenes'), got {config.cameras!r}")
        lasers = make_sensor(config).num_layers
        if lasers != NUM_LAYERS:
            raise ConfigError(
                f"sensor={config.sensor!r} has {lasers} lasers but the nuScenes layout holds a {NUM_LAYERS}-laser "
                "LIDAR_TOP (rings 0-31, as NuScenesReader reads them): use sensor=hdl32 or a 32-angle elevation table"
            )
        if int(frames_per_scene) < 1:
            raise ConfigError(f"nuscenes.frames_per_scene={frames_per_scene} must be >= 1")
        if not version or "/" in version:
            raise ConfigError(f"nuscenes.version={version!r} must be a folder name")
        self.root = Path(root)
        self.version = version
        self.frames_per_scene = int(frames_per_scene)
        self.prefix = "ragno-" + config.fingerprint()[:8]

    def options(self) -> dict[str, Any]:
        return {"version": self.version, "frames_per_scene": self.frames_per_scene}

    def token(self, *parts: object) -> str:
        """A 32-hex-digit token, unique to this dataset and ``parts``."""
        return hashlib.md5("/".join([self.prefix, *map(str, parts)]).encode()).hexdigest()

    def fragment_path(self, index: int) -> Path:
        return self.root / STATE_DIR / "nuscenes" / f"{index:06d}.json"

    def sample_files(self, index: int) -> dict[str, str]:
        """Channel -> file name relative to ``root`` of frame ``index``."""
        _, ts, scene = ego_pose(index, self.frames_per_scene)
        base = f"{self.prefix}-scene-{scene:04d}"
        out = {LIDAR_CHANNEL: f"samples/{LIDAR_CHANNEL}/{base}__{LIDAR_CHANNEL}__{ts}.pcd.bin"}
        for cam in DEFAULT_CAMERAS:
            out[cam] = f"samples/{cam}/{base}__{cam}__{ts}.jpg"
        return out

    def frame_done(self, index: int) -> bool:
        files = [self.root / f for f in self.sample_files(index).values()]
        return self.fragment_path(index).is_file() and all(p.is_file() for p in files)

    def write_frame(self, frame: SimFrame) -> None:
        names = sorted(v.camera.name for v in frame.views)
        if names != sorted(DEFAULT_CAMERAS):
            raise ValueError(f"a nuScenes frame needs the cameras {list(DEFAULT_CAMERAS)}, got {names}")
        i = frame.index
        files = self.sample_files(i)
        L = frame.sensor.num_layers
        write_atomic(self.root / files[LIDAR_CHANNEL], lidar_top_points(frame.points, frame.ring, L).tobytes())
        for view in frame.views:
            write_atomic(self.root / files[view.camera.name], jpeg_bytes(view.image))
        write_atomic(self.fragment_path(i), json.dumps(self.records(frame)).encode())

    def records(self, frame: SimFrame) -> dict[str, Any]:
        """The table records of one frame (unlinked: prev / next and scenes are set by ``finish``)."""
        i = frame.index
        mount = float(frame.sensor.mount_height)
        ego_to_global, ts, scene = ego_pose(i, self.frames_per_scene)
        sample_tok = self.token("sample", i)
        files = self.sample_files(i)
        sensors = [(LIDAR_CHANNEL, lidar_to_ego(mount), [], (0, 0))]
        for v in frame.views:
            cam_to_ego = sim_to_ego(mount) @ np.linalg.inv(np.asarray(v.camera.lidar_to_cam, dtype=np.float64))
            K = np.asarray(v.camera.K, dtype=np.float64).tolist()
            sensors.append((v.camera.name, cam_to_ego, K, (int(v.image.shape[0]), int(v.image.shape[1]))))
        sample_data, poses, calibrated = [], [], []
        pose_q = matrix_to_quaternion(ego_to_global[:3, :3])
        for channel, to_ego, K, (h, w) in sensors:
            sd_tok = self.token("sample_data", i, channel)
            cs_tok = self.token("calibrated_sensor", channel)
            calibrated.append({
                "token": cs_tok, "sensor_token": self.token("sensor", channel),
                "translation": to_ego[:3, 3].tolist(), "rotation": matrix_to_quaternion(to_ego[:3, :3]),
                "camera_intrinsic": K,
            })  # fmt: skip
            poses.append({"token": sd_tok, "timestamp": ts, "rotation": pose_q, "translation": ego_to_global[:3, 3].tolist()})
            sample_data.append({
                "token": sd_tok, "sample_token": sample_tok, "ego_pose_token": sd_tok, "calibrated_sensor_token": cs_tok,
                "timestamp": ts, "fileformat": "pcd" if channel == LIDAR_CHANNEL else "jpg", "is_key_frame": True,
                "height": h, "width": w, "filename": files[channel], "prev": "", "next": "", "_channel": channel,
            })  # fmt: skip
        return {
            "index": i,
            "scene": scene,
            "sample": {"token": sample_tok, "timestamp": ts, "prev": "", "next": "", "scene_token": self.token("scene", scene)},
            "sample_data": sample_data,
            "ego_pose": poses,
            "calibrated_sensor": calibrated,
            **self.annotations(frame, ego_to_global @ sim_to_ego(mount), sample_tok),
        }

    def annotations(self, frame: SimFrame, sim_to_global: np.ndarray, sample_tok: str) -> dict[str, list[dict[str, Any]]]:
        """sample_annotation and instance records of the frame's labelled objects."""
        counts = np.bincount(frame.point_instance[frame.point_instance >= 0].astype(np.int64), minlength=1)
        seen: dict[int, tuple[float, set[str]]] = {}
        for view_labels in frame.labels:
            for lab in view_labels:
                best, attrs = seen.get(lab.instance, (0.0, set()))
                seen[lab.instance] = (max(best, float(lab.visible_fraction)), attrs | set(lab.attributes))
        anns, instances = [], []
        for obj in frame.objects:
            if not obj.labelled:
                continue
            category = CATEGORIES[obj.kind][0]
            visible, attrs = seen.get(obj.instance, (0.0, set(DEFAULT_ATTRIBUTES.get(obj.kind, ()))))
            translation, size, rotation = annotation_box(obj, sim_to_global)
            ann_tok = self.token("sample_annotation", frame.index, obj.instance)
            inst_tok = self.token("instance", frame.index, obj.instance)
            n_points = int(counts[obj.instance]) if 0 <= obj.instance < counts.shape[0] else 0
            anns.append({
                "token": ann_tok, "sample_token": sample_tok, "instance_token": inst_tok,
                "visibility_token": visibility_token(visible),
                "attribute_tokens": [self.token("attribute", a) for a in sorted(attrs)],
                "translation": translation, "size": size, "rotation": rotation, "prev": "", "next": "",
                "num_lidar_pts": n_points, "num_radar_pts": 0,
            })  # fmt: skip
            instances.append({
                "token": inst_tok, "category_token": self.token("category", category), "nbr_annotations": 1,
                "first_annotation_token": ann_tok, "last_annotation_token": ann_tok,
            })  # fmt: skip
        return {"sample_annotation": anns, "instance": instances}

    def finish(self, frames: int, val_fraction: float) -> None:
        """Link the fragments of frames ``0 .. frames - 1`` into the tables and write them.

        ``val_fraction`` is the share of the scenes (the last ones) that ``scene_splits`` puts in val.
        """
        tables: dict[str, list[dict[str, Any]]] = {name: [] for name in _TABLES}
        fragments = [json.loads(self.fragment_path(i).read_text()) for i in range(frames)]
        by_scene: dict[int, list[dict[str, Any]]] = {}
        calibrated: dict[str, dict[str, Any]] = {}
        for f in fragments:
            by_scene.setdefault(f["scene"], []).append(f)
            for rec in f["calibrated_sensor"]:
                calibrated.setdefault(rec["token"], rec)
            tables["ego_pose"] += f["ego_pose"]
            tables["sample_annotation"] += f["sample_annotation"]
            tables["instance"] += f["instance"]
        log_tok = self.token("log")
        for scene, frs in sorted(by_scene.items()):
            frs.sort(key=lambda f: f["index"])
            samples = [f["sample"] for f in frs]
            for a, b in zip(samples, samples[1:]):
                a["next"], b["prev"] = b["token"], a["token"]
            tables["sample"] += samples
            for channel in (LIDAR_CHANNEL, *DEFAULT_CAMERAS):
                chain = [sd for f in frs for sd in f["sample_data"] if sd["_channel"] == channel]
                for a, b in zip(chain, chain[1:]):
                    a["next"], b["prev"] = b["token"], a["token"]
            tables["sample_data"] += [{k: v for k, v in sd.items() if k != "_channel"} for f in frs for sd in f["sample_data"]]
            tables["scene"].append({
                "token": self.token("scene", scene), "log_token": log_tok, "nbr_samples": len(samples),
                "first_sample_token": samples[0]["token"], "last_sample_token": samples[-1]["token"],
                "name": self.scene_name(scene), "description": "Synthetic street scene, day (ragno simulator)",
            })  # fmt: skip
        tables["calibrated_sensor"] = list(calibrated.values())
        tables["sensor"] = [
            {"token": self.token("sensor", ch), "channel": ch, "modality": "lidar" if ch == LIDAR_CHANNEL else "camera"}
            for ch in (LIDAR_CHANNEL, *DEFAULT_CAMERAS)
        ]
        tables["category"] = [
            {"token": self.token("category", name), "name": name, "description": desc} for name, desc in CATEGORIES.values()
        ]
        tables["attribute"] = [{"token": self.token("attribute", a), "name": a, "description": a} for a in ATTRIBUTES]
        tables["visibility"] = [{"token": t, "level": level, "description": f"visibility of whole object {level}"}
                                for t, level, _ in VISIBILITY]  # fmt: skip
        tables["log"] = [{"token": log_tok, "logfile": self.prefix, "vehicle": "ragno-sim", "date_captured": "2020-09-13",
                          "location": "synthetic-city"}]  # fmt: skip
        self._write_tables(tables)
        train, val = self.scene_splits(frames, val_fraction)
        write_text_if_changed(self.root / SPLITS, json.dumps({"train": train, "val": val}, indent=1) + "\n")

    def scene_name(self, scene: int) -> str:
        return f"scene-{scene:04d}"

    def scene_splits(self, frames: int, val_fraction: float) -> tuple[list[str], list[str]]:
        """Scene names of the (train, val) splits: the last ``round(scenes * val_fraction)`` scenes are val."""
        scenes = -(-frames // self.frames_per_scene)
        train, val = split_frames(scenes, val_fraction)
        return [self.scene_name(s) for s in train], [self.scene_name(s) for s in val]

    def _write_tables(self, tables: dict[str, list[dict[str, Any]]]) -> None:
        """All tables into ``<version>.<pid>.ragno-tmp/``, which then replaces ``<version>/`` (two renames);
        nothing is written when the folder already holds these tables."""
        final = self.root / self.version
        texts = {name: json.dumps(records, indent=0) for name, records in tables.items()}
        if all((final / f"{name}.json").is_file() and (final / f"{name}.json").read_text() == text for name, text in texts.items()):
            return
        tmp = self.root / f"{self.version}.{os.getpid()}{TMP_SUFFIX}"
        tmp.mkdir(parents=True, exist_ok=True)
        for name, text in texts.items():
            (tmp / f"{name}.json").write_text(text)
        old = self.root / f"{self.version}.old{TMP_SUFFIX}"
        if final.exists():
            os.replace(final, old)
        os.replace(tmp, final)
        if old.exists():
            shutil.rmtree(old)
