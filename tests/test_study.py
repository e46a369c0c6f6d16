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
from ragno.errors import ConfigError, DataError
from ragno.tasks.study import aggregate, findings, findings_table, judge, markdown_table, plan

from factories import group_rows


def _cfg(*overrides: str):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("study", overrides=list(overrides))


def test_paper_study_plan_has_every_preset_ablation_and_evaluation_over_seeds(tmp_path: Path) -> None:
    steps = plan(_cfg(f"out={tmp_path}", "study.real.root=null"))
    trains = {s.name: s for s in steps if s.kind == "train"}
    presets = {"cam3d_all", "cam3d_few", "cam_all", "cam_few", "3d_all", "3d_few", "pp_all", "pp_few"}
    runs = presets | {"cam_few_merge_max", "cam_few_trim_uniform", "cam_few_fusion_late", "3d_all_crop"}
    assert set(trains) == {f"{r}/seed{k}" for r in runs for k in (0, 1, 2)}  # 12 runs x 3 seeds
    assert [s.name.split("/")[1] for s in trains.values()] == ["seed0"] * 12 + ["seed1"] * 12 + ["seed2"] * 12  # whole seeds first
    for name, s in trains.items():  # one scale for every model, the seed last (it wins)
        assert "scale=cpu" in s.args and "ckpt_path=last" in s.args and f"seed={name[-1]}" in s.args
        assert "trainer.check_val_every_n_epoch=4" in s.args
        assert s.out == tmp_path.resolve() / "runs" / name.split("/")[0] / f"seed{name[-1]}"
        assert not [a for a in s.args[s.args.index(f"seed={name[-1]}") + 1:] if a.startswith("seed=")]
    assert "merge=max" in trains["cam_few_merge_max/seed1"].args and "label_crop=true" in trains["3d_all_crop/seed2"].args
    evals = {s.name: s for s in steps if s.kind == "eval"}
    groups = {n.split("/")[0] for n in evals}
    assert groups == {"presets+merge+trim+fusion", "crop", "transfer"}  # one group per data and options: each model scored once in it
    by_group = {g: sorted(n.split("/", 1)[1] for n in evals if n.split("/")[0] == g) for g in groups}
    assert len(by_group["presets+merge+trim+fusion"]) == 33 and len(by_group["transfer"]) == 24
    assert {f"cam_few/seed{k}" for k in (0, 1, 2)} <= set(by_group["transfer"])
    ev = evals["transfer/cam_few/seed1"]
    assert ev.args[1] == f"ckpt={tmp_path.resolve() / 'runs' / 'cam_few' / 'seed1' / 'checkpoints' / 'last.ckpt'}"
    assert "data=nuscenes" in ev.args and "eval.topk=40" in ev.args
    assert ev.out == tmp_path.resolve() / "evals" / "transfer" / "cam_few" / "seed1"
    # each training is scored right after it: a study folder without its checkpoints loses nothing scored
    names = [s.name for s in steps]
    i = names.index("cam_few/seed1")
    assert {n.split("/")[0] for n in names[i + 1:i + 4]} == {"presets+merge+trim+fusion", "transfer"} | {names[i + 3].split("/")[0]}
    assert names[i + 1:i + 3] == ["presets+merge+trim+fusion/cam_few/seed1", "transfer/cam_few/seed1"]
    assert steps[0].kind == "synth" and "format=nuscenes" in steps[0].args and "sensor=hdl32" in steps[0].args
    assert not any(s.done() for s in steps)
    one = plan(_cfg(f"out={tmp_path}", "study.real.root=null", "study.seeds=[4]"))
    assert {s.name for s in one if s.kind == "train"} == {f"{r}/seed4" for r in runs}
    for bad in ("[]", "[0,0]", "[a]"):
        with pytest.raises(ConfigError, match="study.seeds"):
            plan(_cfg(f"out={tmp_path}", "study.real.root=null", f"study.seeds={bad}"))


