"""The ``ragno`` console script."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from ragno.cli import main


def ragno(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ragno.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def test_help_lists_the_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "data inspect" in out and "bench preprocess" in out


def test_unknown_command_fails_with_usage(capsys):
    assert main(["frobnicate"]) == 2
    assert "unknown command" in capsys.readouterr().err


def test_inspect_help_lists_groups():
    r = ragno("data", "inspect", "--help")
    assert r.returncode == 0, r.stderr
    assert "data: kitti, nuscenes" in r.stdout and "trim: layers, none, uniform" in r.stdout
    assert "ragno inspect" in r.stdout


def test_inspect_without_root_names_the_option(tmp_path):
    r = ragno("data", "inspect", "data=kitti", cwd=tmp_path)
    assert r.returncode == 2
    assert "required option(s) not set: data.root" in r.stderr and "Traceback" not in r.stderr


def test_inspect_on_a_missing_folder_is_a_clear_error(tmp_path):
    r = ragno("data", "inspect", "data=kitti", f"data.root={tmp_path / 'nope'}", cwd=tmp_path)
    assert r.returncode == 2
    assert "nope" in r.stderr and "Traceback" not in r.stderr


def test_inspect_index_out_of_range_names_the_option(kitti_root, tmp_path):
    r = ragno("data", "inspect", "data=kitti", f"data.root={kitti_root}", "index=99", cwd=tmp_path)
    assert r.returncode == 2
    assert "index=99 is out of range" in r.stderr and "Traceback" not in r.stderr


def _kitti_frames(root: Path, split: str) -> list[str]:
    return [l.strip() for l in (root / "ImageSets" / f"{split}.txt").read_text().splitlines() if l.strip()]


@pytest.mark.parametrize("split", ["train", "val"])
def test_inspect_real_kitti_prints_every_frame_and_writes_pictures(kitti_root, tmp_path, split):
    out = tmp_path / "pics"
    r = ragno("data", "inspect", "data=kitti", f"data.root={kitti_root}", f"split={split}", f"out={out}", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    frames = _kitti_frames(kitti_root, split)
    for f in frames:
        row = next(l for l in r.stdout.splitlines() if f in l)
        assert " 64/64 " in row, row  # layers found on a full scan / the sensor's
        img = cv2.imread(str(out / f"{f}.png"))
        assert img is not None and img.shape[0] > 400 and img.shape[2] == 3
    assert not list(tmp_path.glob("*.log")) and not (tmp_path / "outputs").exists()


def test_inspect_real_nuscenes(nuscenes_root, tmp_path):
    r = ragno("data", "inspect", "data=nuscenes", f"data.root={nuscenes_root}", "index=[0,5]", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rows = [l for l in r.stdout.splitlines() if "/CAM_" in l]
    assert len(rows) == 2
    for row in rows:  # a camera sees only some of the 32 layers
        found = int(re.search(r" (\d+)/32 ", row).group(1))
        assert 10 <= found <= 32, row
