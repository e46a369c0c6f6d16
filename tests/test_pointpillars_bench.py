"""``ragno bench model`` with the PointPillars presets: the paper's pillars by default, layer shapes,
parameters, and the side-by-side comparison with another preset (``compare=[cam_few]``)."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_module

from ragno.bench.model import compare_overrides, run, run_from_config
from ragno.compose.build import build_network
from ragno.cli import main

# Images of at least 128 px: scale=cpu halves them for the image branch, whose stride-32 stage needs > 1 cell in training.
SMALL = ["net.width=8", "scale=cpu", "bench.repeats=1", "bench.voxels=300", "bench.full=[128,192]", "bench.crop=[128,128]"]


def _compose(*overrides: str):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("bench_model", overrides=list(overrides))


def test_bench_defaults_to_the_papers_pillars() -> None:
    cfg = _compose("model=pp_all")
    assert cfg.voxel.cell == 0.16 and tuple(cfg.voxel.x_range) == (0.0, 49.92) and cfg.net.width == 64
    assert _compose().voxel.cell == 0.0625  # R-AGNO-RPN's 800 x 800 grid, as before


def test_bench_reports_layers_and_parameters() -> None:
    cfg = _compose("model=pp_all", *SMALL)
    r = run(cfg)
    assert r["preset"] == "PP_all" and r["grid"] == [200, 200] and r["cell"] == 0.25
    assert r["parameters"] == sum(p.numel() for p in build_network(cfg).parameters())
    assert set(r["parameters_by_part"]) == {"encoder", "backbone", "cls_head", "box_head"}
    layers = {row["name"]: row for row in r["layers"]}
    assert layers["(network)"]["parameters"] == r["parameters"]
    assert layers["encoder"]["output"] == "[300, 8]"
    # Blocks at strides 2, 4, 8 of the 200 x 200 pillars (8, 16, 32 channels), upsampled to 16 each at stride 2.
    assert [layers[f"backbone.blocks.{i}"]["output"] for i in range(3)] == ["[1, 8, 100, 100]", "[1, 16, 50, 50]", "[1, 32, 25, 25]"]
    assert all(layers[f"backbone.deblocks.{i}"]["output"] == "[1, 16, 100, 100]" for i in range(3))
    assert layers["cls_head"]["output"] == "[1, 3, 100, 100]" and layers["box_head"]["output"] == "[1, 9, 100, 100]"
    assert r["forward_full_s"] > 0 and r["forward_backward_crop_s"] > 0


def test_compare_times_both_presets_with_their_ratio(capsys: pytest.CaptureFixture) -> None:
    overrides = ["model=pp_all", *SMALL, "compare=[cam_few]"]
    assert compare_overrides(overrides, "cam_few") == [*SMALL, "model=cam_few", "compare=null"]
    r = run_from_config(_compose(*overrides), overrides=overrides)
    rows = r["comparison"]
    assert [row["preset"] for row in rows] == ["PP_all", "Cam_few"]
    assert rows[0]["ratio"] == 1.0
    assert rows[1]["ratio"] == pytest.approx(rows[1]["forward_full_s"] / rows[0]["forward_full_s"])
    cell = _compose(*SMALL, "model=cam_few").voxel.cell  # R-AGNO's grid at the same scale
    assert rows[1]["grid"] == [round(50 / cell)] * 2 and rows[1]["parameters"] > 0
    out = capsys.readouterr().out
    assert "time / PP_all" in out and "Cam_few" in out


def test_compare_through_the_command_line(capsys: pytest.CaptureFixture) -> None:
    assert main(["bench", "model", "model=pp_all", *SMALL, "compare=[cam_few]", "bench.layers=false"]) == 0
    out = capsys.readouterr().out
    assert "Full-frame inference" in out and "PP_all" in out and "Cam_few" in out