def test_paper_scale_study_on_real_datasets_plans_the_same_runs(tmp_path: Path) -> None:
    (tmp_path / "nus").mkdir()
    cpu = plan(_cfg(f"out={tmp_path / 'o'}", "study.real.root=null"))
    steps = plan(_cfg("study=paper", f"study.kitti={tmp_path / 'kitti'}", f"study.nuscenes={tmp_path / 'nus'}", f"out={tmp_path / 'o'}"))
    assert [s.name for s in steps] == [s.name for s in cpu if s.kind != "synth"]  # nothing to simulate
    for s in (s for s in steps if s.kind == "train"):
        assert "data=kitti" in s.args and f"data.root={tmp_path / 'kitti'}" in s.args and "scale=paper" in s.args
        assert not any("synthetic" in a for a in s.args)
    transfer = next(s for s in steps if s.name == "transfer/cam_few/seed0")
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


def _touch(p: Path, text: str = "{}") -> None:
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)


def test_a_study_without_its_checkpoints_retrains_only_what_a_pending_step_needs(tmp_path: Path) -> None:
    """study=real's chain sim -> fine-tuned, on files alone: a finished run whose checkpoint is gone is done once its
    evaluations and the runs started from it are; else it is trained again (the fine-tuning needs its weights)."""
    cfg = _cfg("study=real", f"out={tmp_path}", f"study.scene={tmp_path / 'scene'}", "study.seeds=[0]")
    runs, ev = tmp_path / "runs", tmp_path / "evals"

    def steps() -> dict[str, object]:
        return {s.name: s for s in plan(cfg)}

    st = steps()
    assert not st["3d_few_sim/seed0"].done() and not st["zero_shot/3d_few_sim/seed0"].done()
    _touch(runs / "3d_few_sim" / "seed0" / "metrics.json")
    _touch(runs / "3d_few_sim" / "seed0" / "checkpoints" / "last.ckpt")
    time.sleep(0.01)
    st = steps()
    assert st["3d_few_sim/seed0"].done() and not st["zero_shot/3d_few_sim/seed0"].done()
    _touch(ev / "zero_shot" / "3d_few_sim" / "seed0" / "eval.json")
    assert steps()["zero_shot/3d_few_sim/seed0"].done()
    (runs / "3d_few_sim" / "seed0" / "checkpoints" / "last.ckpt").unlink()  # the checkpoint gone, the fine-tuning not done:
    st = steps()
    assert not st["3d_few_sim/seed0"].done() and st["zero_shot/3d_few_sim/seed0"].done()  # train again, the score stays
    for f in ("metrics.json", "checkpoints/last.ckpt"):
        _touch(runs / "3d_few_ft" / "seed0" / f)
    time.sleep(0.01)
    _touch(ev / "real_only+fine_tuned" / "3d_few_ft" / "seed0" / "eval.json")
    st = steps()
    assert st["3d_few_sim/seed0"].done() and st["3d_few_ft/seed0"].done()  # nothing needs the simulated weights now
    (runs / "3d_few_ft" / "seed0" / "checkpoints" / "last.ckpt").unlink()
    assert steps()["3d_few_ft/seed0"].done() and steps()["real_only+fine_tuned/3d_few_ft/seed0"].done()
    (ev / "real_only+fine_tuned" / "3d_few_ft" / "seed0" / "eval.json").unlink()  # a score lost: both trained again
    st = steps()
    assert not st["3d_few_ft/seed0"].done() and not st["3d_few_sim/seed0"].done()


def _row(model: str, layers: int, m: float, seed: int = 0, ped: float = 0.0) -> dict:
    return {"model": model, "layers": layers, "seed": seed, "mAP": m, "ap": {"Car": m, "Pedestrian": ped, "Cyclist": 0.0}}


