"""The simulator's records: its config (``SimConfig``), objects, cameras, labels and frames.

Types only, shared by the stages (``scene``, ``lidar``, ``camera``, ``labels``), the orchestrator
(``frame.simulate_frame``) and the dataset writers; it imports none of them. Everything is NumPy in
the LiDAR / ego frame with the LiDAR at the origin: x forward, y left, z up, metres.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from ragno.data.synthetic.sensors import PRESETS, SensorPreset
from ragno.errors import ConfigError

LABELLED_KINDS: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
DISTRACTOR_KINDS: tuple[str, ...] = ("Pole", "Tree", "Bin", "Trailer", "Van-like")


@dataclass(frozen=True, eq=False)
class SimObject:
    """One labelled object or distractor of a scene.

    Attributes:
        kind (str): "Car", "Pedestrian", "Cyclist" (labelled; the KITTI type) or a distractor kind
            ("Pole", "Tree", "Bin", "Trailer", "Van-like").
        center (ndarray[3]): geometric centre of the 3D box x, y, z (m), LiDAR frame.
        size (ndarray[3]): length (along the heading), width, height (m).
        yaw (float): heading around z from x towards y (rad).
        labelled (bool): appears in the labels (True for Car / Pedestrian / Cyclist).
        instance (int): unique id in the frame, the value in ``point_instance`` / ``instance_map``.
    """

    kind: str
    center: np.ndarray
    size: np.ndarray
    yaw: float
    labelled: bool
    instance: int


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A pinhole camera rigidly mounted on the ego.

    Attributes:
        name (str): "image_2" (KITTI) or "CAM_FRONT", "CAM_FRONT_LEFT", ... (nuScenes).
        K (ndarray[3, 3]): intrinsics (pixels), zero skew.
        width, height (int): image size (pixels).
        lidar_to_cam (ndarray[4, 4]): rigid transform LiDAR frame -> camera frame (x right, y down, z forward).
    """

    name: str
    K: np.ndarray
    width: int
    height: int
    lidar_to_cam: np.ndarray

    @property
    def lidar_to_image(self) -> np.ndarray:
        """The 3x4 matrix ``K [R | t]`` mapping homogeneous LiDAR points to homogeneous pixels."""
        return self.K @ self.lidar_to_cam[:3, :]

    @property
    def cam_to_lidar(self) -> np.ndarray:
        """Inverse of ``lidar_to_cam`` (4x4)."""
        return np.linalg.inv(self.lidar_to_cam)


@dataclass(frozen=True, eq=False)
class CameraView:
    """One rendered image with its per-pixel ground truth.

    Attributes:
        image (ndarray[H, W, 3] uint8): RGB.
        camera (CameraModel): the camera that saw it.
        instance_map (ndarray[H, W] int32): instance of the first surface hit by each pixel's ray, -1 for
            ground, buildings and sky.
        depth (ndarray[H, W] float32): camera z (m) of that surface, ``inf`` for sky.
        silhouette_pixels (ndarray[O] int64): per object of the scene, the pixels it would cover if it
            were alone in the scene (its unoccluded silhouette inside the image).
    """

    image: np.ndarray
    camera: CameraModel
    instance_map: np.ndarray
    depth: np.ndarray
    silhouette_pixels: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass(frozen=True, eq=False)
class ObjectLabel:
    """Ground truth of one labelled object as one camera and the LiDAR see it.

    Attributes:
        kind (str): KITTI type ("Car", "Pedestrian", "Cyclist").
        center (ndarray[3]), size (ndarray[3]), yaw (float): the 3D box, LiDAR frame, as in ``SimObject``.
        box2d (ndarray[4]): (u1, v1, u2, v2) pixels, extent of the object's visible pixels, clipped to the
            image (falls back to the clipped projected 3D box when no pixel is visible).
        truncation (float): fraction of the projected 3D box area outside the image, [0, 1].
        occlusion (int): KITTI level: 0 fully visible, 1 partly, 2 largely occluded, 3 unknown.
        num_lidar_points (int): LiDAR returns on the object (may be 0; KITTI keeps such objects).
        visible_in_image (bool): at least one pixel of the object is visible in this camera.
        attributes (tuple[str, ...]): nuScenes attributes, e.g. ("cycle.with_rider",).
        instance (int): the object's instance id.
        visible_fraction (float): visible pixels / pixels of the object rendered alone, inside the image.
    """

    kind: str
    center: np.ndarray
    size: np.ndarray
    yaw: float
    box2d: np.ndarray
    truncation: float
    occlusion: int
    num_lidar_points: int
    visible_in_image: bool
    attributes: tuple[str, ...]
    instance: int = -1
    visible_fraction: float = 1.0


