"""PointPillars trains, evaluates and compares with R-AGNO-RPN through the ``ragno`` commands.

* A short synthetic training run beats a fixed AP floor that the same network untrained fails.
  The run: model=pp_all at CPU scale as shipped (0.25 m pillars, width 16, lr 2e-3, x0.8 per epoch)
  on 48 tiny synthetic frames (36 train / 12 val), 8 epochs, one CPU thread: ~40 s. Measured over
  seeds 0, 1, 2: Car AP 0.70, 0.74, 0.62 and mAP 0.24, 0.25, 0.21 trained; untrained Car AP 0.00,
  0.01, 0.02 and mAP <= 0.007. The floor (Car AP >= 0.3, mAP >= 0.1) leaves a wide margin on both sides.
  (One thread: on a loaded 2-core machine two OpenMP threads made each step ~30x slower.)
* ``ragno eval ckpt=[pp, cam]`` puts a PP checkpoint and an R-AGNO one in one table and figure.
"""

from __future__ import annotations

import json
from pathlib import Path

import lightning as L
import pytest
import torch
from conftest import tiny_data_overrides, train_tiny
from hydra import compose, initialize_config_module

from ragno.compose.build import build_module
from ragno.cli import main
from ragno.data.build import build_datamodule

CAR_FLOOR, MAP_FLOOR = 0.3, 0.1
RUN = ["model=pp_all", "trainer.max_epochs=8", "trainer.check_val_every_n_epoch=8"]


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.slow
def test_short_synthetic_training_beats_the_ap_floor(tmp_path: Path, one_thread: None) -> None:
    data = [*tiny_data_overrides(tmp_path / "data", frames=48), "data.val_fraction=0.25"]
    run = tmp_path / "run"
    rc = main(["train", *data, *RUN, "trainer.enable_model_summary=false", "trainer.enable_progress_bar=false", f"hydra.run.dir={run}"])
    assert rc == 0
    metrics = json.loads((run / "metrics.json").read_text())["metrics"]
    # The same network and validation, untrained: below the floor.
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("train", overrides=[*data, *RUN])
    L.seed_everything(0)
    module = build_module(cfg)
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
    untrained = trainer.validate(module, datamodule=build_datamodule(cfg), verbose=False)[0]
    assert untrained["val/AP/Car"] < CAR_FLOOR and untrained["val/mAP"] < MAP_FLOOR, untrained
    assert metrics["val/AP/Car"] >= CAR_FLOOR and metrics["val/mAP"] >= MAP_FLOOR, metrics


@pytest.fixture(scope="module")
def pp_checkpoint(tiny_synthetic_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A PP_all checkpoint trained for one epoch on the tiny synthetic dataset."""
    return train_tiny(tiny_synthetic_root, tmp_path_factory.mktemp("pp_run") / "pp_all", "model=pp_all")


@pytest.mark.slow
def test_eval_puts_pointpillars_and_r_agno_in_one_table(
    tiny_synthetic_root: Path, tiny_checkpoint: Path, pp_checkpoint: Path, tmp_path: Path
) -> None:
    pp = pp_checkpoint
    out = tmp_path / "eval"
    rc = main(["eval", f"ckpt=[{pp},{tiny_checkpoint}]", *tiny_data_overrides(tiny_synthetic_root), "eval.layers=[64,16]",
               f"hydra.run.dir={out}"])
    assert rc == 0
    report = json.loads((out / "eval.json").read_text())
    rows = report["rows"]
    assert {(r["model"], r["layers"]) for r in rows} == {(m, n) for m in ("PP_all", "Cam_few") for n in (64, 16)}
    # Both see the same points at each layer count; at most top_k = 20 proposals per frame each
    # (PP: what NMS leaves of its 1000 best anchors).
    for n in (64, 16):
        pair = [r for r in rows if r["layers"] == n]
        assert pair[0]["points"] == pair[1]["points"] and all(r["frames"] <= r["num_det"] <= 20 * r["frames"] for r in pair)
    assert (out / "eval.png").stat().st_size > 10_000
    assert "PP_all" in (out / "eval.csv").read_text()


@pytest.mark.slow
def test_eval_of_pointpillars_on_real_nuscenes(nuscenes_root: Path, pp_checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    rc = main([
        "eval", f"ckpt={pp_checkpoint}", "data=nuscenes", f"data.root={nuscenes_root}", "data.loader.num_workers=0",
        "eval.topk=40", "eval.layers=[32]", "eval.trim=uniform", f"hydra.run.dir={out}",
    ])
    assert rc == 0
    report = json.loads((out / "eval.json").read_text())
    total = report["rows"]
    assert len(total) == 1 and total[0]["model"] == "PP_all" and total[0]["frames"] > 0
    assert 0 < total[0]["num_det"] <= 40 * total[0]["frames"]
    assert sum(c["frames"] for c in report["camera_rows"]) == total[0]["frames"]
