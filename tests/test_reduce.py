"""``ragno data reduce``: the reduced copies hold exactly the points that ``ragno eval eval.layers=[L]``
keeps, in the source's order and format; links or copies of the rest; a manifest; a rerun redoes nothing;
``ragno eval`` of a copy scores as ``eval.layers`` on the source; bad options stop with their name."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_data_overrides

from ragno.cli import main
from ragno.data.kitti import KittiReader
from ragno.data.trim import keep_even_layers
from ragno.errors import ConfigError
from ragno.tasks.data_reduce import layer_counts, reduce_points


def _kitti_root(tiny_synthetic_root: Path) -> Path:
    """The tiny synthetic dataset's KITTI folder (made on first use by a data inspect)."""
    assert main(["data", "inspect", *tiny_data_overrides(tiny_synthetic_root), "split=val", "index=0"]) == 0
    return next(p.parent for p in tiny_synthetic_root.glob("*/ImageSets"))


def _check_copies(source: Path, split: str, out: Path, counts: list[int]) -> None:
    reader = KittiReader(source, split=split)
    for count in counts:
        root = out / f"layers_{count}"
        manifest = json.loads((root / "ragno_reduce.json").read_text())
        assert set(manifest["frames"]) == set(reader.frame_ids) and manifest["options"]["layers"] == count
        copy = KittiReader(root, split=split)
        kept = keep_even_layers(reader.num_layers, count)
        for i, fid in enumerate(reader.frame_ids):
            sample = reader[i]
            want = sample.points[torch.isin(sample.layer, kept)]  # what eval.layers=[count] keeps, in file order
            got = np.fromfile(root / "training" / "velodyne" / f"{fid}.bin", dtype=np.float32).reshape(-1, 4)
            assert np.array_equal(got, want.numpy()), (count, fid)
            entry = manifest["frames"][fid]
            assert entry["points_kept"] == got.shape[0] and entry["points_read"] == sample.points.shape[0] + entry["nonfinite"]
            assert entry["kept_layers"] == kept.tolist()
            assert torch.equal(copy[i].points, want)  # the copy reads back as a KITTI folder
            assert torch.equal(copy[i].boxes.center, sample.boxes.center)  # labels and calibration linked
        for name in ("calib", "label_2", "image_2"):
            assert (root / "training" / name).is_symlink()
        assert (root / "ImageSets").is_symlink()


def test_reduced_copies_of_synthetic_frames_keep_evals_points(tiny_synthetic_root: Path, tmp_path: Path) -> None:
    source = _kitti_root(tiny_synthetic_root)
    out = tmp_path / "reduced"
    assert main(["data", "reduce", "data=kitti", f"data.root={source}", "split=val", "layers=[32,8]", f"out={out}"]) == 0
    _check_copies(source, "val", out, [32, 8])
    velo = out / "layers_8" / "training" / "velodyne"
    mtimes = {p: p.stat().st_mtime_ns for p in velo.glob("*.bin")}
    os.remove(next(iter(sorted(mtimes))))  # one frame lost: the rerun writes it alone
    assert main(["data", "reduce", "data=kitti", f"data.root={source}", "split=val", "layers=[32,8]", f"out={out}"]) == 0
    after = {p: p.stat().st_mtime_ns for p in velo.glob("*.bin")}
    assert len(after) == len(mtimes) and sum(after[p] != t for p, t in mtimes.items() if p in after) == 1
    assert not list(out.glob("**/*.tmp"))
    _check_copies(source, "val", out, [8])


@pytest.mark.real_data
def test_reduced_copies_of_the_real_kitti_frames(kitti_root: Path, tmp_path: Path) -> None:
    split = "trainval" if (kitti_root / "ImageSets" / "trainval.txt").is_file() else "val"
    out = tmp_path / "reduced"
    assert main(["data", "reduce", "data=kitti", f"data.root={kitti_root}", f"split={split}", "layers=[32,16,8]", f"out={out}"]) == 0
    _check_copies(kitti_root, split, out, [32, 16, 8])


def test_copy_true_copies_only_the_splits_files(tiny_synthetic_root: Path, tmp_path: Path) -> None:
    source = _kitti_root(tiny_synthetic_root)
    out = tmp_path / "copied"
    assert main(["data", "reduce", "data=kitti", f"data.root={source}", "split=val", "layers=[16]", f"out={out}", "copy=true"]) == 0
    val = KittiReader(source, split="val").frame_ids
    calib = out / "layers_16" / "training" / "calib"
    assert not calib.is_symlink() and sorted(p.stem for p in calib.iterdir()) == sorted(val)
    assert (calib / f"{val[0]}.txt").read_bytes() == (source / "training" / "calib" / f"{val[0]}.txt").read_bytes()
    assert main(["data", "reduce", "data=kitti", f"data.root={source}", "split=val", "layers=[16]", f"out={out}"]) == 2  # links now


@pytest.mark.slow
def test_ragno_eval_of_a_copy_scores_as_eval_layers_on_the_source(tiny_checkpoint: Path, tiny_synthetic_root: Path, tmp_path: Path) -> None:
    source = _kitti_root(tiny_synthetic_root)
    out = tmp_path / "reduced"
    assert main(["data", "reduce", "data=kitti", f"data.root={source}", "split=val", "layers=[16]", f"out={out}"]) == 0
    common = [f"ckpt={tiny_checkpoint}", "data=kitti", "split=val", "data.loader.num_workers=0"]
    assert main(["eval", *common, f"data.root={source}", "eval.layers=[16]", f"hydra.run.dir={tmp_path / 'e1'}"]) == 0
    assert main(["eval", *common, f"data.root={out / 'layers_16'}", "eval.layers=null", f"hydra.run.dir={tmp_path / 'e2'}"]) == 0
    a = json.loads((tmp_path / "e1" / "eval.json").read_text())["rows"][0]
    b = json.loads((tmp_path / "e2" / "eval.json").read_text())["rows"][0]
    assert a["points"] == b["points"] > 0 and a["ap"] == b["ap"] and a["num_gt"] == b["num_gt"]


