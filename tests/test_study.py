"""``ragno study``: the plan of the paper_cpu study, the findings checks, and the tiny study end to end
(datasets, trainings, evaluations, report), resumed without redoing anything."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

from ragno.cli import main
from ragno.data.errors import DataError
from ragno.tasks.study import findings, markdown_table, plan


def _cfg(*overrides: str):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("study", overrides=list(overrides))


def test_paper_study_plan_has_every_preset_ablation_and_evaluation(tmp_path: Path) -> None:
    steps = plan(_cfg(f"out={tmp_path}", "study.real.root=null"))
    trains = {s.name: s for s in steps if s.kind == "train"}
    presets = {"cam3d_all", "cam3d_few", "cam_all", "cam_few", "3d_all", "3d_few", "pp_all", "pp_few"}
    assert presets <= set(trains) and len(trains) == 14
    for s in trains.values():  # one scale and seed for every model
        assert "scale=cpu" in s.args and "seed=0" in s.args and "ckpt_path=last" in s.args
    assert "merge=max" in trains["cam_few_merge_max"].args and "trim=uniform" in trains["cam_few_trim_uniform"].args
    assert trains["cam_few_seed1"].args.index("seed=1") > trains["cam_few_seed1"].args.index("seed=0")  # the run's seed wins
    evals = {s.name: s for s in steps if s.kind == "eval"}
    assert set(evals) == {"presets+merge+trim+fusion", "seeds+crop", "transfer"}  # one eval per data and options: each model scored once
    assert evals["presets+merge+trim+fusion"].args[1].count("last.ckpt") == 11
    assert "data=nuscenes" in evals["transfer"].args and "eval.topk=40" in evals["transfer"].args
    assert steps[0].kind == "synth" and "format=nuscenes" in steps[0].args and "sensor=hdl32" in steps[0].args
    assert not any(s.done() for s in steps)


def test_paper_scale_study_on_real_datasets_plans_the_same_runs(tmp_path: Path) -> None:
    (tmp_path / "nus").mkdir()
    cpu = plan(_cfg(f"out={tmp_path / 'o'}", "study.real.root=null"))
    steps = plan(_cfg("study=paper", f"study.kitti={tmp_path / 'kitti'}", f"study.nuscenes={tmp_path / 'nus'}", f"out={tmp_path / 'o'}"))
    assert [s.name for s in steps] == [s.name for s in cpu if s.kind != "synth"]  # nothing to simulate
    for s in (s for s in steps if s.kind == "train"):
        assert "data=kitti" in s.args and f"data.root={tmp_path / 'kitti'}" in s.args and "scale=paper" in s.args
        assert not any("synthetic" in a for a in s.args)
    transfer = next(s for s in steps if s.name == "transfer")
    assert "data=nuscenes" in transfer.args and f"data.root={tmp_path / 'nus'}" in transfer.args
    with pytest.raises(DataError, match="study.transfer.root=.*no such folder"):
        plan(_cfg("study=paper", "study.kitti=/k", f"study.nuscenes={tmp_path / 'missing'}", f"out={tmp_path / 'o'}"))


def test_real_fit_steps_only_where_the_real_folder_is(tmp_path: Path) -> None:
    assert not any(s.name.startswith("real") for s in plan(_cfg(f"out={tmp_path}", "study.real.root=null")))
    assert not any(s.name.startswith("real") for s in plan(_cfg(f"out={tmp_path}", f"study.real.root={tmp_path / 'none'}")))
    root = tmp_path / "r" / "kitti"
    for d in ("training/velodyne", "training/label_2", "ImageSets"):
        (root / d).mkdir(parents=True)
    assert not any(s.name.startswith("real") for s in plan(_cfg(f"out={tmp_path}", f"study.real.root={tmp_path / 'r'}")))  # no frame
    for fid in ("000003", "000001"):
        (root / "training" / "velodyne" / f"{fid}.bin").write_bytes(b"")
        (root / "training" / "label_2" / f"{fid}.txt").write_text("")
    (root / "training" / "velodyne" / "000002.bin").write_bytes(b"")  # no label: not a frame to fit
    # Without ImageSets/trainval.txt: every labelled frame, listed in <out>/real/frames.txt.
    steps = {s.name: s for s in plan(_cfg(f"out={tmp_path / 'o1'}", f"study.real.root={tmp_path / 'r'}"))}
    listing = tmp_path / "o1" / "real" / "frames.txt"
    assert listing.read_text().split() == ["000001", "000003"]
    assert f"data.splits.train={listing}" in steps["real fit"].args
    (root / "ImageSets" / "trainval.txt").write_text("000001\n")
    steps = {s.name: s for s in plan(_cfg(f"out={tmp_path}", f"study.real.root={tmp_path / 'r'}"))}
    fit, ev, pr = steps["real fit"], steps["real eval"], steps["real predict"]
    for s in (fit, ev, pr):  # trained and scored on the same frames
        assert "data=kitti" in s.args and f"data.root={root}" in s.args
        assert "data.splits.train=trainval" in s.args and "data.splits.val=trainval" in s.args
    assert "augment=none" in fit.args and "model=cam3d_all" in fit.args and "viz=true" in pr.args
    assert f"ckpt={fit.out / 'checkpoints' / 'last.ckpt'}" in ev.args and not ev.done()


def _row(model: str, layers: int, m: float, ped: float = 0.0) -> dict:
    return {"model": model, "layers": layers, "mAP": m, "ap": {"Car": m, "Pedestrian": ped, "Cyclist": 0.0}}


def test_findings_compare_the_numbers_strictly() -> None:
    presets = {"rows": [
        _row("Cam_few", 64, 0.8), _row("Cam_few", 8, 0.7), _row("Cam_all", 64, 0.8), _row("Cam_all", 8, 0.6),
        _row("3D_few", 64, 0.7), _row("3D_few", 8, 0.5), _row("3D_all", 64, 0.7), _row("3D_all", 8, 0.5),
    ], "classes": ["Car", "Pedestrian", "Cyclist"]}
    lines = findings({"presets": presets})
    assert lines[0].startswith("_few beats _all at 8 test layers") and "does not hold" in lines[0]  # 3D: a tie
    assert "lose the least" in lines[1] and "holds" in lines[1] and "does not" not in lines[1]  # 15 vs 20 points
    merge = {"rows": [_row("Cam_few merge=softmax", 8, 0.5, ped=0.4), _row("Cam_few merge=max", 8, 0.5, ped=0.2)],
             "classes": ["Car", "Pedestrian", "Cyclist"]}
    assert "softmax beats max" in findings({"merge": merge})[0] and "holds" in findings({"merge": merge})[0]
    table = markdown_table(presets["rows"][:4], ["Car", "Pedestrian", "Cyclist"])
    assert "| 8 |  | Cam_few | **70.0** |" not in table and "| 8 | Cam_few | **70.0** | 0.0 | 0.0 | **70.0** |" in table


@pytest.mark.slow
def test_tiny_study_end_to_end_and_resumed(tmp_path: Path) -> None:
    out, report = tmp_path / "study", tmp_path / "report"
    real = Path(os.environ["RAGNO_REAL_DATA"]).resolve() if os.environ.get("RAGNO_REAL_DATA") else None
    args = ["study", "study=tiny", f"out={out}", f"report={report}", f"study.real.root={real if real else 'null'}"]
    assert main(args) == 0
    text = (report / "README.md").read_text()
    ev = json.loads((out / "evals" / "presets" / "eval.json").read_text())
    assert [r["model"] for r in ev["rows"]] == ["3D_all", "Cam_few", "3D_all", "Cam_few"]
    for r in ev["rows"]:  # every number of the table is in the report
        assert f"| {r['model']} | {100 * r['ap']['Car']:.1f}" in text or f"| {r['model']} | **{100 * r['ap']['Car']:.1f}**" in text
    assert (report / "presets.png").is_file() and "![" in text and "## The paper's findings, checked" in text
    # the scale of every training as it ran (width 8, one epoch), and its validation mAP
    cam = json.loads((out / "runs" / "cam_few" / "metrics.json").read_text())["metrics"]["val/mAP"]
    assert f"| cam_few | Cam_few | rpn | 0.125 | 0.5 | 8 | 1 | 0.003 | one_cycle | 4 | 3 / 3 | {100 * cam:.1f} |" in text
    transfer = json.loads((out / "evals" / "transfer" / "eval.json").read_text())
    assert transfer["data"] == "nuscenes" and transfer["camera_rows"]
    times = json.loads((out / "times.json").read_text())
    steps = {"synth/transfer data", "train/cam_few", "train/3d_all", "eval/presets", "eval/transfer"}
    if real is not None and (real / "kitti" / "training").is_dir():
        assert set(times) == steps | {"train/real fit", "eval/real eval", "predict/real predict"}
        listing = real / "kitti" / "ImageSets" / "trainval.txt"
        if not listing.is_file():  # a folder without that list: every labelled frame (study.real_steps)
            listing = out / "real" / "frames.txt"
        frames = listing.read_text().split()
        fit = json.loads((out / "real" / "eval" / "eval.json").read_text())
        assert {r["frames"] for r in fit["rows"]} == {len(frames)} and [r["layers"] for r in fit["rows"]] == [64, 16]
        assert "## Real KITTI frames: a model fitted to them alone" in text and f"the {len(frames)} real frames" in text
        pictures = sorted(p.stem for p in (out / "real" / "predict" / "viz").glob("*.png"))
        assert pictures == sorted(frames)  # every real frame drawn
    else:
        assert set(times) == steps and "Not run: no KITTI folder" in text

    mtimes = {p: p.stat().st_mtime for p in [*out.glob("runs/*/checkpoints/last.ckpt"), *out.glob("real/fit/checkpoints/last.ckpt")]}
    start = time.perf_counter()
    assert main(args) == 0
    assert time.perf_counter() - start < 30  # nothing redone
    assert {p: p.stat().st_mtime for p in mtimes} == mtimes
