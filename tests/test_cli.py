"""The ``ragno`` console script."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
from conftest import tiny_data_overrides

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
    from factories import all_kitti_frames_split

    split = all_kitti_frames_split(kitti_root, tmp_path)
    n = len(Path(split).read_text().split())  # one past the last frame, whatever the folder holds
    r = ragno("data", "inspect", "data=kitti", f"data.root={kitti_root}", f"split={split}", f"index={n}", cwd=tmp_path)
    assert r.returncode == 2
    assert f"index={n} is out of range" in r.stderr and "Traceback" not in r.stderr


def _kitti_frames(root: Path, split: str) -> list[str]:
    return [l.strip() for l in (root / "ImageSets" / f"{split}.txt").read_text().splitlines() if l.strip()]


@pytest.mark.parametrize("view", ["as found", "camera-view crops"])
@pytest.mark.parametrize("split", ["train", "val"])
def test_inspect_real_kitti_prints_every_frame_and_writes_pictures(kitti_root, tmp_path, split, view):
    """Each frame of the split with the layers it really holds out of the sensor's 64: as found (a
    full scan 64, a camera-view crop the lasers its points lie on), or with its full scans cropped to
    the camera's view in a KITTI folder of the test's own, where the count is that of the full scan's
    scan-order rows among the kept points (46 on the sample frames)."""
    from ragno.data.layers import layers_from_order

    from factories import expected_layer_count, is_full_scan, load_scan, write_camera_view_kitti, write_split_file

    if not (kitti_root / "ImageSets" / f"{split}.txt").is_file():
        pytest.skip(f"no ImageSets/{split}.txt under {kitti_root}")
    frames = _kitti_frames(kitti_root, split)
    scans = {f: load_scan(kitti_root / "training" / "velodyne" / f"{f}.bin") for f in frames}
    root = kitti_root
    if view == "as found":
        expected = {f: expected_layer_count(p) for f, p in scans.items()}
    else:
        frames = [f for f in frames if is_full_scan(scans[f])]
        if not frames:
            pytest.skip(f"no full 360-degree scan in {kitti_root} split {split} to crop")
        root = tmp_path / "crops"
        kept = write_camera_view_kitti(kitti_root, root, [("training", f) for f in frames])
        write_split_file(root / "ImageSets" / f"{split}.txt", frames)
        expected = {f: int(layers_from_order(scans[f])[kept[("training", f)]].unique().numel()) for f in frames}
        assert all(0 < n < 64 for n in expected.values()), expected  # a camera sees only some lasers
    out = tmp_path / "pics"
    r = ragno("data", "inspect", "data=kitti", f"data.root={root}", f"split={split}", f"out={out}", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for f in frames:
        row = next(l for l in r.stdout.splitlines() if f in l)
        assert f" {expected[f]}/64 " in row, (expected[f], row)  # layers found / the sensor's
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


def _tiny_kitti_format(root: Path) -> tuple[list[str], Path]:
    """The tiny synthetic dataset's overrides and its KITTI-format folder (generated on first use)."""
    from hydra import compose, initialize_config_module

    from ragno.data.build import build_reader

    overrides = tiny_data_overrides(root)
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("inspect", overrides=overrides)
    return overrides, build_reader(cfg, "val").root