def test_findings_are_judged_by_paired_differences_over_seeds() -> None:
    """holds: mean paired difference > 2 standard errors; does not hold: < -2 SE; else inconclusive."""
    assert judge([0.05, 0.06, 0.04])["verdict"] == "holds"
    assert judge([-0.05, -0.06, -0.04])["verdict"] == "does not hold"
    assert judge([0.05, -0.03, 0.04])["verdict"] == "inconclusive"  # mean 0.02, SE 0.026
    assert judge([0.05])["verdict"] == "inconclusive" and judge([0.05])["n"] == 1  # one seed: no standard error
    j = judge([0.02, 0.04, 0.06])
    assert j["mean"] == pytest.approx(0.04) and j["std"] == pytest.approx(0.02) and j["n"] == 3
    rows = []
    for k, (cf, ca, tf, ta) in enumerate([(0.70, 0.60, 0.50, 0.55), (0.72, 0.61, 0.52, 0.50), (0.69, 0.60, 0.50, 0.52)]):
        rows += [_row("Cam_few", 64, 0.8, k), _row("Cam_few", 8, cf, k), _row("Cam_all", 64, 0.82, k), _row("Cam_all", 8, ca, k),
                 _row("3D_few", 64, 0.7, k), _row("3D_few", 8, tf, k), _row("3D_all", 64, 0.75, k), _row("3D_all", 8, ta, k)]
    found = findings({"presets": {"rows": rows, "classes": ["Car", "Pedestrian", "Cyclist"]}})
    few = next(f for f in found if f["finding"] == "few_beats_all")
    assert few["layers"] == 8 and few["effects"]["Cam"]["verdict"] == "holds" and few["effects"]["3D"]["verdict"] == "inconclusive"
    assert few["verdict"] == "holds for 1 of 2 families, does not hold for 0"
    assert few["effects"]["Cam"]["mean"] == pytest.approx((0.10 + 0.11 + 0.09) / 3)
    assert "Cam +10.0 ± 1.0 (n = 3, holds)" in few["text"]
    table = findings_table(found)
    assert "| _few beats _all (mAP, _few minus _all) | 8 | Cam | +10.0 ± 1.0 | 3 | holds |" in table
    assert "| _few beats _all (mAP, _few minus _all) | 8 | all 2 | | | **holds for 1 of 2 families, does not hold for 0** |" in table
    image = next(f for f in found if f["finding"] == "image_loses_least")  # Cam loses 10-22, 3D 20-25 points
    assert image["verdict"] == "holds" and "from 64 to 8 layers" in image["text"]
    merge = {"rows": [_row("Cam_few merge=softmax", 8, 0.5, k, ped=0.4 + 0.01 * k) for k in range(3)]
             + [_row("Cam_few merge=max", 8, 0.5, k, ped=0.2) for k in range(3)], "classes": ["Car", "Pedestrian", "Cyclist"]}
    soft = findings({"merge": merge})[0]
    assert soft["finding"] == "softmax_beats_max" and soft["verdict"] == "holds"
    assert soft["effects"]["all"]["mean"] == pytest.approx(0.21 / 2)  # Pedestrian +0.21, Cyclist 0: the small classes' mean
    merge["rows"] += [_row("Cam_few merge=softmax", 16, 0.5, k, ped=0.1) for k in range(3)]
    merge["rows"] += [_row("Cam_few merge=max", 16, 0.5, k, ped=0.3 - 0.01 * k) for k in range(3)]
    soft = {f["layers"]: f for f in findings({"merge": merge})}  # over all test layers (None), then at 16 and at 8
    assert sorted(soft, key=str) == [16, 8, None] and soft[8]["verdict"] == "holds" and soft[16]["verdict"] == "does not hold"
    assert soft[16]["effects"]["all"]["mean"] == pytest.approx(-0.19 / 2) and "at 16 test layers" in soft[16]["text"]
    assert soft[None]["effects"]["all"]["mean"] == pytest.approx((0.21 - 0.19) / 4) and soft[None]["verdict"] == "inconclusive"
    # The transfer set (unaltered clouds: layers None): _few vs _all per family, the same rule.
    rows = [_row(m, None, v + 0.01 * k, k) for k in range(3) for m, v in (("PP_few", 0.4), ("PP_all", 0.3), ("Cam_few", 0.2))]
    rows += [_row("Cam_all", None, 0.2 + 0.05 * (k - 1), k) for k in range(3)]
    transfer = findings({"transfer": {"rows": rows, "classes": ["Car", "Pedestrian", "Cyclist"]}})
    assert [f["finding"] for f in transfer] == ["few_beats_all_transfer"]
    assert transfer[0]["effects"]["PP"]["verdict"] == "holds" and transfer[0]["effects"]["Cam"]["verdict"] == "inconclusive"
    assert transfer[0]["verdict"] == "holds for 1 of 2 families, does not hold for 0"


