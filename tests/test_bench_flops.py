"""``ragno bench model``'s FLOPs, machine limits and per-component table (``ragno.bench.flops``):
counts equal the hand-computed ones, components add up to the network, fractions are FLOP/s over
the measured limit, and the command prints and writes them. No timed assertions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from torch import nn

from ragno.bench.flops import OUTSIDE, ComponentMeter, component_rows, count_flops, measure_limits, percent
from ragno.bench.model import run
from ragno.cli import main

# Small limit ops: the figures' consistency, not the machine's real limit.
LIMITS = ["bench.limit_matmul=64", "bench.limit_conv=[8,16,16]", "bench.limit_repeats=2"]
CAM3D = ["model=cam3d_few", "net.width=8", "voxel.cell=0.5", "bench.repeats=1", "bench.voxels=500",
         "bench.full=[64,96]", "bench.crop=[64,64]", "bench.layers=false", *LIMITS]
# As tests/test_pointpillars_bench.py: images of at least 128 px for scale=cpu's half-resolution image branch.
PP = ["model=pp_all", "net.width=8", "scale=cpu", "bench.repeats=1", "bench.voxels=300", "bench.full=[128,192]",
      "bench.crop=[128,128]", "bench.layers=false", *LIMITS]


def _compose(*overrides: str):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("bench_model", overrides=list(overrides))


class _Sampler(nn.Module):
    """A part the parent reads through a method, not a call (as R-AGNO-RPN's ``backbone.sample``)."""

    def __init__(self) -> None:
        super().__init__()
        self.proj = nn.Linear(6, 6, bias=False)

    def sample(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x) @ torch.ones(6, 2)  # a matmul of its own, outside any submodule


class _Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 5, 3, padding=1)
        self.fc = nn.Linear(5 * 8 * 10, 7)
        self.sampler = _Sampler()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.fc(torch.relu(self.conv(x)).flatten(1))  # [2, 7]
        z = y @ torch.ones(7, 6)  # the network's own glue: outside the components
        return self.sampler.sample(z)


def test_flops_of_known_modules_are_the_hand_computed_ones() -> None:
    x = torch.rand(2, 3, 8, 10)
    conv = nn.Conv2d(3, 5, 3, padding=1)
    assert count_flops(lambda: conv(x)) == 2 * (2 * 3 * 5 * 3 * 3 * 8 * 10)  # 2 Cin Cout k k H W per sample
    fc = nn.Linear(400, 7)
    assert count_flops(lambda: fc(torch.rand(6, 400))) == 2 * 400 * 7 * 6  # 2 in out N
    # Backward: the input's and the weight's gradients, each as many FLOPs as the forward.
    w = torch.rand(6, 400, requires_grad=True)
    assert count_flops(lambda: fc(w).sum().backward()) == 3 * (2 * 400 * 7 * 6)


def test_component_meter_charges_each_part_its_own_flops_exactly() -> None:
    net, x = _Toy(), torch.rand(2, 3, 8, 10)
    parts = {name: [m] for name, m in net.named_children()}
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter, ComponentMeter(parts, "cpu", counter) as meter:
        net(x)
    conv, fc, glue, sampler = 2 * (2 * 3 * 5 * 9 * 80), 2 * 400 * 7 * 2, 2 * 7 * 6 * 2, 2 * (6 * 6 + 6 * 2) * 2
    assert dict(meter.flops) == {"conv": conv, "fc": fc, OUTSIDE: glue, "sampler": sampler}
    assert meter.total_flops == counter.get_total_flops() == conv + fc + glue + sampler
    assert sum(meter.seconds.values()) == pytest.approx(meter.total_s)
    assert "sample" not in net.sampler.__dict__ and not meter._handles  # hooks and method wrapper removed

    limits = measure_limits("cpu", 32, (4, 8, 8), 1)
    r = component_rows(net, lambda: net(x), "cpu", 1, limits)
    rows = {row["name"]: row for row in r["rows"]}
    assert [row["name"] for row in r["rows"]] == ["conv", "fc", "sampler", OUTSIDE]
    assert rows["conv"]["parameters"] == sum(p.numel() for p in net.conv.parameters())
    assert sum(row["flops"] for row in r["rows"]) == r["total"]["flops"] == conv + fc + glue + sampler
    assert limits["conv"]["flops"] == 2 * 4 * 4 * 9 * 64 and limits["matmul"]["flops"] == 2 * 32**3


