"""Reading raw files with errors that name the file and what is wrong; writing text atomically."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from ragno.errors import DataError

cv2.setNumThreads(1)


def read_point_file(path: str | Path, num_fields: int) -> tuple[Tensor, int]:
    """Read a float32 point file (KITTI ``.bin``: 4 fields; nuScenes ``.pcd.bin``: 5 fields).

    Args:
        path: the file.
        num_fields: float32 values per point.

    Returns:
        points (Tensor[P, num_fields], float32) with every NaN/inf row removed, in file order;
        the number of rows removed.

    Raises:
        DataError: missing file, or a size that is not a whole number of points.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: point file not found")
    size = path.stat().st_size
    rec = 4 * num_fields
    if size % rec:
        raise DataError(
            f"{path}: size {size} bytes is not a multiple of {rec} ({num_fields} float32 per point): truncated or corrupt"
        )
    data = np.fromfile(path, dtype=np.float32).reshape(-1, num_fields)
    finite = np.isfinite(data).all(axis=1)
    n_bad = int((~finite).sum())
    if n_bad:
        data = data[finite]
    return torch.from_numpy(np.ascontiguousarray(data)), n_bad


def read_image(path: str | Path) -> Tensor:
    """Read an image file as RGB, Tensor[H, W, 3] uint8.

    Raises:
        DataError: missing or undecodable file.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise DataError(f"{path}: cannot decode image (corrupt or not an image)")
    return torch.from_numpy(np.ascontiguousarray(img[:, :, ::-1]))


def read_text(path: str | Path, what: str) -> str:
    """Read a text file; ``what`` says what it is for the error message."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {what} file not found")
    try:
        return path.read_text()
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: {what} file is not text ({e})") from None


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` under a temporary name in the same folder (created), then rename it into place,
    so that a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def file_stem(frame_id: str) -> str:
    """A file name for a frame id (nuScenes ids ``<token>/<CAM>`` hold a slash)."""
    return frame_id.replace("/", "_")