def test_splits_by_imagesets_name_or_file_for_every_command(tiny_synthetic_root, tiny_checkpoint, tmp_path):
    """split= takes a data.splits entry, any ImageSets name (trainval, the paper's lists) or a split file,
    in every command that reads a split; a split that does not exist is a one-line error naming it."""
    overrides, kitti = _tiny_kitti_format(tiny_synthetic_root)
    val = _kitti_frames(kitti, "val")
    (kitti / "ImageSets" / "firsttwo.txt").write_text("\n".join(val[:2]) + "\n")
    listed = tmp_path / "lists" / "one.txt"
    listed.parent.mkdir()
    listed.write_text(val[0] + "\n")
    for split, frames in (("firsttwo", 2), (str(listed), 1)):
        r = ragno("data", "inspect", *overrides, f"split={split}", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        shown = re.findall(r"^│ (\d{6}) ", r.stdout, flags=re.M)
        assert shown == val[:frames], r.stdout
        ev = ragno("eval", f"ckpt={tiny_checkpoint}", *overrides, f"split={split}", "eval.layers=[64]",
                   f"hydra.run.dir={tmp_path / ('eval_' + Path(split).stem)}", cwd=tmp_path)
        assert ev.returncode == 0, ev.stderr
        report = json.loads((tmp_path / f"eval_{Path(split).stem}" / "eval.json").read_text())
        assert report["rows"][0]["frames"] == frames
        pr = ragno("predict", f"ckpt={tiny_checkpoint}", *overrides, f"split={split}",
                   f"hydra.run.dir={tmp_path / ('pred_' + Path(split).stem)}", cwd=tmp_path)
        assert pr.returncode == 0, pr.stderr
        labels = sorted(p.stem for p in (tmp_path / f"pred_{Path(split).stem}" / "predictions" / Path(split).stem).glob("*.txt"))
        assert labels == sorted(val[:frames])
    for command in (["data", "inspect"], ["eval", f"ckpt={tiny_checkpoint}"], ["predict", f"ckpt={tiny_checkpoint}"],
                    ["diagnose", f"ckpt={tiny_checkpoint}"]):
        r = ragno(*command, *overrides, "split=nosuchsplit", f"hydra.run.dir={tmp_path / 'bad'}", cwd=tmp_path)
        assert r.returncode == 2, (command, r.stderr)
        assert "nosuchsplit" in r.stderr and "Traceback" not in r.stderr, (command, r.stderr)


def test_a_split_a_dataset_cannot_have_names_its_entries():
    from hydra import compose, initialize_config_module

    from ragno.data.build import split_value
    from ragno.errors import ConfigError

    with initialize_config_module("ragno.conf", version_base="1.3"):
        kitti = compose("inspect", overrides=["data=kitti", "data.root=/nowhere"])
        nus = compose("inspect", overrides=["data=nuscenes", "data.root=/nowhere"])
    assert split_value(kitti, "train") == "train" and split_value(kitti, "trainval") == "trainval"
    assert split_value(kitti, "/lists/3741.txt") == "/lists/3741.txt"
    with pytest.raises(ConfigError, match=r"split=trainval: data=nuscenes has no such split \(data.splits: train, val, test"):
        split_value(nus, "trainval")
    # nuScenes: scene names, keyframe ranges and sample tokens pass as the split itself
    for entries in ("scene-0523", "scene-0523:30-39", "scene-0523:0-9,0123456789abcdef0123456789abcdef"):
        assert split_value(nus, entries) == entries


def test_every_command_reports_a_bad_override_in_one_line(capsys):
    """An unknown key, a group choice that does not exist or a value that does not parse stops every
    command with one `error:` line naming it (no Hydra report, no traceback)."""
    from ragno.cli import COMMANDS

    for cmd in COMMANDS:
        for bad, named in (("nosuchkey=1", "nosuchkey"), ("top_k=[1,", "[1,")):
            assert main([*cmd.words, bad]) == 2, (cmd.words, bad)
            err = capsys.readouterr().err.strip()
            assert err.startswith(f"error: ragno {' '.join(cmd.words)}: ") and named in err, (cmd.words, err)
            assert "\n" not in err and "Traceback" not in err and "HYDRA_FULL_ERROR" not in err, (cmd.words, err)
    assert main(["train", "model=nope"]) == 2
    err = capsys.readouterr().err
    assert "Could not find 'model/nope'" in err and "cam_few" in err and err.count("\n") == 1


def _leaves(cfg, prefix: str = ""):
    from omegaconf import DictConfig, OmegaConf

    for key in cfg.keys():
        if OmegaConf.is_interpolation(cfg, key) or OmegaConf.is_missing(cfg, key):
            continue
        value = cfg[key]
        if isinstance(value, DictConfig):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def test_every_command_reports_a_value_of_the_wrong_type_in_one_line(capsys):
    """A word for a number option (optim.lr=abc) or for a boolean one stops every command with one
    `error:` line naming the option and its default, before anything runs."""
    from hydra import compose, initialize_config_module

    from ragno.cli import COMMANDS, NUMBER_OR_WORD

    checked = 0
    for cmd in COMMANDS:
        with initialize_config_module("ragno.conf", version_base="1.3"):
            cfg = compose(cmd.config)
        leaves = [(k, v) for k, v in _leaves(cfg) if k not in NUMBER_OR_WORD]
        number = next((k for k, v in leaves if isinstance(v, (int, float)) and not isinstance(v, bool)), None)
        boolean = next((k for k, v in leaves if isinstance(v, bool)), None)
        for key, word, kind in ((number, "abc", "takes a number"), (boolean, "maybe", "takes true or false")):
            if key is None:
                continue
            assert main([*cmd.words, f"{key}={word}"]) == 2, (cmd.words, key)
            err = capsys.readouterr().err.strip()
            assert err.startswith(f"error: ragno {' '.join(cmd.words)}: {key}={word}: {key} {kind} (default "), err
            assert "\n" not in err and "Traceback" not in err, err
            checked += 1
    assert checked >= len(COMMANDS)
    # A Trainer argument Lightning does not have, or a value it refuses: one line too.
    for bad, named in (("+trainer.foo=1", "trainer.foo: lightning.Trainer has no such argument"),
                       ("trainer.precision=abc", "trainer.precision=abc: Precision 'abc' is invalid")):
        assert main(["train", "data=synthetic", "data.frames=2", bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and named in err and "\n" not in err, err