def test_tables_show_mean_and_std_over_seeds() -> None:
    rows = [_row("Cam_few", 8, v, k) for k, v in enumerate((0.6, 0.7, 0.8))]
    rows += [_row("3D_all", 8, v, k) for k, v in enumerate((0.5, 0.5, 0.5))]
    agg = aggregate(rows, ["Car", "Pedestrian", "Cyclist"])
    assert [a["model"] for a in agg] == ["Cam_few", "3D_all"] and agg[0]["mAP"] == [0.6, 0.7, 0.8] and agg[0]["seeds"] == [0, 1, 2]
    table = markdown_table(agg, ["Car", "Pedestrian", "Cyclist"])
    assert "| layers | model | n | Car |" in table
    assert "| 8 | Cam_few | 3 | **70.0 ± 10.0** | 0.0 ± 0.0 | 0.0 ± 0.0 | **70.0 ± 10.0** |" in table
    assert "|  | 3D_all | 3 | 50.0 ± 0.0 |" in table
    single = markdown_table([_row("Cam_few", 8, 0.7), _row("Cam_all", 8, 0.6)], ["Car", "Pedestrian", "Cyclist"])
    assert "| 8 | Cam_few | **70.0** | 0.0 | 0.0 | **70.0** |" in single  # one value per cell: no n column


@pytest.mark.slow
def test_tiny_study_end_to_end_and_resumed(tmp_path: Path) -> None:
    out, report = tmp_path / "study", tmp_path / "report"
    real = Path(os.environ["RAGNO_REAL_DATA"]).resolve() if os.environ.get("RAGNO_REAL_DATA") else None
    args = ["study", "study=tiny", f"out={out}", f"report={report}", f"study.real.root={real if real else 'null'}"]
    assert main(args) == 0
    text = (report / "README.md").read_text()
    rows = group_rows(out, "presets")
    assert len(rows) == 8  # 2 models x 2 seeds x 2 layer counts, each model scored once
    per_seed = json.loads((report / "study.json").read_text())["per_seed"]["presets"]
    assert sorted((r["run"], r["seed"], r["layers"]) for r in per_seed) == sorted(
        (run, k, L) for run in ("3d_all", "cam_few") for k in (0, 1) for L in (64, 16))
    for run, model in (("3d_all", "3D_all"), ("cam_few", "Cam_few")):  # each table cell: mean ± std of the seeds' own rows
        cars = [r["ap"]["Car"] for r in per_seed if r["run"] == run and r["layers"] == 64]
        m, sd = sum(cars) / 2, abs(cars[0] - cars[1]) / 2 ** 0.5
        assert f"| {model} | 2 | {100 * m:.1f} ± {100 * sd:.1f}" in text or f"| {model} | 2 | **{100 * m:.1f} ± {100 * sd:.1f}**" in text
    assert (report / "presets.png").is_file() and "![" in text and "## The paper's findings, judged over the seeds" in text
    assert "twice its standard error" in text
    # the scale of every training as it ran (width 8, one epoch), its seeds and validation mAP over them
    cam = [json.loads((out / "runs" / "cam_few" / f"seed{k}" / "metrics.json").read_text())["metrics"]["val/mAP"] for k in (0, 1)]
    assert "| cam_few | Cam_few | rpn | 0.125 | 0.5 | 8 | 1 | 0.003 | one_cycle | 4 | 3 / 3 | 0, 1 | " in text
    assert f"{100 * sum(cam) / 2:.1f} ± {100 * abs(cam[0] - cam[1]) / 2 ** 0.5:.1f}" in text
    transfer = json.loads((out / "evals" / "transfer" / "cam_few" / "seed0" / "eval.json").read_text())
    assert transfer["data"] == "nuscenes" and transfer["camera_rows"] and "Per camera" in text
    times = json.loads((out / "times.json").read_text())
    steps = {"synth/transfer data", *(f"{kind}/{r}/seed{k}" for kind in ("train", "eval/presets", "eval/transfer")
                                      for r in ("cam_few", "3d_all") for k in (0, 1))}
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

    mtimes = {p: p.stat().st_mtime for p in [*out.glob("runs/*/seed*/checkpoints/last.ckpt"), *out.glob("real/fit/checkpoints/last.ckpt")]}
    assert len(mtimes) >= 4
    start = time.perf_counter()
    assert main(args) == 0
    assert time.perf_counter() - start < 30  # nothing redone
    assert {p: p.stat().st_mtime for p in mtimes} == mtimes
    # Carried to another machine without its checkpoints (what a commit of the study folder keeps): nothing
    # retrained, the same report.
    for p in mtimes:
        p.unlink()
    before = (report / "README.md").read_text()
    start = time.perf_counter()
    assert main(args) == 0
    assert time.perf_counter() - start < 30 and not any(p.exists() for p in mtimes)
    strip = lambda t: [line for line in t.splitlines() if "ragno " not in line and "minutes" not in line]  # noqa: E731
    assert strip((report / "README.md").read_text()) == strip(before)


