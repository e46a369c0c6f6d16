"""Shared fixtures: where the real sample data is (``$RAGNO_REAL_DATA``), skipped when unset."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def real_data_root() -> Path | None:
    root = os.environ.get("RAGNO_REAL_DATA")
    return Path(root).resolve() if root else None  # absolute: tests run commands in other folders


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


# Small synthetic frames (a 310 x 94 KITTI camera, coarser azimuth step), shared by the tests that
# train a tiny model and then evaluate or predict with its checkpoint.
TINY_SIM = ["sim.image_width=310", "sim.image_height=94", "sim.azimuth_res_deg=0.5"]


def tiny_data_overrides(root: Path, frames: int = 6) -> list[str]:
    """``data=synthetic`` overrides of a seconds-long dataset (half train, half val) cached in ``root``."""
    return [
        "data=synthetic", f"data.root={root}", f"data.frames={frames}", "data.val_fraction=0.5", "data.workers=1",
        *(f"data.{o}" for o in TINY_SIM), "data.loader.num_workers=0",
    ]


@pytest.fixture(scope="session")
def tiny_synthetic_root(tmp_path_factory) -> Path:
    """Cache folder of the tiny synthetic dataset (generated on first use by whoever reads it)."""
    return tmp_path_factory.mktemp("tiny_synthetic")


def train_tiny(data_root: Path, run: Path, *overrides: str) -> Path:
    """Train a width-8 model for one short epoch with ``ragno train``; returns its last checkpoint."""
    from ragno.cli import main

    rc = main([
        "train", *tiny_data_overrides(data_root), "net.width=8", "trainer.max_epochs=1",
        "trainer.enable_model_summary=false", "trainer.enable_progress_bar=false",
        f"hydra.run.dir={run}", *overrides,
    ])
    assert rc == 0
    ckpt = run / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    return ckpt


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_synthetic_root: Path, tmp_path_factory) -> Path:
    """A Cam_few checkpoint trained for one epoch on the tiny synthetic dataset."""
    return train_tiny(tiny_synthetic_root, tmp_path_factory.mktemp("tiny_run") / "cam_few", "model=cam_few")
