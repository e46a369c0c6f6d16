"""Pinhole cameras rendered by casting one ray per pixel through the shared ray caster.

``make_cameras`` gives KITTI's front camera (image 1242 x 375, P2-like intrinsics, the camera 0.27 m
ahead of and 0.08 m below the LiDAR, KITTI's ``R0_rect @ Tr_velo_to_cam`` as ``lidar_to_cam``) or six
nuScenes-like cameras around the ego (70 deg field of view, 110 deg for the back one).

``render`` casts one ray per pixel (float32), each primitive only against the
pixels of its projected bounding box (clipped at the near plane), and shades the first hits
(``shading``). The depth buffer is the first hit by construction, so the instance map, the depth
and the image agree with the LiDAR about who hides whom.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from ragno.data.synthetic.records import CameraModel, CameraView, SimConfig
from ragno.data.synthetic.raycast import Hits, RayGrid, cast, rects_from_bounds, surface
from ragno.data.synthetic.scene import Scene
from ragno.data.synthetic.shading import shade

#: KITTI (2011_09_26) calibration: P2 intrinsics (fx, cx, cy), Tr_velo_to_cam and R0_rect.
KITTI_INTRINSICS = (721.5377, 609.5593, 172.854)
KITTI_SIZE = (1242, 375)
KITTI_TR_VELO_TO_CAM = np.array([
    [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
    [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
    [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01],
])
KITTI_R0_RECT = np.array([
    [9.999239e-01, 9.837760e-03, -7.445048e-03],
    [-9.869795e-03, 9.999421e-01, -4.278459e-03],
    [7.402527e-03, 4.351614e-03, 9.999631e-01],
])
#: nuScenes-like rig: name, yaw (deg, from x towards y), horizontal field of view (deg), position in the LiDAR frame (m).
NUSCENES_RIG: tuple[tuple[str, float, float, tuple[float, float, float]], ...] = (
    ("CAM_FRONT", 0.0, 70.0, (0.80, 0.0, -0.30)),
    ("CAM_FRONT_RIGHT", -55.0, 70.0, (0.55, -0.50, -0.30)),
    ("CAM_BACK_RIGHT", -110.0, 70.0, (-0.40, -0.50, -0.30)),
    ("CAM_BACK", 180.0, 110.0, (-1.00, 0.0, -0.30)),
    ("CAM_BACK_LEFT", 110.0, 70.0, (-0.40, 0.50, -0.30)),
    ("CAM_FRONT_LEFT", 55.0, 70.0, (0.55, 0.50, -0.30)),
)
NEAR = 0.05  # m: near plane of the culling bounds
FAR = 400.0  # m: rays that hit nothing nearer see the sky
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


def _orthonormal(r: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def kitti_camera(width: int = 1242, height: int = 375) -> CameraModel:
    """KITTI's rectified left colour camera ``image_2``; the intrinsics scale with the image size."""
    fx, cx, cy = KITTI_INTRINSICS
    sx, sy = width / KITTI_SIZE[0], height / KITTI_SIZE[1]
    k = np.array([[fx * sx, 0.0, cx * sx], [0.0, fx * sy, cy * sy], [0.0, 0.0, 1.0]])
    rt = np.eye(4)
    rt[:3, :3] = _orthonormal(KITTI_R0_RECT @ KITTI_TR_VELO_TO_CAM[:, :3])
    rt[:3, 3] = KITTI_R0_RECT @ KITTI_TR_VELO_TO_CAM[:, 3]
    return CameraModel(name="image_2", K=k, width=width, height=height, lidar_to_cam=rt)


def look_camera(name: str, yaw_deg: float, hfov_deg: float, position: tuple[float, float, float], width: int,
                height: int) -> CameraModel:
    """A level pinhole camera at ``position`` (LiDAR frame) looking along azimuth ``yaw_deg``, square pixels."""
    yaw = math.radians(yaw_deg)
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    rot = np.stack([right, down, forward])
    rt = np.eye(4)
    rt[:3, :3] = rot
    rt[:3, 3] = -rot @ np.asarray(position, dtype=np.float64)
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    k = np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    return CameraModel(name=name, K=k, width=width, height=height, lidar_to_cam=rt)


def make_cameras(config: SimConfig) -> tuple[CameraModel, ...]:
    """The cameras of ``config.cameras``: ("image_2",) for "kitti", the six CAM_* for "nuscenes"."""
    if config.cameras == "kitti":
        return (kitti_camera(config.image_width, config.image_height),)
    return tuple(look_camera(n, y, f, p, config.surround_width, config.surround_height) for n, y, f, p in NUSCENES_RIG)