def test_real_study_plan_trains_three_ways_and_fine_tunes_from_the_same_seed(tmp_path: Path) -> None:
    """study=real: zero-shot (simulated nuScenes), real only (keyframes 0-29) and fine-tuned (init= the
    zero-shot run of the same seed) for six presets over three seeds; each arm scored on its own data."""
    steps = plan(_cfg("study=real", f"out={tmp_path}", f"study.scene={tmp_path / 'scene'}"))
    train = {s.name: s for s in steps if s.kind == "train"}
    assert len(train) == 6 * 3 * 3
    sim, real, ft = (train["3d_few_sim/seed1"].args, train["3d_few_real/seed1"].args, train["3d_few_ft/seed1"].args)
    assert "data=synthetic_nuscenes" in sim and f"data.root={tmp_path / 'data' / 'synthetic'}" in sim
    for args in (real, ft):
        assert "data=nuscenes" in args and f"data.root={tmp_path / 'scene'}" in args
        assert "data.splits.train=[scene-0523:0-29]" in args and "data.splits.val=[scene-0523:30-39]" in args
        assert "scale=cpu" in args and "seed=1" in args
    assert f"init={tmp_path / 'runs' / '3d_few_sim' / 'seed1'}" in ft and not any(a.startswith("init=") for a in real)
    # the augmentations valid for each preset on few real frames: ground-truth sampling for the LiDAR-only ones
    for args in (real, ft, train["pp_all_real/seed0"].args):
        assert "augment=global" in args and "sampling=gt" in args
    cam = train["cam_few_ft/seed2"].args
    assert "augment=global" in cam and not any(a.startswith("sampling=") for a in cam)
    assert not any(a.startswith(("augment=", "sampling=")) for a in sim)
    names = [s.name for s in steps]
    assert names.index("3d_few_sim/seed1") < names.index("3d_few_ft/seed1")  # the pretraining comes first
    evals = {s.name: s for s in steps if s.kind == "eval"}
    assert {n.split("/")[0] for n in evals} == {"zero_shot", "real_only+fine_tuned"}  # the same data and options: one group
    assert "data.splits.val=[scene-0523:30-39]" in evals["real_only+fine_tuned/3d_few_ft/seed2"].args
    assert not any(a.startswith("data.splits") for a in evals["zero_shot/3d_few_sim/seed0"].args)  # all 40 keyframes
    assert len(evals) == 6 * 3 * 3
    assert not any(s.kind == "synth" for s in steps)  # no transfer set


def test_study_runs_refuse_an_init_that_comes_later(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"study.runs.a.init=b: no run of that name defined before it"):
        plan(_cfg("study=tiny", f"out={tmp_path}", "study.real.root=null", "+study.runs.a={overrides:['model=3d_all'],init:b}",
                  "+study.runs.b=['model=3d_all']"))


def test_comparisons_judge_named_run_differences_over_seeds() -> None:
    from ragno.tasks.study import comparisons

    cfg = _cfg("study=tiny", "+study.compare={ft:{text:'fine-tuned beats real only',a:[x_ft],b:[x_real],layers:[8],key:Car}}")
    rows = []
    for k, (a, b) in enumerate([(0.6, 0.4), (0.62, 0.41), (0.58, 0.43)]):
        rows += [{**_row("X", 8, 0.0, k), "run": "x_ft", "ap": {"Car": a}}, {**_row("X", 8, 0.0, k), "run": "x_real", "ap": {"Car": b}}]
    found = comparisons(cfg, {"real": {"rows": rows}})
    assert len(found) == 1 and found[0]["verdict"] == "holds" and found[0]["layers"] == 8
    assert any(line.startswith("| fine-tuned beats real only | 8 | x_ft - x_real |") for line in findings_table(found))
    assert found[0]["effects"]["x_ft - x_real"]["mean"] == pytest.approx((0.2 + 0.21 + 0.15) / 3)
    flipped = comparisons(_cfg("study=tiny", "+study.compare={ft:{a:[x_real],b:[x_ft],layers:[8],key:Car}}"), {"real": {"rows": rows}})
    assert flipped[0]["verdict"] == "does not hold"
    assert comparisons(_cfg("study=tiny", "+study.compare={ft:{a:[x_ft],b:[x_real],layers:[4],key:Car}}"), {"real": {"rows": rows}}) == []