def test_rpn_components_add_up_to_the_forward_and_fractions_are_over_the_limit() -> None:
    r = run(_compose(*CAM3D))
    limit = r["limits"]["conv"]["flop_per_s"]
    assert r["limits"]["conv"]["flops"] == 2 * 8 * 8 * 9 * 16 * 16 and r["limits"]["statistic"] == "best"
    assert limit == r["limits"]["conv"]["flops"] / r["limits"]["conv"]["best_s"]
    f = r["flops"]
    assert 0 < f["forward_crop"]["flops"] and f["forward_full"]["flops"] < f["forward_backward_crop"]["flops"]
    for key, seconds in (("forward_crop", r["forward_crop_s"]), ("forward_backward_crop", r["forward_backward_crop_s"]),
                         ("forward_full", r["forward_full_s"])):
        assert f[key]["seconds"] == seconds and f[key]["flop_per_s"] == f[key]["flops"] / seconds
        assert f[key]["fraction_of_conv_limit"] == f[key]["flop_per_s"] / limit
    c = r["components"]
    rows = {row["name"]: row for row in c["rows"]}
    assert set(rows) <= {"backbone", "encoder", "fusion", "bev_core", "cls_head", "reg_head", OUTSIDE}
    assert {"backbone", "encoder", "fusion", "bev_core", "cls_head", "reg_head"} <= set(rows)
    # Every counted op of the forward is inside a component (the glue is sampling and indexing): exact.
    assert rows.get(OUTSIDE, {"flops": 0})["flops"] == 0
    assert sum(row["flops"] for row in c["rows"]) == c["total"]["flops"] == f["forward_full"]["flops"]
    assert sum(row["parameters"] for row in c["rows"]) == r["parameters"]
    assert sum(row["seconds"] for row in c["rows"]) == pytest.approx(c["total"]["seconds"])
    for row in [*c["rows"], c["total"]]:
        assert row["fraction_of_conv_limit"] == pytest.approx(row["flops"] / row["seconds"] / limit)


def test_the_command_prints_the_tables_and_writes_the_json(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "bench" / "model.json"
    assert main(["bench", "model", *PP, "compare=[cam_few]", f"bench.json={path}"]) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "warning" not in captured.err  # no training objective asked of a benchmark
    assert "Machine limits" in out and "of conv limit" in out and "by component" in out and "Full-frame inference" in out
    doc = json.loads(path.read_text())
    assert [p["preset"] for p in doc["presets"]] == ["PP_all", "Cam_few"]
    limit = doc["limits"]["conv"]["flop_per_s"]
    pp, cam = doc["presets"]
    rows = {row["name"]: row for row in pp["components"]["rows"]}
    assert {"encoder", "backbone", "cls_head", "box_head", OUTSIDE} == set(rows)  # the scatter runs between components
    assert rows[OUTSIDE]["flops"] == 0  # scatter and padding: no matmuls or convolutions
    assert sum(row["flops"] for row in rows.values()) == pp["flops"]["forward_full"]["flops"]
    for p in (pp, cam):
        for x in (*p["flops"].values(), *p["components"]["rows"], p["components"]["total"]):
            assert x["fraction_of_conv_limit"] == pytest.approx(x["flop_per_s"] / limit)
            assert percent(x["fraction_of_conv_limit"]) in out  # the printed fraction
    assert [r["fraction_of_conv_limit"] for r in doc["comparison"]] == [
        pp["flops"]["forward_full"]["fraction_of_conv_limit"], cam["flops"]["forward_full"]["fraction_of_conv_limit"]]


def test_flops_off_keeps_the_times_only() -> None:
    r = run(_compose(*CAM3D, "bench.flops=false"))
    assert "flops" not in r and "components" not in r and r["forward_full_s"] > 0
