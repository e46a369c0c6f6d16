"""``ragno eval results=...``: other detectors' KITTI-format result folders scored by layer count."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
import torch
from conftest import tiny_data_overrides

from ragno.cli import main
from ragno.data.kitti import KittiObject, format_label_line, parse_calib
from ragno.errors import ConfigError, DataError
from ragno.evaluation.results import box_rule, detections_to_proposals, result_folders

CLASSES = ("Car", "Pedestrian", "Cyclist")


def data(root: Path) -> list[str]:
    return [*tiny_data_overrides(root), "split=train"]


def _run(cmd: str, out: Path, *overrides: str) -> int:
    return main([cmd, *overrides, f"hydra.run.dir={out}"])


@pytest.fixture(scope="module")
def predictions(tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path_factory) -> dict[str, Path]:
    """``ragno predict`` of the tiny checkpoint on its own training frames (a one-epoch network finds
    some of those), unaltered and at 8 layers (top 50, so that the files hold every proposal ``ragno
    eval`` scores)."""
    base = tmp_path_factory.mktemp("results")
    out = {}
    for name, extra in (("all", []), ("8", ["layers=8"])):
        run = base / f"predict_{name}"
        assert _run("predict", run, f"ckpt={tiny_checkpoint}", *data(tiny_synthetic_root), "top_k=50", *extra) == 0
        out[name] = run / "predictions" / "train"
    return out


def _same(a: dict, b: dict) -> bool:
    """The same AP per class to 1e-9, NaN (no ground truth) where the other has NaN."""
    return a.keys() == b.keys() and all((math.isnan(a[k]) and math.isnan(b[k])) or abs(a[k] - b[k]) <= 1e-9 for k in a)


def _eval(tmp: Path, root: Path, *overrides: str) -> dict:
    assert _run("eval", tmp, *data(root), *overrides) == 0
    return json.loads((tmp / "eval.json").read_text())


def test_predict_then_results_equals_eval_of_the_checkpoint(
    predictions: dict[str, Path], tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path: Path
) -> None:
    # A one-epoch network: at IoU 0.05 some of its squares match (at 0.5 none would, and 0 == 0 would prove nothing).
    loose = ["eval.topk=50", "eval.iou=0.05"]
    ref = _eval(tmp_path / "ckpt", tiny_synthetic_root, f"ckpt={tiny_checkpoint}", "eval.layers=[8]", *loose)
    ref_all = _eval(tmp_path / "ckpt_all", tiny_synthetic_root, f"ckpt={tiny_checkpoint}", "eval.layers=null", *loose)
    got = _eval(
        tmp_path / "res", tiny_synthetic_root, f"results=[{predictions['all']},{predictions['8']}]", "results_layers=[null,8]",
        "results_names=[tiny]", f"ckpt={tiny_checkpoint}", "eval.layers=[8]", *loose,  # the checkpoint beside them
    )
    assert [(r["layers"], r["trim"]) for r in got["rows"]] == [(None, "results"), (8, "layers"), (8, "results")]
    assert _same(got["rows"][1]["ap"], ref["rows"][0]["ap"])
    rows = {r["layers"]: r for r in got["rows"] if r["trim"] == "results"}
    assert set(rows) == {None, 8}
    for want, layers in ((ref_all["rows"][0], None), (ref["rows"][0], 8)):
        row = rows[layers]
        assert row["model"] == "tiny" and row["trim"] == "results" and row["missing_frames"] == 0
        assert row["num_gt"] == want["num_gt"] and row["num_det"] == want["num_det"] > 0
        assert _same(row["ap"], want["ap"]), (layers, row["ap"], want["ap"])
        assert row["kitti"] is not None  # the rotated-box measure too
    assert any(want["ap"][c] > 0 for c in CLASSES for want in (ref_all["rows"][0], ref["rows"][0]))  # not 0 == 0
    assert (tmp_path / "res" / "eval.png").is_file() and (tmp_path / "res" / "eval_kitti.csv").is_file()


def test_missing_file_is_a_frame_without_detections_and_is_reported(
    predictions: dict[str, Path], tiny_synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    gone, emptied = tmp_path / "gone" / "train", tmp_path / "emptied" / "train"
    shutil.copytree(predictions["all"], gone)
    shutil.copytree(predictions["all"], emptied)
    victim = sorted(gone.iterdir())[0]
    victim.unlink()
    (emptied / victim.name).write_text("")
    capsys.readouterr()
    a = _eval(tmp_path / "a", tiny_synthetic_root, f"results={gone}", "eval.results_box=side", "eval.kitti=false")["rows"][0]
    out = capsys.readouterr().out
    b = _eval(tmp_path / "b", tiny_synthetic_root, f"results={emptied}", "eval.results_box=side", "eval.kitti=false")["rows"][0]
    assert a["missing_frames"] == 1 and b["missing_frames"] == 0
    assert "1 of" in out and "without a result file" in out
    assert _same(a["ap"], b["ap"]) and a["num_det"] == b["num_det"] and a["frames"] == b["frames"]


def test_a_file_of_a_frame_not_in_the_split_stops_naming_it(
    predictions: dict[str, Path], tiny_synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    folder = tmp_path / "stray"
    shutil.copytree(predictions["all"], folder)
    (folder / "999999.txt").write_text("")
    capsys.readouterr()
    assert _run("eval", tmp_path / "e", *data(tiny_synthetic_root), f"results={folder}") == 2
    err = capsys.readouterr().err
    assert "999999.txt" in err and "not in the split" in err and "Traceback" not in err
    assert not (tmp_path / "e" / "eval.json").exists()


@pytest.mark.parametrize(
    "line, message",
    [
        ("Car 0.00 0 0.1 1 2 3 4 1.5 1.6 3.9 1.0 1.5", "has 13 fields"),
        ("Car 0.00 0 0.1 1 2 3 4 1.5 1.6 3.9 1.0 1.5 10.0 0.1", "has no score"),
        ("Car 0.00 0 0.1 1 2 3 4 1.5 wide 3.9 1.0 1.5 10.0 0.1 0.9", "malformed"),
        ("Car 0.00 0 0.1 1 2 3 4 1.5 1.6 3.9 1.0 1.5 nan 0.1 0.9", "not finite"),
    ],
)
def test_a_malformed_line_stops_naming_file_and_line(
    predictions: dict[str, Path], tiny_synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture, line: str, message: str
) -> None:
    folder = tmp_path / "bad"
    shutil.copytree(predictions["all"], folder)
    victim = sorted(folder.iterdir())[0]
    victim.write_text(victim.read_text() + line + "\n")
    capsys.readouterr()
    assert _run("eval", tmp_path / "e", *data(tiny_synthetic_root), f"results={folder}") == 2
    err = capsys.readouterr().err
    assert victim.name in err and message in err and "Traceback" not in err


def test_several_detectors_in_one_table(predictions: dict[str, Path], tiny_synthetic_root: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture) -> None:
    copy = tmp_path / "other" / "train"
    shutil.copytree(predictions["all"], copy)  # no predict manifest beside it: scored with the diagonal rule
    capsys.readouterr()
    doc = _eval(tmp_path / "e", tiny_synthetic_root, f"results=[[{predictions['all']}],[{copy}]]", "results_names=[ragno,copy]")
    out = capsys.readouterr().out
    assert [r["model"] for r in doc["rows"]] == ["ragno", "copy"]
    assert "ragno" in out and "copy" in out and "KITTI BEV AP|R40" in out and "KITTI BEV AP|R11" in out
    sides = doc["rows"][0]["num_det"] == doc["rows"][1]["num_det"]
    assert sides  # the same detections, scored as squares of another side
    assert doc["rows"][0]["kitti"] == doc["rows"][1]["kitti"]  # KITTI's measure reads the boxes as they are


def test_no_checkpoint_and_no_results_is_an_error(tiny_synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert _run("eval", tmp_path / "e", *data(tiny_synthetic_root)) == 2
    assert "ckpt=" in capsys.readouterr().err


def test_folder_lists_layers_and_names_are_checked(tmp_path: Path) -> None:
    a, b = tmp_path / "a_64", tmp_path / "a_8"
    a.mkdir()
    b.mkdir()
    folders = result_folders([str(a), str(b)], [64, 8], None)
    assert [(f.path, f.layers) for f in folders] == [(a, 64), (b, 8)]
    assert {f.detector for f in folders} == {tmp_path.name}
    two = result_folders([[str(a)], [str(b)]], None, ["x", "y"])
    assert [(f.detector, f.layers) for f in two] == [("x", None), ("y", None)]
    for results, layers, names, error, msg in (
        ([str(a), str(b)], [64], None, ConfigError, "one layer count per folder"),
        ([str(a)], [0], None, ConfigError, "positive integers"),
        ([str(a), str(b)], [8, 8], None, ConfigError, "repeats"),
        ([str(tmp_path / "nope")], None, None, DataError, "not found"),
        ([[str(a)], [str(b)]], None, ["x"], ConfigError, "1 names for 2"),
        ([[str(a)], [str(b)]], None, ["x", "x"], ConfigError, "its own name"),
        ([str(a), [str(b)]], None, None, ConfigError, "mixes"),
    ):
        with pytest.raises(error, match=msg):
            result_folders(results, layers, names)


def test_box_rules_and_squares_in_the_lidar_frame(predictions: dict[str, Path], tmp_path: Path, kitti_like_calib: Path) -> None:
    assert box_rule(predictions["all"], "auto") == "side"  # ragno predict's folder (its train.json beside it)
    plain = tmp_path / "plain"
    plain.mkdir()
    assert box_rule(plain, "auto") == "diagonal" and box_rule(predictions["all"], "diagonal") == "diagonal"
    with pytest.raises(ConfigError, match="results_box"):
        box_rule(plain, "square")
    calib = parse_calib(kitti_like_calib)
    objs = [
        KittiObject("Car", 0.0, 0, 0.0, (0, 0, 10, 10), 1.5, 1.6, 3.9, (1.0, 1.5, 20.0), 0.3, 0.4),
        KittiObject("Van", 0.0, 0, 0.0, (0, 0, 10, 10), 2.0, 2.0, 5.0, (-2.0, 1.5, 30.0), 0.0, 0.9),
        KittiObject("Tram", 0.0, 0, 0.0, (0, 0, 10, 10), 3.0, 2.5, 12.0, (0.0, 1.5, 40.0), 0.0, 0.8),
    ]
    props, other = detections_to_proposals(objs, calib, CLASSES, {"Car": "Car", "Van": "Car"}, "diagonal")
    assert other == 1  # the tram
    assert props.score.tolist() == pytest.approx([0.9, 0.4]) and props.label.tolist() == [0, 0]
    assert props.side.tolist() == pytest.approx([math.hypot(2.0, 5.0), math.hypot(1.6, 3.9)], rel=1e-6)
    side, _ = detections_to_proposals(objs, calib, CLASSES, {"Car": "Car", "Van": "Car"}, "side")
    assert side.side.tolist() == pytest.approx([2.0, 1.6])
    # camera (x right, z forward) -> LiDAR (x forward, y left): the van 30 m ahead, 2 m to the left
    T = calib.rect_to_velo
    centre = torch.tensor([-2.0, 1.5 - 1.0, 30.0], dtype=torch.float64) @ T[:3, :3].T + T[:3, 3]
    assert props.center[0].tolist() == pytest.approx(centre[:2].tolist(), abs=1e-4)


@pytest.fixture()
def kitti_like_calib(tmp_path: Path) -> Path:
    """A KITTI calibration file (the camera 0.27 m below and 0.08 m behind the LiDAR, axes swapped)."""
    p = tmp_path / "calib.txt"
    P = "721.5 0 609.6 0 0 721.5 172.9 0 0 0 1 0"
    p.write_text(
        "".join(f"P{i}: {P}\n" for i in range(4))
        + "R0_rect: 1 0 0 0 1 0 0 0 1\n"
        + "Tr_velo_to_cam: 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27\n"
        + "Tr_imu_to_velo: 1 0 0 0 0 1 0 0 0 0 1 0\n"
    )
    return p


def test_format_label_line_takes_the_result_files_precision() -> None:
    o = KittiObject("Car", 0.0, 0, 0.123456, (1.0, 2.0, 3.0, 4.0), 1.5, 1.6, 3.9, (1.23456, 1.5, 20.0), 0.3, 0.1234567)
    assert format_label_line(o).split()[11] == "1.23" and format_label_line(o).split()[-1] == "0.1235"
    line = format_label_line(o, 4, None).split()
    assert line[11] == "1.2346" and line[-1] == "0.1234567"
    s32 = torch.tensor([0.10000032], dtype=torch.float32).item()  # a float32 score: 9 digits give it back exactly
    written = format_label_line(KittiObject("Car", 0, 0, 0, (0, 0, 1, 1), 1, 1, 1, (0, 0, 0), 0, s32), 4, None).split()[-1]
    assert torch.tensor(float(written), dtype=torch.float32).item() == s32


def test_real_kitti_labels_as_results_score_perfectly(kitti_root: Path, tmp_path: Path) -> None:
    """Every real KITTI frame's own labels written as a result file (score 0.9): the paper's measure
    finds every object (AP 1 for each class with ground truth on the grid), through the real
    calibrations' camera -> LiDAR transform; KITTI's measure matches them too."""
    from ragno.data.kitti import parse_label_file, read_split

    frames = read_split(kitti_root / "ImageSets" / "trainval.txt")
    folder = tmp_path / "labels_as_results"
    folder.mkdir()
    for fid in frames:
        objs = [o for o in parse_label_file(kitti_root / "training" / "label_2" / f"{fid}.txt") if o.type != "DontCare"]
        (folder / f"{fid}.txt").write_text("".join(format_label_line(o, 4, None) + " 0.9\n" for o in objs))
    out = tmp_path / "e"
    assert _run("eval", out, "data=kitti", f"data.root={kitti_root}", "split=trainval", f"results={folder}") == 0
    (row,) = json.loads((out / "eval.json").read_text())["rows"]
    assert row["frames"] == len(frames) and row["missing_frames"] == 0
    has = [c for c in CLASSES if row["num_gt"][c] > 0]
    assert has and all(row["ap"][c] == pytest.approx(1.0) for c in has), row["ap"]
    k = row["kitti"]
    for c in CLASSES:
        for d in ("easy", "moderate", "hard"):
            n = k["num_gt"][c][d]
            # the devkit's 41 thresholds: n perfect detections reach recall point i/40 for i < n only
            assert (n == 0 and math.isnan(k["ap"][c][d]["r40"])) or k["ap"][c][d]["r40"] == pytest.approx(min(n - 1, 40) / 40), (c, d, n)


def test_results_on_nuscenes_data_is_an_error(nuscenes_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    folder = tmp_path / "res"
    folder.mkdir()
    rc = _run("eval", tmp_path / "e", "data=nuscenes", f"data.root={nuscenes_root}", "split=val", f"results={folder}")
    err = capsys.readouterr().err
    assert rc == 2 and "KITTI-layout data" in err and "data=nuscenes" in err and "Traceback" not in err