def projected_bounds(corners: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Pixel rectangle (u1, v1, u2, v2) enclosing the projection of convex boxes, ndarray[Q, 4].

    The box (8 corners, ordered as ``Primitives.corners``) is clipped at the near plane first, so a box
    reaching behind the camera gets the (huge but finite) bounds of its visible part; NaN rows for
    boxes entirely behind it. Not clipped to the image.

    Args:
        corners (ndarray[Q, 8, 3]): LiDAR frame (m).
    """
    rt = camera.lidar_to_cam
    pc = corners @ rt[:3, :3].T + rt[:3, 3]
    front = pc[..., 2] >= NEAR
    a, b = pc[:, _EDGES[:, 0]], pc[:, _EDGES[:, 1]]
    fa, fb = front[:, _EDGES[:, 0]], front[:, _EDGES[:, 1]]
    cross = fa != fb
    s = np.where(cross, (NEAR - a[..., 2]) / np.where(cross, b[..., 2] - a[..., 2], 1.0), 0.0)
    cut = a + s[..., None] * (b - a)
    pts = np.concatenate([pc, cut], axis=1)
    ok = np.concatenate([front, cross], axis=1)
    z = np.where(ok, np.maximum(pts[..., 2], NEAR), 1.0)
    k = camera.K
    u = k[0, 0] * pts[..., 0] / z + k[0, 2]
    v = k[1, 1] * pts[..., 1] / z + k[1, 2]
    out = np.stack([
        np.where(ok, u, np.inf).min(1), np.where(ok, v, np.inf).min(1),
        np.where(ok, u, -np.inf).max(1), np.where(ok, v, -np.inf).max(1),
    ], axis=1)
    out[~ok.any(axis=1)] = np.nan
    return out


def pixel_rays(camera: CameraModel) -> tuple[RayGrid, np.ndarray]:
    """The rays through the pixel centres as an H x W float32 ``RayGrid`` (LiDAR frame), and the camera z
    component of each unit direction ndarray[H, W] (depth = distance * z). Cached per camera geometry: do
    not modify the arrays."""
    key = (camera.width, camera.height, camera.K.tobytes(), camera.lidar_to_cam.tobytes())
    return _pixel_rays(key)


@functools.lru_cache(maxsize=8)
def _pixel_rays(key: tuple[int, int, bytes, bytes]) -> tuple[RayGrid, np.ndarray]:
    width, height = key[0], key[1]
    k = np.frombuffer(key[2]).reshape(3, 3)
    lidar_to_cam = np.frombuffer(key[3]).reshape(4, 4)
    camera = CameraModel(name="", K=k, width=width, height=height, lidar_to_cam=lidar_to_cam)
    u = (np.arange(camera.width) + 0.5 - k[0, 2]) / k[0, 0]
    v = (np.arange(camera.height) + 0.5 - k[1, 2]) / k[1, 1]
    d = np.stack(np.broadcast_arrays(u[None, :], v[:, None], 1.0), axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    rot = camera.lidar_to_cam[:3, :3]
    origin = -rot.T @ camera.lidar_to_cam[:3, 3]
    d_lidar = np.ascontiguousarray(np.moveaxis(d @ rot, -1, 0), dtype=np.float32)
    grid = RayGrid(origin=np.tile(origin, (camera.height, 1)), d=d_lidar)
    dz = d[..., 2].astype(np.float32)
    for a in (grid.origin, grid.d, dz):
        a.flags.writeable = False
    return grid, dz


def camera_rects(scene: Scene, camera: CameraModel) -> np.ndarray:
    """Per primitive, the pixel rectangle (with a 1-pixel margin) of its projected bounding box, as
    ``rects_from_bounds`` rows."""
    rect = projected_bounds(scene.prims.corners(), camera)
    seen = np.isfinite(rect[:, 0])
    rect = np.where(seen[:, None], rect, 0.0)
    c_lo = np.where(seen, np.ceil(rect[:, 0] - 0.5) - 1, 1).astype(np.int64)
    c_hi = np.where(seen, np.floor(rect[:, 2] - 0.5) + 1, 0).astype(np.int64)
    r_lo = np.where(seen, np.ceil(rect[:, 1] - 0.5) - 1, 1).astype(np.int64)
    r_hi = np.where(seen, np.floor(rect[:, 3] - 0.5) + 1, 0).astype(np.int64)
    return rects_from_bounds(r_lo, r_hi, c_lo, c_hi, (camera.height, camera.width), wrap=False)


def cast_camera(scene: Scene, camera: CameraModel, silhouettes: bool = True) -> tuple[Hits, RayGrid, np.ndarray]:
    """First hit of every pixel's ray (float32): flat row-major ``Hits`` (with each instance's unoccluded pixel
    count when ``silhouettes``), the rays and their camera z components (as ``pixel_rays``)."""
    grid, dz = pixel_rays(camera)
    hits = cast(grid, scene.prims, scene.ground, camera_rects(scene, camera), FAR, silhouettes)
    return hits, grid, dz


def render(scene: Scene, camera: CameraModel, rng: np.random.Generator) -> CameraView:
    """Render ``camera``'s view of ``scene``: RGB image, instance map, depth and unoccluded silhouette sizes."""
    hits, grid, dz = cast_camera(scene, camera)
    w, h = camera.width, camera.height
    rgb = shade(scene, hits, surface(grid, hits, scene.prims, scene.ground), grid.d.reshape(3, -1))
    rgb += (rng.random(rgb.shape, dtype=np.float32) - np.float32(0.5)) * np.float32(0.012 * math.sqrt(12.0))
    image = (np.clip(rgb, 0.0, 1.0) * np.float32(255.0) + np.float32(0.5)).astype(np.uint8)
    image = np.ascontiguousarray(image.reshape(3, h, w).transpose(1, 2, 0))
    depth = (hits.t.reshape(h, w) * dz).astype(np.float32)
    sil = np.zeros(len(scene.objects), dtype=np.int64)
    for k, v in hits.silhouettes.items():
        sil[k] = v
    return CameraView(image=image, camera=camera, instance_map=hits.instance.reshape(h, w).astype(np.int32),
                      depth=depth, silhouette_pixels=sil)
