"""Simulated frames written in the KITTI 3D object detection layout, read back by ``KittiReader``.

Per frame ``%06d``: ``training/velodyne/*.bin`` (float32 x, y, z, intensity in the simulator's
row-by-row order), ``training/image_2/*.png``, ``training/calib/*.txt`` and, last (the frame's
marker), ``training/label_2/*.txt``; ``ImageSets/{train,val,trainval}.txt`` when a run ends.

Calibration as KITTI's: the rectified frame is that of the grey camera 0; the simulated camera is
the left colour camera 2, 6 cm to its left (``P2 = K [I | (0.06, 0, 0)]``), so that
``P2 @ R0_rect @ Tr_velo_to_cam`` equals the simulated camera's ``K [R | t]`` and labels use KITTI's
reference point. ``R0_rect`` is the identity (the simulated images are rectified by construction);
P0, P1, P3 are the other cameras of KITTI's rig (same K, 0 / 0.54 / 0.48 m to the right of camera 0).

Labels: each labelled object the simulator reports for the camera (``SimFrame.labels[0]``: objects
whose silhouette reaches into the image) becomes one line, as KITTI labels what its camera sees:
objects with no LiDAR point keep their line, hidden ones get occlusion level 3 ("unknown"),
truncation is the share of the projected box outside the image; objects outside the image are
not written. Distractors (poles, trees, bins,
trailers, van-like shapes) get no line at all, not even Misc/DontCare: a detection on them is a
false positive, which is what makes them honest distractors.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch

from ragno.data.kitti import KittiCalib, KittiObject, format_label_line, lidar_to_camera_boxes
from ragno.data.synthetic.files import split_frames, write_atomic, write_text_if_changed
from ragno.data.synthetic.records import CameraModel, ObjectLabel, SimConfig, SimFrame

CAMERA = "image_2"
#: x of each KITTI camera centre in the rectified frame of camera 0 (m): P_i = K [I | (-x_i, 0, 0)].
CAMERA_CENTRES: dict[str, float] = {"P0": 0.0, "P1": 0.54, "P2": -0.06, "P3": 0.48}
#: IMU -> LiDAR, KITTI-like (the IMU ~0.8 m behind, 0.3 m left of and 0.8 m below the LiDAR); unused by ragno.
TR_IMU_TO_VELO = ((1.0, 0.0, 0.0, -0.81), (0.0, 1.0, 0.0, 0.32), (0.0, 0.0, 1.0, -0.80))
_CALIB_KEYS = ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo")


def kitti_calib(camera: CameraModel) -> KittiCalib:
    """KITTI calibration of the simulated camera, as the left colour camera 2 (module docstring).

    ``calib.lidar_to_image("image_2")`` equals ``camera.lidar_to_image`` (to float64 rounding).
    """
    K = torch.as_tensor(np.asarray(camera.K, dtype=np.float64))
    proj = {}
    for key, x in CAMERA_CENTRES.items():
        Rt = torch.eye(3, 4, dtype=torch.float64)
        Rt[0, 3] = -x
        proj[key] = K @ Rt
    tr = torch.as_tensor(np.asarray(camera.lidar_to_cam, dtype=np.float64)[:3].copy())
    tr[0, 3] += CAMERA_CENTRES["P2"]  # camera 2 -> camera 0 frame: p0 = p2 + centre of camera 2
    return KittiCalib(
        **proj,
        R0_rect=torch.eye(3, dtype=torch.float64),
        Tr_velo_to_cam=tr,
        Tr_imu_to_velo=torch.tensor(TR_IMU_TO_VELO, dtype=torch.float64),
    )


def calib_text(calib: KittiCalib) -> str:
    """The ``calib/<id>.txt`` text: ``KEY: v1 v2 ...`` in KITTI's key order and ``%.12e`` format."""
    lines = []
    for key in _CALIB_KEYS:
        values = getattr(calib, key).reshape(-1).tolist()
        lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in values))
    return "\n".join(lines) + "\n"


def label_objects(labels: Sequence[ObjectLabel], calib: KittiCalib) -> list[KittiObject]:
    """KITTI label objects of the simulator's labels of one camera (LiDAR boxes -> camera boxes)."""
    if not labels:
        return []
    f64 = dict(dtype=torch.float64)
    location, dims, rotation_y, alpha = lidar_to_camera_boxes(
        torch.tensor(np.array([lab.center for lab in labels]), **f64),
        torch.tensor(np.array([lab.size for lab in labels]), **f64),
        torch.tensor([float(lab.yaw) for lab in labels], **f64),
        calib,
    )
    out = []
    for i, lab in enumerate(labels):
        h, w, l = dims[i].tolist()
        out.append(
            KittiObject(
                type=lab.kind,
                truncated=float(np.clip(lab.truncation, 0.0, 1.0)),
                occluded=int(lab.occlusion),
                alpha=float(alpha[i]),
                bbox=tuple(float(v) for v in lab.box2d),
                h=h,
                w=w,
                l=l,
                location=tuple(location[i].tolist()),
                rotation_y=float(rotation_y[i]),
            )
        )
    return out


def png_bytes(image: np.ndarray) -> bytes:
    """PNG file bytes of an RGB uint8 image (ndarray[H, W, 3])."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
    if not ok:
        raise OSError("could not encode PNG")
    return buf.tobytes()


class KittiWriter:
    """Writes simulated frames into ``root`` in the KITTI layout (module docstring).

    Args:
        root: the dataset folder (gets ``training/`` and ``ImageSets/``).
        config: the simulator config; its cameras must be "kitti" (one camera).
    """

    format = "kitti"

    def __init__(self, root: Path, config: SimConfig) -> None:
        if config.cameras != "kitti":
            raise ValueError(f"KittiWriter needs SimConfig(cameras='kitti'), got {config.cameras!r}")
        self.root = Path(root)

    def options(self) -> dict[str, Any]:
        return {}

    def files(self, index: int) -> dict[str, Path]:
        """Files of frame ``index`` by role, in writing order (the label, the frame's marker, last)."""
        d, name = self.root / "training", f"{index:06d}"
        return {
            "velodyne": d / "velodyne" / f"{name}.bin",
            "image": d / CAMERA / f"{name}.png",
            "calib": d / "calib" / f"{name}.txt",
            "label": d / "label_2" / f"{name}.txt",
        }

    def frame_done(self, index: int) -> bool:
        return all(p.is_file() for p in self.files(index).values())

    def write_frame(self, frame: SimFrame) -> None:
        if len(frame.views) != 1 or frame.views[0].camera.name != CAMERA:
            names = [v.camera.name for v in frame.views]
            raise ValueError(f"a KITTI frame needs exactly one camera named {CAMERA!r}, got {names}")
        view = frame.views[0]
        calib = kitti_calib(view.camera)
        files = self.files(frame.index)
        lines = [format_label_line(o) for o in label_objects(frame.labels[0], calib)]
        write_atomic(files["velodyne"], np.ascontiguousarray(frame.points, dtype="<f4").tobytes())
        write_atomic(files["image"], png_bytes(view.image))
        write_atomic(files["calib"], calib_text(calib).encode())
        write_atomic(files["label"], "".join(line + "\n" for line in lines).encode())

    def finish(self, frames: int, val_fraction: float) -> None:
        """ImageSets ``train`` / ``val`` (the last frames) / ``trainval`` of frames ``0 .. frames - 1``."""
        train, val = split_frames(frames, val_fraction)
        for name, ids in (("train", train), ("val", val), ("trainval", range(frames))):
            write_text_if_changed(self.root / "ImageSets" / f"{name}.txt", "".join(f"{i:06d}\n" for i in ids))