def test_report_only_runs_nothing_and_reports_what_is_done(tmp_path: Path, capsys) -> None:
    out, report = tmp_path / "study", tmp_path / "report"
    args = ["study", "study=tiny", f"out={out}", f"report={report}", "study.real.root=null", "report_only=true"]
    assert main(args) == 0
    assert not (out / "runs").exists() and not (out / "data").exists()  # nothing trained, nothing simulated
    text = (report / "README.md").read_text()
    assert "- (no evaluation yet)" in text
    assert "report only; 0 of " in capsys.readouterr().out


def test_two_stage_study_plan_and_its_measures(tmp_path: Path) -> None:
    """study=two_stage: PP_rot and four refined presets over three seeds; one evaluation step per run and seed
    serves the three simulated measures (KITTI 3D, KITTI BEV, squares), the first stage and the real scene
    their own."""
    steps = plan(_cfg("study=two_stage", f"out={tmp_path}", f"study.scene={tmp_path / 'scene'}"))
    train = {s.name: s for s in steps if s.kind == "train"}
    assert len(train) == 5 * 3
    assert "refine=points" in train["cam_few_ref/seed2"].args and "model=pp_rot" in train["pp_rot/seed0"].args
    assert not any(a.startswith("refine=") for a in train["pp_rot/seed1"].args)
    evals = {s.name for s in steps if s.kind == "eval"}
    assert {n.split("/")[0] for n in evals} == {"kitti3d+kitti_bev+squares", "first_stage", "real_scene"}
    assert "eval.stage=rpn" in next(s for s in steps if s.name == "first_stage/3d_few_ref/seed1").args
    assert len(evals) == 5 * 3 + 4 * 3 + 5 * 3
    with pytest.raises(ConfigError, match="study.evals.kitti3d.measure must be one of"):
        plan(_cfg("study=two_stage", f"out={tmp_path}", "study.evals.kitti3d.measure=iou"))


def test_measures_and_comparisons_across_evaluations() -> None:
    from ragno.tasks.study import comparisons, measured

    classes = ("Car", "Pedestrian")
    k3d = {"ap": {"Car": {"moderate": {"r40": 0.5}}, "Pedestrian": {"moderate": {"r40": 0.25}}}, "mean": {"moderate": {"r40": 0.375}}}
    row = {"model": "X", "layers": 8, "seed": 0, "ap": {"Car": 0.9, "Pedestrian": 0.8}, "mAP": 0.85, "kitti3d": k3d, "nuscenes": None}
    assert measured(row, "paper", classes) is row
    got = measured(row, "kitti3d", classes)
    assert got["ap"] == {"Car": 0.5, "Pedestrian": 0.25} and got["mAP"] == 0.375 and row["ap"]["Car"] == 0.9
    assert measured(row, "nuscenes", classes) is None  # a row without boxes is left out of that measure
    nus = {"class_ap": {"Car": 0.3, "Pedestrian": 0.1}, "mAP": 0.2}
    assert measured({**row, "nuscenes": nus}, "nuscenes", classes)["ap"] == {"Car": 0.3, "Pedestrian": 0.1}
    # the same run in two evaluations: b_eval picks b's rows
    squares = {"rows": [{**_row("X", 8, m, k), "run": "3d_all_ref"} for k, m in enumerate([0.6, 0.62, 0.61])]}
    first = {"rows": [{**_row("X", 8, m, k), "run": "3d_all_ref"} for k, m in enumerate([0.5, 0.55, 0.52])]}
    cfg = _cfg("study=two_stage")
    found = [f for f in comparisons(cfg, {"squares": squares, "first_stage": first}) if f["finding"] == "boxes_keep_the_objects"]
    assert len(found) == 1 and found[0]["verdict"] == "holds" and found[0]["layers"] == 8
    assert found[0]["effects"]["3d_all_ref - 3d_all_ref"]["mean"] == pytest.approx((0.1 + 0.07 + 0.09) / 3)
    with pytest.raises(ConfigError, match="study.compare.c.eval=nope"):
        comparisons(_cfg("study=tiny", "+study.compare={c:{a:[x],b:[y],eval:nope,layers:[8]}}"), {})