def test_uniform_keeps_the_share_drawn_from_the_frame_id() -> None:
    rng = np.random.default_rng(0)
    raw = rng.normal(size=(1000, 4)).astype(np.float32)
    raw[::100, 1] = np.nan
    kept, entry = reduce_points(raw, 64, 16, "uniform", "elevation", "000007")
    assert entry["nonfinite"] == 10 and kept.shape[0] == round(990 * 16 / 64) == entry["points_kept"]
    again, _ = reduce_points(raw, 64, 16, "uniform", "elevation", "000007")
    other, _ = reduce_points(raw, 64, 16, "uniform", "elevation", "000008")
    assert np.array_equal(kept, again) and not np.array_equal(kept, other)
    order = [int(np.flatnonzero((raw == row).all(axis=1))[0]) for row in kept]
    assert order == sorted(order)  # the source's order


def test_bad_options_name_themselves(tiny_synthetic_root: Path, tmp_path: Path, capsys) -> None:
    with pytest.raises(ConfigError, match="layers=.*outside 1..64"):
        layer_counts([0, 8], 64)
    with pytest.raises(ConfigError, match="layers=.*list of layer counts"):
        layer_counts("eight", 64)
    source = _kitti_root(tiny_synthetic_root)
    base = ["data", "reduce", "data=kitti", f"data.root={source}", "split=val"]
    assert main([*base, "layers=[8]", f"out={tmp_path / 'o'}", "trim=none"]) == 2
    assert "trim=none: ragno data reduce writes trim=layers or trim=uniform copies" in capsys.readouterr().err
    assert main([*base, "layers=[8]", f"out={tmp_path / 'o'}", "trim=random"]) == 2
    assert "trim" in (err := capsys.readouterr().err) and "uniform" in err  # Hydra's group: the available choices
    assert main([*base, "layers=[8]", f"out={source / 'inside'}"]) == 2
    assert "inside the source dataset" in capsys.readouterr().err
    assert main([*base, "layers=[8]", f"out={tmp_path / 'o'}"]) == 0
    assert main([*base, "layers=[8]", f"out={tmp_path / 'o'}", "trim=uniform"]) == 2  # the copy holds the other variant
    assert "written with other options" in capsys.readouterr().err
    missing = tmp_path / "missing"
    for d in ("training/velodyne", "training/calib", "training/image_2", "ImageSets"):
        (missing / d).mkdir(parents=True)
    (missing / "ImageSets" / "val.txt").write_text("000042\n")
    assert main(["data", "reduce", "data=kitti", f"data.root={missing}", "split=val", "layers=[8]", f"out={tmp_path / 'm'}"]) == 2
    assert "000042.bin: point file not found (frame 000042" in capsys.readouterr().err


def _check_nuscenes_copies(source: Path, out: Path, counts: list[int]) -> None:
    from ragno.data.nuscenes import NuScenesReader

    reader = NuScenesReader(source)
    for count in counts:
        root = out / f"layers_{count}"
        manifest = json.loads((root / "ragno_reduce.json").read_text())
        kept = keep_even_layers(32, count)
        files = reader.lidar_files()
        assert len(manifest["frames"]) == len(files) > 0
        for tok, src in files:
            raw = np.fromfile(src, dtype=np.float32).reshape(-1, 5)
            layer = 31 - raw[:, 4].astype(np.int64)
            want = raw[np.isin(layer, kept.numpy()) & np.isfinite(raw).all(axis=1)]
            got = np.fromfile(root / manifest["frames"][tok]["file"], dtype=np.float32).reshape(-1, 5)
            assert np.array_equal(got, want), (count, tok)
        copy = NuScenesReader(root)  # tables and cameras linked: the reader sees the same samples
        assert copy.frame_ids == reader.frame_ids
        for i in (0, len(reader) - 1):
            a, b = reader[i], copy[i]
            assert torch.equal(b.points, a.points[torch.isin(a.layer, kept)]) and torch.equal(b.boxes.center, a.boxes.center)


def test_reduced_nuscenes_copies_keep_the_rings_of_the_kept_layers(tmp_path: Path) -> None:
    source = tmp_path / "nus"
    assert main(["data", "synth", f"out={source}", "format=nuscenes", "frames=2", "sensor=hdl32", "seed=1", "val_fraction=0.0",
                 "nuscenes.frames_per_scene=2", "sim.surround_width=320", "sim.surround_height=180", "sim.azimuth_res_deg=0.5"]) == 0
    out = tmp_path / "reduced"
    assert main(["data", "reduce", "data=nuscenes", f"data.root={source}", "split=val", "layers=[16,8]", f"out={out}"]) == 0
    _check_nuscenes_copies(source, out, [16, 8])
    assert (out / "layers_8" / "v1.0-mini").is_symlink() and (out / "layers_8" / "samples" / "CAM_FRONT").is_symlink()
    assert "sweeps" in json.loads((out / "layers_8" / "ragno_reduce.json").read_text())["not_written"][0]


@pytest.mark.real_data
def test_reduced_copies_of_the_real_nuscenes_keyframes(nuscenes_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "reduced"
    assert main(["data", "reduce", "data=nuscenes", f"data.root={nuscenes_root}", "split=val", "layers=[16,8]", f"out={out}"]) == 0
    _check_nuscenes_copies(nuscenes_root, out, [16, 8])
