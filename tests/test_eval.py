"""``ragno eval``: layer counts, model names, checkpoint loading errors, and end to end on synthetic
data with a checkpoint trained in the test (table == JSON == CSV == figure data; each row equals a
direct computation with the same stages), several checkpoints in one table, and real nuScenes per camera."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from conftest import tiny_data_overrides, train_tiny
from omegaconf import OmegaConf

from ragno.cli import main
from ragno.compose.inference import find_checkpoints, iter_proposals, load_model, loader, model_names
from ragno.compose.module import boxes_on_grid
from ragno.data.build import build_reader, build_targets, build_voxelizer, eval_stages
from ragno.data.pipeline import PipelineDataset
from ragno.data.trim import EvenLayers, EvenPoints
from ragno.errors import CheckpointError, ConfigError
from ragno.evaluation.metrics import BEVAveragePrecision
from ragno.tasks.evaluate import figure_data, resolve_layers


def test_layer_counts_auto_scale_the_papers_to_the_sensor() -> None:
    assert resolve_layers("auto", 64) == [64, 48, 32, 24, 16, 8]
    assert resolve_layers("auto", 32) == [32, 24, 16, 12, 8, 4]
    assert resolve_layers([64, 8], 64) == [64, 8]
    assert resolve_layers(16, 64) == [16]
    assert resolve_layers(None, 64) == [None]
    with pytest.raises(ConfigError, match="eval.layers=64 is not in \\[1, 32\\]"):
        resolve_layers([64], 32)
    with pytest.raises(ConfigError, match="integers"):
        resolve_layers(["x"], 64)


def _fake(preset: str, run: str, **choices: str):
    cfg = OmegaConf.create({g: {"name": choices.get(g, "a")} for g in ("backbone", "encoder", "fusion", "merge")})
    cfg.trim = {"_target_": "ragno.data.trim." + choices.get("trim", "LayerTrim")}
    from ragno.compose.inference import TrainedModel

    return TrainedModel(module=None, cfg=cfg, path=Path(f"/x/{run}/checkpoints/last.ckpt"), name=preset)


def test_models_of_one_preset_are_told_apart_by_their_choices() -> None:
    models = [
        _fake("Cam_few", "0", fusion="concat", merge="max"),
        _fake("Cam_few", "1", fusion="none", merge="max"),
        _fake("3D_all", "2"),
        _fake("Cam_few", "3", fusion="none", merge="max"),
    ]
    assert model_names(models) == [
        "Cam_few fusion=concat",
        "Cam_few fusion=none (1)",
        "3D_all",
        "Cam_few fusion=none (3)",
    ]
    assert model_names([_fake("A", "0", trim="UniformTrim"), _fake("A", "1")]) == ["A trim=uniform", "A trim=layers"]
    # Run directories that end alike (a study's runs/<run>/seed0): as far as they differ; or the tags given.
    same = [_fake("3D_all", "runs/3d_all/seed0"), _fake("3D_all", "runs/3d_all_crop/seed0"), _fake("PP_all", "runs/pp_all/seed0")]
    assert model_names(same) == ["3D_all (3d_all/seed0)", "3D_all (3d_all_crop/seed0)", "PP_all"]
    assert model_names(same, ["3d_all", "3d_all_crop", "pp_all"]) == ["3D_all (3d_all)", "3D_all (3d_all_crop)", "PP_all"]


def test_bad_checkpoints_are_clear_errors(tmp_path: Path, tiny_checkpoint: Path) -> None:
    with pytest.raises(CheckpointError, match="no such file"):
        find_checkpoints(str(tmp_path / "nothing"))
    with pytest.raises(CheckpointError, match="no checkpoints/last.ckpt"):
        find_checkpoints(str(tmp_path))
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_model(junk)
    # Weights that do not fit the network its config builds (another version of the code).
    ckpt = torch.load(tiny_checkpoint, map_location="cpu", weights_only=False)
    ckpt["ragno"]["config"]["net"]["width"] = 16
    other = tmp_path / "other.ckpt"
    torch.save(ckpt, other)
    with pytest.raises(CheckpointError, match="weights do not match the network its config builds"):
        load_model(other)
    ckpt["ragno"]["config"]["fusion"] = {"name": "nope", "_target_": "ragno.no_such_module.Fusion"}
    torch.save(ckpt, other)
    with pytest.raises(CheckpointError, match="does not build with this code"):
        load_model(other)


def _direct_row(ckpt: Path, cfg, layers: int | None, trim: str) -> tuple[dict[str, float], int, int]:
    """AP per class, detections and points of one layer count, computed without the eval task."""
    model = load_model(ckpt)
    reader = build_reader(cfg, "val")
    stage = None if layers is None else (EvenLayers(layers) if trim == "layers" else EvenPoints(layers))
    ds = PipelineDataset(reader, eval_stages(cfg, stage), build_voxelizer(model.cfg), build_targets(model.cfg), seed=0)
    metric = BEVAveragePrecision(classes=model.classes)
    points = 0
    for items, batch, props in iter_proposals(model, loader(ds)):
        metric.update(props, boxes_on_grid(batch.boxes, model.grid), batch.dontcare, batch.lidar_to_image)
        points += sum(int(it.sample.points.shape[0]) for it in items)
    r = metric.compute_result()
    return dict(zip(r.classes, r.ap.tolist())), int(r.num_det.sum()), points


def _same(a: float, b: float, abs: float = 1e-9) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, abs=abs)


CSV_ABS = 5e-7  # eval.csv writes AP with 6 decimals


@pytest.mark.slow
def test_eval_end_to_end_on_synthetic(tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    data = tiny_data_overrides(tiny_synthetic_root)
    rc = main(["eval", f"ckpt={tiny_checkpoint}", *data, "eval.layers=[64,16]", f"hydra.run.dir={out}"])
    assert rc == 0
    report = json.loads((out / "eval.json").read_text())
    rows = report["rows"]
    assert [r["layers"] for r in rows] == [64, 16] and {r["model"] for r in rows} == {"Cam_few"}
    assert (out / "eval.png").stat().st_size > 10_000

    # CSV == JSON, and the figure's data are the table's.
    with open(out / "eval.csv") as f:
        table = list(csv.DictReader(f))
    classes = report["classes"]
    for r, t in zip(rows, table):
        assert int(t["layers"]) == r["layers"] and t["model"] == r["model"]
        for c in classes:
            assert _same(float(t[c]), r["ap"][c], CSV_ABS)
        assert _same(float(t["mAP"]), r["mAP"], CSV_ABS)
    fig = figure_data([SimpleNamespace(**r) for r in rows], classes)
    for r in rows:
        for c in classes:
            assert _same(fig["Cam_few"][c][r["layers"]], r["ap"][c])

    # Each row is what the same stages give directly; 16 layers are a quarter of 64's points.
    from hydra import compose, initialize_config_module

    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("eval", overrides=[f"ckpt={tiny_checkpoint}", *data])
    for r in rows:
        ap, num_det, points = _direct_row(tiny_checkpoint, cfg, r["layers"], "layers")
        assert num_det == r["num_det"] and points == r["points"]
        for c in classes:
            assert _same(ap[c], r["ap"][c])
    assert 0.15 < rows[1]["points"] / rows[0]["points"] < 0.35


def test_eval_compiled_gives_the_eager_ap_and_reports_the_compile_time(
    tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    data = tiny_data_overrides(tiny_synthetic_root)
    rows = {}
    for mode, extra in (("eager", ["eval.channels_last=false"]), ("compiled", ["eval.compile=true", "eval.channels_last=true"])):
        out = tmp_path / mode
        capsys.readouterr()
        assert main(["eval", f"ckpt={tiny_checkpoint}", *data, "eval.layers=[64]", *extra, f"hydra.run.dir={out}"]) == 0
        printed = capsys.readouterr().out
        assert ("torch.compile: the first batch took" in printed) == (mode == "compiled")
        rows[mode] = json.loads((out / "eval.json").read_text())["rows"]
    (eager,), (compiled,) = rows["eager"], rows["compiled"]
    assert compiled["points"] == eager["points"]
    # Fused kernels round differently: near-equal scores of this one-epoch model may swap ranks.
    assert abs(compiled["mAP"] - eager["mAP"]) < 0.02


@pytest.mark.slow
def test_eval_compares_checkpoints_of_a_sweep_dir(tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    shutil.copytree(tiny_checkpoint.parent.parent, sweep / "0")
    train_tiny(tiny_synthetic_root, sweep / "1", "model=3d_all")
    out = tmp_path / "eval"
    rc = main([
        "eval", f"ckpt={sweep}", *tiny_data_overrides(tiny_synthetic_root), "eval.layers=[8]", "eval.trim=uniform",
        f"hydra.run.dir={out}",
    ])
    assert rc == 0
    rows = json.loads((out / "eval.json").read_text())["rows"]
    assert [r["model"] for r in rows] == ["Cam_few", "3D_all"]
    assert all(r["trim"] == "uniform" and r["layers"] == 8 for r in rows)
    assert rows[0]["points"] == rows[1]["points"]  # the same points for every model


def test_eval_of_a_missing_checkpoint_says_so(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc = main(["eval", f"ckpt={tmp_path / 'missing.ckpt'}", f"hydra.run.dir={tmp_path / 'e'}"])
    assert rc == 2
    assert "no such file or directory" in capsys.readouterr().err


def test_eval_stage_is_checked(tmp_path: Path, tiny_checkpoint: Path, capsys: pytest.CaptureFixture) -> None:
    rc = main(["eval", f"ckpt={tiny_checkpoint}", "eval.stage=rpn", f"hydra.run.dir={tmp_path / 'e'}"])
    err = capsys.readouterr().err
    assert rc == 2 and "eval.stage=rpn" in err and "has no second stage" in err
    rc = main(["eval", f"ckpt={tiny_checkpoint}", "eval.stage=first", f"hydra.run.dir={tmp_path / 'f'}"])
    assert rc == 2 and "eval.stage must be final or rpn" in capsys.readouterr().err


@pytest.mark.slow
def test_eval_on_real_nuscenes_per_camera(nuscenes_root: Path, tiny_checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    rc = main([
        "eval", f"ckpt={tiny_checkpoint}", "data=nuscenes", f"data.root={nuscenes_root}", "data.loader.num_workers=0",
        "eval.topk=40", "eval.layers=[32]", f"hydra.run.dir={out}",
    ])
    assert rc == 0
    report = json.loads((out / "eval.json").read_text())
    total, cams = report["rows"], report["camera_rows"]
    assert len(total) == 1 and total[0]["num_det"] == 40 * total[0]["frames"]
    assert {c["camera"] for c in cams} == set(OmegaConf.load(Path(__file__).parents[1] / "src/ragno/conf/data/nuscenes.yaml").cameras)
    assert sum(c["frames"] for c in cams) == total[0]["frames"]
    for c in report["classes"]:
        assert sum(r["num_gt"][c] for r in cams) == total[0]["num_gt"][c]
    assert (out / "eval_cameras.csv").is_file()


@pytest.mark.slow
def test_last_checkpoint_is_the_final_state(tiny_synthetic_root: Path, tmp_path: Path) -> None:
    """last.ckpt holds the last epoch even when validation mAP stops improving (an untrained model: 0)."""
    ckpt = train_tiny(tiny_synthetic_root, tmp_path / "run", "model=3d_all", "trainer.max_epochs=2")
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())["metrics"]
    assert state["global_step"] == metrics["global_step"] == 2  # 3 train frames: one batch of 4 per epoch
    assert state["epoch"] == 1


def test_eval_on_every_real_kitti_frame(kitti_root: Path, tiny_checkpoint: Path, tmp_path: Path) -> None:
    from factories import all_kitti_frames_split

    split = all_kitti_frames_split(kitti_root, tmp_path)
    frames = len(Path(split).read_text().split())
    out = tmp_path / "eval"
    rc = main(["eval", f"ckpt={tiny_checkpoint}", "data=kitti", f"data.root={kitti_root}", f"data.splits.val={split}",
               "data.loader.num_workers=0", "eval.layers=[64,8]", f"hydra.run.dir={out}"])
    assert rc == 0
    rows = json.loads((out / "eval.json").read_text())["rows"]
    assert [r["frames"] for r in rows] == [frames, frames] and rows[1]["points"] < rows[0]["points"]
    assert sum(rows[0]["num_gt"].values()) > 0  # the sample frames hold labelled objects on the grid
