"""Small geometric helpers shared by readers, augmentation, targets and pictures."""

from __future__ import annotations

import torch
from torch import Tensor


def project(points: Tensor, lidar_to_image: Tensor) -> tuple[Tensor, Tensor]:
    """Project LiDAR points into the image.

    Args:
        points (Tensor[N, >=3]): x, y, z in the LiDAR frame (m).
        lidar_to_image (Tensor[3, 4]): homogeneous projection.

    Returns:
        uv (Tensor[N, 2]): pixel coordinates (meaningless where depth <= 0).
        depth (Tensor[N]): the homogeneous scale (camera depth for a pinhole camera).
    """
    P = lidar_to_image.to(torch.float64)
    xyz = points[:, :3].to(torch.float64)
    h = xyz @ P[:, :3].T + P[:, 3]
    depth = h[:, 2]
    uv = h[:, :2] / depth.clamp(min=1e-9).unsqueeze(1)
    return uv.to(torch.float32), depth.to(torch.float32)


def in_image(uv: Tensor, depth: Tensor, hw: tuple[int, int], min_depth: float = 0.1) -> Tensor:
    """Bool Tensor[N]: in front of the camera and inside the image ``[0, W) x [0, H)``."""
    h, w = hw
    return (depth > min_depth) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)


def rotation_z(yaw: Tensor) -> Tensor:
    """Rotation matrices about z, Tensor[N, 3, 3], for angles ``yaw`` (Tensor[N], rad)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    o, z = torch.ones_like(c), torch.zeros_like(c)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(-1, 3, 3)


def box_corners(center: Tensor, size: Tensor, yaw: Tensor) -> Tensor:
    """Corners of 3D boxes, Tensor[N, 8, 3].

    Args:
        center (Tensor[N, 3]): geometric centre. size (Tensor[N, 3]): length, width, height.
        yaw (Tensor[N]): heading around z.

    Corner order: bottom face (z - h/2) then top face, each counter-clockwise from (+l/2, +w/2).
    """
    signs = torch.tensor(
        [[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]],
        dtype=center.dtype,
        device=center.device,
    )
    local = signs.unsqueeze(0) * (size.unsqueeze(1) / 2)
    return local @ rotation_z(yaw).transpose(1, 2) + center.unsqueeze(1)


def points_in_boxes(points: Tensor, center: Tensor, size: Tensor, yaw: Tensor) -> Tensor:
    """Bool Tensor[N, P]: point p lies inside box n (boundary included).

    Args:
        points (Tensor[P, >=3]); center, size (Tensor[N, 3]); yaw (Tensor[N]).
    """
    d = points[None, :, :3] - center[:, None, :]
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    half = size[:, None, :] / 2
    return (lx.abs() <= half[..., 0]) & (ly.abs() <= half[..., 1]) & (d[..., 2].abs() <= half[..., 2])
