"""Unit quaternions and rigid transforms (float64), as nuScenes stores its poses.

A nuScenes pose is a rotation quaternion ``(w, x, y, z)`` (Hamilton convention, active rotation)
and a translation; ``rigid_transform`` turns it into the 4x4 matrix that maps homogeneous points
of the child frame (sensor, ego, box) into the parent frame (ego, global, global).
"""

from __future__ import annotations

import torch
from torch import Tensor


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices of quaternions.

    Args:
        q (Tensor[..., 4]): ``(w, x, y, z)``; normalised here (nuScenes stores them to ~1e-16).

    Returns:
        Tensor[..., 3, 3], float64: ``R`` with ``R @ v`` equal to ``q * v * q^-1``.

    Raises:
        ValueError: a quaternion of (near) zero norm, or a last dimension other than 4.
    """
    if q.shape[-1] != 4:
        raise ValueError(f"quaternions must have 4 components (w, x, y, z), got shape {tuple(q.shape)}")
    q = q.to(torch.float64)
    norm = q.norm(dim=-1, keepdim=True)
    if bool((norm < 1e-12).any()):
        raise ValueError("quaternion of zero norm has no rotation")
    w, x, y, z = (q / norm).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def rigid_transform(rotation: Tensor, translation: Tensor) -> Tensor:
    """4x4 homogeneous transform ``[R t; 0 1]``, float64.

    Args:
        rotation (Tensor[4] quaternion w, x, y, z, or Tensor[3, 3] matrix).
        translation (Tensor[3]): metres.
    """
    R = quaternion_to_matrix(rotation) if rotation.shape == (4,) else rotation.to(torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R
    T[:3, 3] = translation.to(torch.float64)
    return T


def invert_rigid(T: Tensor) -> Tensor:
    """Inverse of a rigid transform ``[R t; 0 1]`` (Tensor[4, 4]): ``[R^T, -R^T t; 0 1]``."""
    R, t = T[:3, :3], T[:3, 3]
    out = torch.eye(4, dtype=T.dtype)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply a 4x4 transform to points, Tensor[N, 3] -> Tensor[N, 3] in float64."""
    p = points.to(torch.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def yaw_of(R: Tensor) -> Tensor:
    """Heading around z of rotation matrices (Tensor[..., 3, 3]): angle of the rotated x axis
    projected on the xy plane, from x towards y, in (-pi, pi] (rad)."""
    return torch.atan2(R[..., 1, 0], R[..., 0, 0])
