"""``ragno bench model`` on a tiny network: figures are produced and consistent."""

from __future__ import annotations

from hydra import compose, initialize_config_module

from ragno.bench.model import random_batch, run
from ragno.compose.build import build_network
from ragno.data.build import grid_from_config


def test_bench_model_reports_parameters_and_times():
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("bench_model", overrides=["model=cam3d_few", "net.width=8", "voxel.cell=0.5", "bench.repeats=1",
                                                "bench.voxels=500", "bench.full=[64,96]", "bench.crop=[64,64]",
                                                "bench.limit_matmul=64", "bench.limit_conv=[8,16,16]"])
    assert cfg.bench.threads == 1
    r = run(cfg)
    assert r["parameters"] == sum(p.numel() for p in build_network(cfg).parameters())
    assert set(r["parameters_by_part"]) >= {"backbone", "encoder", "fusion", "cls_head", "reg_head"}
    assert r["forward_crop_s"] > 0 and r["forward_backward_crop_s"] > 0 and r["full_frames_per_s"] > 0
    assert r["grid"] == [100, 100]
    # FLOPs and the machine's limit on by default (tests/test_bench_flops.py checks them).
    assert r["flops"]["forward_full"]["flops"] > 0 and r["limits"]["conv"]["flop_per_s"] > 0
    assert r["components"]["total"]["flops"] == r["flops"]["forward_full"]["flops"]


def test_bench_model_defaults_to_the_paper_scale():
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("bench_model")
    assert cfg.voxel.cell == 0.0625 and cfg.net.width == 64 and tuple(cfg.bench.full) == (375, 1242)
    grid = grid_from_config(cfg)
    b = random_batch(grid, (16, 24), 300, 3, "cpu")
    assert b.voxel_features.shape == (300, 15) and b.voxel_coords[:, 1:].unique(dim=0).shape[0] == 300
    assert bool((b.main_pixels[:, 0] < 24).all() and (b.main_pixels[:, 1] < 16).all())


def test_bench_model_compile_reports_compile_times_and_counts_the_same_flops(monkeypatch):
    """bench.compile=true: the dense stages are compiled (recorded here instead: a real compile of the
    training step takes minutes on a CPU, tests/test_predict.py and tests/test_eval.py compile for real),
    the first calls' extra seconds are reported, and the FLOPs are the eager network's."""
    import torch

    from ragno.runtime.speed import dense_modules

    compiled = []
    monkeypatch.setattr(torch.nn.Module, "compile", lambda self, *a, **k: compiled.append(self))
    overrides = ["model=3d_all", "net.width=8", "voxel.cell=0.5", "bench.repeats=1", "bench.voxels=300", "bench.full=[32,48]",
                 "bench.crop=[32,32]", "bench.limit_matmul=32", "bench.limit_conv=[4,8,8]"]
    with initialize_config_module("ragno.conf", version_base="1.3"):
        eager_cfg = compose("bench_model", overrides=overrides)
        cfg = compose("bench_model", overrides=[*overrides, "bench.compile=true"])
    eager, r = run(eager_cfg), run(cfg)
    assert [type(m) for m in compiled] == [type(m) for m in dense_modules(build_network(cfg))] and compiled
    assert set(r["compile_s"]) == {"forward_full", "forward_backward_crop"} and min(r["compile_s"].values()) >= 0
    assert "compile_s" not in eager and "components" in eager and "components" not in r
    for k in ("forward_crop", "forward_backward_crop", "forward_full"):
        assert r["flops"][k]["flops"] == eager["flops"][k]["flops"]


def test_bench_model_times_a_second_stage_as_its_own_component():
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("bench_model", overrides=["model=3d_all", "refine=points", "refine.width=16", "refine.num_points=32",
                                                "net.width=8", "voxel.cell=0.5", "bench.repeats=1", "bench.voxels=500",
                                                "bench.full=[64,96]", "bench.crop=[64,64]", "bench.limit_matmul=64",
                                                "bench.limit_conv=[8,16,16]"])  # fmt: skip
    r = run(cfg)
    assert set(r["parameters_by_part"]) == {"rpn", "refiner"} and r["parameters_by_part"]["refiner"] > 0
    rows = {row["name"]: row for row in r["components"]["rows"]}
    assert rows["refiner"]["seconds"] > 0 and rows["rpn"]["seconds"] > 0  # the stage's share of a full frame
    assert rows["refiner"]["parameters"] == r["parameters_by_part"]["refiner"]
    batch = random_batch(grid_from_config(cfg), (16, 16), 500, 3, "cpu")
    assert batch.points.shape[0] == int(batch.voxel_num_points.sum()) and (batch.point_sample == 0).all()