@dataclass(frozen=True, eq=False)
class SimFrame:
    """One simulated frame: a LiDAR scan, the camera images and the labels.

    Attributes:
        seed (int), index (int): the frame is ``simulate_frame(config with this seed, index)``.
        points (ndarray[P, 4] float32): x, y, z (m), intensity in [0, 1], LiDAR frame, in the sensor's
            row-by-row order (row 0 = top laser, each row counter-clockwise from azimuth 0, full 360 deg).
        ring (ndarray[P] int64): laser row of each point, 0 = top.
        point_instance (ndarray[P] int32): instance hit by each point, -1 for ground / buildings.
        sensor (SensorPreset): the LiDAR.
        objects (tuple[SimObject, ...]): every object of the scene (labelled and distractors).
        views (tuple[CameraView, ...]): one (KITTI) or six (nuScenes-like) cameras.
        labels (tuple[tuple[ObjectLabel, ...], ...]): per view, the labelled objects that reach into its
            image (unoccluded silhouette inside it); ``visible_in_image`` is False for those hidden
            entirely behind others (KITTI writers skip them).
        point_material (ndarray[P] int8): material of the surface hit (``materials.MATERIALS``).
        object_points (ndarray[O] int64): LiDAR returns on each of ``objects`` (nuScenes ``num_lidar_pts``).
    """

    seed: int
    index: int
    points: np.ndarray
    ring: np.ndarray
    point_instance: np.ndarray
    sensor: SensorPreset
    objects: tuple[SimObject, ...]
    views: tuple[CameraView, ...]
    labels: tuple[tuple[ObjectLabel, ...], ...]
    point_material: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    object_points: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass(frozen=True)
