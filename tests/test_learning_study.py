"""``ragno study study=learning_tiny``: arms x seeds trained, evaluated, diagnosed, reported; a rerun redoes nothing."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

from ragno.errors import ConfigError
from ragno.tasks import learning


def _cfg(out: Path, report: Path, *extra: str):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("study", overrides=["study=learning_tiny", f"out={out}", f"report={report}", *extra])


def test_plan_expands_arms_into_seeds(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path / "o", tmp_path / "r")
    steps = learning.plan(cfg)
    names = [(s.kind, s.name) for s in steps]
    assert names == [("train", "base/seed0"), ("train", "base/seed1"), ("eval", "base"), ("diagnose", "base"),
                     ("train", "log/seed0"), ("eval", "log"), ("eval", "base_val4")]
    train = {s.name: s for s in steps if s.kind == "train"}
    assert "seed=1" in train["base/seed1"].args and "net.size=log" in train["log/seed0"].args
    assert train["base/seed1"].out == (tmp_path / "o").resolve() / "runs" / "base" / "seed1"
    ev = next(s for s in steps if s.kind == "eval" and s.name == "base")
    assert "eval.layers=[64,16]" in ev.args and any("seed0" in a and "seed1" in a for a in ev.args if a.startswith("ckpt="))
    bad = _cfg(tmp_path / "o", tmp_path / "r", "study.questions.size.arms=[base,nope]")
    with pytest.raises(ConfigError, match="nope"):
        learning.plan(bad)


def test_an_arm_evaluating_another_arms_runs_on_other_data(tmp_path: Path) -> None:
    """runs_of: the other arm's checkpoints (its seeds), eval_data instead of the study's data, no trainings."""
    steps = learning.plan(_cfg(tmp_path / "o", tmp_path / "r"))
    ev = {s.name: s for s in steps if s.kind == "eval"}
    ckpts = [a for a in ev["base_val4"].args if a.startswith("ckpt=")]
    assert ckpts == [a for a in ev["base"].args if a.startswith("ckpt=")] and "runs/base/seed1" in ckpts[0]
    assert "data.frames=8" in ev["base_val4"].args and "data.frames=6" not in ev["base_val4"].args
    assert any(a.startswith("data.root=") for a in ev["base_val4"].args)  # the study's own synthetic cache
    assert not any(s.name.startswith("base_val4") for s in steps if s.kind == "train")
    assert learning.arms(_cfg(tmp_path / "o", tmp_path / "r"))["base_val4"]["seeds"] == [0, 1]
    for src in ("nope", "base_val4"):  # an unknown arm; an arm that itself borrows its runs
        with pytest.raises(ConfigError, match=f"runs_of={src}"):
            learning.arms(_cfg(tmp_path / "o", tmp_path / "r", f"+study.arms.again.runs_of={src}"))


def test_only_selects_arms_seeds_and_prefixes() -> None:
    """study.only: an arm's name picks its steps and no arm that merely starts with it."""
    assert learning.selected("3d_all/seed1", "3d_all") and learning.selected("3d_all", "3d_all")
    assert not learning.selected("3d_all_legacy/seed0", "3d_all") and not learning.selected("3d_all_legacy", "3d_all")
    assert learning.selected("3d_all/seed0", "3d_all/seed0") and not learning.selected("3d_all/seed1", "3d_all/seed0")
    assert not learning.selected("3d_all", "3d_all/seed0")  # one training, not the arm's evaluation
    assert learning.selected("3d_all_legacy_lr1e-3/seed0", "3d_all_legacy*") and not learning.selected("3d_all/seed0", "3d_all_legacy*")


def test_mean_std_and_format() -> None:
    m, s, n = learning.mean_std([0.2, 0.4, None, float("nan")])
    assert n == 2 and m == pytest.approx(0.3) and s == pytest.approx(0.1414213, abs=1e-6)
    assert learning.fmt([0.2, 0.4]) == "30.0 ± 14.1"
    assert learning.fmt([0.25]) == "25.0" and learning.fmt([]) == "-"


@pytest.mark.slow
def test_tiny_learning_study_end_to_end(tmp_path: Path) -> None:
    out, report = tmp_path / "out", tmp_path / "report"
    cmd = [sys.executable, "-m", "ragno.cli", "study", "study=learning_tiny", f"out={out}", f"report={report}"]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=900)
    text = (report / "learning.md").read_text()
    assert "## Side code: linear vs log" in text and (report / "learning_curves.png").is_file()
    data = json.loads((report / "learning.json").read_text())
    base = data["results"]["base"]
    assert base["seeds"] == [0, 1] and data["results"]["log"]["seeds"] == [0]
    # The table's mean over seeds is the mean of the two runs' own eval rows.
    ev = json.loads((out / "evals" / "base" / "eval.json").read_text())
    maps = [r["mAP"] for r in ev["rows"] if r["layers"] == 64]
    assert len(maps) == 2
    assert learning.fmt(base["layers"]["64"]["mAP"]) == learning.fmt(maps)
    assert "| base | `model=3d_all` | 2 |" in text and "| log | `model=3d_all net.size=log` | 1 |" in text
    assert (out / "diagnose" / "base" / "diagnose.json").is_file() and "## Diagnoses" in text
    other = json.loads((out / "evals" / "base_val4" / "eval.json").read_text())  # base's checkpoints, 4 other frames
    assert {r["frames"] for r in other["rows"]} == {4} and {r["frames"] for r in ev["rows"]} == {3}
    assert data["results"]["base_val4"]["seeds"] == [0, 1] and "| base_val4 | `model=3d_all` | 2 |" in text
    times = json.loads((out / "times.json").read_text())
    assert {"train/base/seed0", "train/base/seed1", "train/log/seed0", "eval/base", "eval/log", "diagnose/base",
            "eval/base_val4"} <= set(times)
    assert not any(k.startswith("train/base_val4") for k in times)
    # A rerun trains nothing again.
    mtimes = {p: p.stat().st_mtime for p in out.glob("runs/*/*/metrics.json")}
    res = subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=300)
    assert "running" not in res.stdout
    assert {p: p.stat().st_mtime for p in out.glob("runs/*/*/metrics.json")} == mtimes
