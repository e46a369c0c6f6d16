"""Shared fixtures: where the real sample data is (``$RAGNO_REAL_DATA``), skipped when unset."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def real_data_root() -> Path | None:
    root = os.environ.get("RAGNO_REAL_DATA")
    return Path(root) if root else None


@pytest.fixture(scope="session")
def real_data() -> Path:
    root = real_data_root()
    if root is None:
        pytest.skip("RAGNO_REAL_DATA is not set")
    if not root.is_dir():
        pytest.fail(f"RAGNO_REAL_DATA={root} is not a folder")
    return root


@pytest.fixture(scope="session")
def kitti_root(real_data: Path) -> Path:
    root = real_data / "kitti"
    if not root.is_dir():
        pytest.skip(f"no KITTI data under {real_data}")
    return root


@pytest.fixture(scope="session")
def nuscenes_root(real_data: Path) -> Path:
    root = real_data / "nuscenes"
    if not root.is_dir():
        pytest.skip(f"no nuScenes data under {real_data}")
    return root