class SimConfig:
    """Everything that decides the simulated frames (hashed by ``fingerprint``).

    Attributes:
        seed (int): base seed; frame ``index`` uses the generator seeded by ``(seed, index)``.
        sensor (str): LiDAR preset "hdl64", "hdl32" or "vlp16".
        cameras (str): "kitti" (one front camera, ``image_width`` x ``image_height``) or "nuscenes"
            (six cameras around the ego, ``surround_width`` x ``surround_height``).
        image_width, image_height (int): KITTI camera image size; the intrinsics scale with the width.
        surround_width, surround_height (int): size of each nuScenes-like camera image.
        num_labelled (tuple[int, int]): inclusive range of the number of labelled objects per frame.
        num_distractors (tuple[int, int]): inclusive range of the number of distractors per frame.
        class_weights (tuple[float, float, float]): relative frequency of Car, Pedestrian, Cyclist.
        min_distance, max_distance (float): horizontal distance range of object centres (m).
        front_fraction (float | None): fraction of objects placed in the KITTI camera's field of view
            (the rest anywhere around the ego); None: 0.7 with the KITTI camera, 0.25 with the six
            cameras (``front_share``).
        elevations_deg (tuple[float, ...] | None): replaces the preset's elevation table (laser heights 0).
        azimuth_res_deg, range_noise, dropout (float | None): replace the preset's values.
        max_slope (float): largest ground slope (rise / run) along x and y.
        roughness (float): amplitude of the ground's height undulation (m).
        object_sizes (str): size statistics of the labelled classes, "kitti" or "nuscenes" (``objects``).
        object_return (tuple[float, float] | None): ray drop on objects, ``(dark_fraction, falloff_m)``: each
            object gets a return factor q (a share ``dark_fraction`` of dark objects: q ~ U(0, 0.15), the
            rest U(0.5, 1)), and a ray hitting it at range r returns with probability ``q exp(-r / falloff_m)``
            (dark paint, glass, grazing angles and weak far echoes; ``lidar.scan``). None: every ray returns
            but for ``dropout``.
        intensity_scale (float): factor on every return's intensity (real nuScenes reads ~0.25x the
            simulator's reflectivity model, docs/results/sim2real.md).
        image_brightness, image_saturation (float): the rendered images' gain and colour saturation (1: as
            shaded; saturation 0: grey).
        open_fraction (float): the chance that a building block beside or across the street is left out
            (open ground: car parks, plazas, side streets; real nuScenes scenes are far more open than street
            canyons, docs/results/sim2real.md). 0: closed canyons, the scenes of every version before it.
    """

    seed: int = 0
    sensor: str = "hdl64"
    cameras: str = "kitti"
    image_width: int = 1242
    image_height: int = 375
    surround_width: int = 1600
    surround_height: int = 900
    num_labelled: tuple[int, int] = (6, 16)
    num_distractors: tuple[int, int] = (4, 10)
    class_weights: tuple[float, float, float] = (0.6, 0.25, 0.15)
    min_distance: float = 3.0
    max_distance: float = 50.0
    front_fraction: float | None = None
    elevations_deg: tuple[float, ...] | None = None
    azimuth_res_deg: float | None = None
    range_noise: float | None = None
    dropout: float | None = None
    max_slope: float = 0.03
    roughness: float = 0.04
    object_sizes: str = "kitti"
    object_return: tuple[float, float] | None = None
    intensity_scale: float = 1.0
    image_brightness: float = 1.0
    image_saturation: float = 1.0
    open_fraction: float = 0.0

    def __post_init__(self) -> None:
        where = "synthetic data config"
        if self.sensor not in PRESETS:
            raise ConfigError(f"{where}: sensor={self.sensor!r} is not one of {sorted(PRESETS)}")
        if self.cameras not in ("kitti", "nuscenes"):
            raise ConfigError(f"{where}: cameras={self.cameras!r} must be 'kitti' or 'nuscenes'")
        for name in ("image_width", "image_height", "surround_width", "surround_height"):
            if int(getattr(self, name)) < 8:
                raise ConfigError(f"{where}: {name}={getattr(self, name)} must be >= 8 pixels")
        for name in ("num_labelled", "num_distractors"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ConfigError(f"{where}: {name}={getattr(self, name)} must be (min, max) with 0 <= min <= max")
        if len(self.class_weights) != 3 or min(self.class_weights) < 0 or sum(self.class_weights) <= 0:
            raise ConfigError(f"{where}: class_weights={self.class_weights} must be 3 non-negative weights, not all 0")
        if not 0 < self.min_distance < self.max_distance:
            raise ConfigError(f"{where}: need 0 < min_distance < max_distance, got {self.min_distance}, {self.max_distance}")
        if self.front_fraction is not None and not 0 <= self.front_fraction <= 1:
            raise ConfigError(f"{where}: front_fraction={self.front_fraction} must be in [0, 1]")
        if self.elevations_deg is not None and (len(self.elevations_deg) < 2 or np.any(np.diff(self.elevations_deg) >= 0)):
            raise ConfigError(f"{where}: elevations_deg must hold >= 2 strictly decreasing angles (top laser first)")
        if self.object_sizes not in ("kitti", "nuscenes"):
            raise ConfigError(f"{where}: object_sizes={self.object_sizes!r} must be 'kitti' or 'nuscenes'")
        if self.object_return is not None and (
            len(self.object_return) != 2 or not 0 <= self.object_return[0] <= 1 or not self.object_return[1] > 0
        ):
            raise ConfigError(f"{where}: object_return={self.object_return} must be [dark_fraction in [0, 1], falloff_m > 0] or null")
        if not 0 <= float(self.open_fraction) <= 1:
            raise ConfigError(f"{where}: open_fraction={self.open_fraction} must be a chance in [0, 1]")
        for name in ("intensity_scale", "image_brightness", "image_saturation"):
            if not 0 <= float(getattr(self, name)) <= 10:
                raise ConfigError(f"{where}: {name}={getattr(self, name)} must be a factor in [0, 10]")

    @property
    def front_share(self) -> float:
        """``front_fraction``, or its default for the camera setup."""
        if self.front_fraction is not None:
            return float(self.front_fraction)
        return 0.7 if self.cameras == "kitti" else 0.25

    def fingerprint(self) -> str:
        """Stable 16-hex-digit hash of every field (and the generator version), for cache directories."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if not (f.name in HASHED_UNLESS_DEFAULT and getattr(self, f.name) == f.default)}
        fields["_generator"] = GENERATOR_VERSION
        text = json.dumps(fields, sort_keys=True, default=list)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


#: Bumped whenever the simulator's output for a given config changes (invalidates caches).
#: Fields added after GENERATOR_VERSION 2 whose default draws and makes exactly what the version made
#: before them: left out of the fingerprint at their default, so existing caches stay valid.
HASHED_UNLESS_DEFAULT = frozenset({"open_fraction"})
GENERATOR_VERSION = 2  # 2: the HDL-32E's elevations as measured on nuScenes (sensors.PRESETS)
