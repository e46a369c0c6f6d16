"""Faults in long runs (issue 29), injected in real ``ragno train`` processes: divergence."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import tiny_data_overrides

from ragno.runtime.guard import divergence


def test_the_divergence_rule():
    ok = {"loss": 1.0, "cls": 0.6, "reg": 0.4}
    history = [1.0, 1.2, 0.9]
    assert divergence(ok, 3.0, history, 100.0) is None
    assert divergence({**ok, "reg": math.nan}, 3.0, history, 100.0) == "non-finite reg"
    assert divergence({**ok, "loss": math.inf, "cls": math.inf}, 3.0, history, 100.0) == "non-finite loss, cls"
    assert divergence(ok, math.inf, history, 100.0) == "non-finite gradient norm"
    assert divergence(ok, math.nan, history, 100.0, fp16=True) == "skipped"  # the scaler's skipped step
    assert divergence({**ok, "loss": 150.0}, 3.0, history, 100.0).startswith("loss 150 > 100 x the median 1 of the last 3")
    assert divergence({**ok, "loss": 90.0}, 3.0, history, 100.0) is None  # a spike within the factor
    assert divergence({**ok, "loss": 1e9}, 3.0, [], 100.0) is None  # before the warm-up: no level yet
    assert divergence({**ok, "loss": 1e9}, 3.0, history, None) is None  # factor=null: only the non-finite checks


def _train(data_root: Path, run: Path, *extra: str) -> subprocess.CompletedProcess:
    """``ragno train`` in its own process (the issue's run, shrunk: lr 1000 and no clipping)."""
    args = ["train", *tiny_data_overrides(data_root, frames=12), "model=3d_all", "net.width=8", "trainer.max_epochs=2",
            "optim.lr=1000", "trainer.gradient_clip_val=null", "trainer.enable_progress_bar=false",
            "trainer.enable_model_summary=false", f"hydra.run.dir={run}", *extra]  # fmt: skip
    return subprocess.run([sys.executable, "-m", "ragno.cli", *args], capture_output=True, text=True, timeout=600)


def _finite(ckpt: Path) -> bool:
    state = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    return all(bool(torch.isfinite(v).all()) for v in state.values() if v.is_floating_point())


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["32", "bf16-mixed"])
def test_a_diverged_run_stops_with_one_line_and_keeps_no_diverged_weights(tiny_synthetic_root: Path, tmp_path: Path, precision):
    run = tmp_path / "run"
    done = _train(tiny_synthetic_root, run, f"trainer.precision={precision}")
    assert done.returncode == 3, done.stderr[-2000:]
    errors = [ln for ln in done.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in done.stderr
    assert errors[0].startswith("error: training diverged at step ") and "the step was not taken" in errors[0]
    assert "no checkpoint was written before it" in errors[0]
    assert not (run / "metrics.json").exists()  # no results table of zeros
    assert not any(_finite(p) is False for p in (run / "checkpoints").glob("*.ckpt"))


@pytest.mark.slow
def test_divergence_names_the_last_good_checkpoint_and_resume_starts_from_it(tiny_synthetic_root: Path, tmp_path: Path):
    run = tmp_path / "run"
    done = _train(tiny_synthetic_root, run, "checkpoint_every_n_steps=1")
    assert done.returncode == 3, done.stderr[-2000:]
    (line,) = [ln for ln in done.stderr.splitlines() if ln.startswith("error:")]
    last = run / "checkpoints" / "last.ckpt"
    step = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
    assert f"diverged at step {step} " in line and f"the last good checkpoint is {last} (step {step}), untouched" in line
    assert _finite(last)
    # the same command resumed: it starts from that checkpoint (the same step), not from step 0
    again = _train(tiny_synthetic_root, run, "checkpoint_every_n_steps=1", "ckpt_path=last")
    assert again.returncode == 3 and f"diverged at step {step} " in again.stderr
    # guard=null: the old behaviour (the run ends, whatever its loss)
    free = _train(tiny_synthetic_root, tmp_path / "free", "guard=null", "trainer.max_epochs=1")
    assert free.returncode == 0, free.stderr[-2000:]


def _tiny_run(data_root: Path, run: Path, *extra: str) -> subprocess.CompletedProcess:
    args = ["train", *tiny_data_overrides(data_root), "model=3d_all", "net.width=8", "trainer.max_epochs=1",
            "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false", f"hydra.run.dir={run}", *extra]  # fmt: skip
    return subprocess.run([sys.executable, "-m", "ragno.cli", *args], capture_output=True, text=True, timeout=600)


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["truncated", "not a checkpoint"])
def test_a_damaged_last_checkpoint_is_named_with_the_newest_intact_one(tiny_synthetic_root: Path, tmp_path: Path, damage):
    run = tmp_path / "run"
    assert _tiny_run(tiny_synthetic_root, run).returncode == 0
    last, best = run / "checkpoints" / "last.ckpt", run / "checkpoints" / "best.ckpt"
    step = torch.load(best, map_location="cpu", weights_only=False)["global_step"]
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"this is not a checkpoint\n" * 10)
    done = _tiny_run(tiny_synthetic_root, run, "ckpt_path=last")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    (line,) = [ln for ln in done.stderr.splitlines() if ln.startswith("error:")]
    assert f"ckpt_path=last ({last}): {last} is not a readable checkpoint" in line
    assert f"the newest intact one beside it is {best} (step {step}): resume from it with ckpt_path={best}" in line
    # the suggested override resumes (the same recipe: a longer one-cycle schedule is a new run, init=)
    again = _tiny_run(tiny_synthetic_root, run, f"ckpt_path={best}")
    assert again.returncode == 0, again.stderr[-2000:]


def test_checkpoint_damage_is_told_from_the_archive():
    import io
    import zipfile

    from ragno.tasks.train import damage

    buf = io.BytesIO()
    torch.save({"a": torch.ones(3)}, buf)
    good = buf.getvalue()
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.ckpt"
        p.write_bytes(good)
        assert damage(p) is None
        p.write_bytes(good[:-100])
        assert damage(p).startswith("not a readable checkpoint")
        with zipfile.ZipFile(p, "w") as z:  # a zip, but not torch's
            z.writestr("readme.txt", "hello")
        assert damage(p) == "not a torch checkpoint (no data.pkl in the archive)"
        flipped = bytearray(good)
        at = good.find(b"PK\x03\x04", 100) - 20  # inside a member's data, before the next header
        flipped[at] ^= 0xFF
        p.write_bytes(bytes(flipped))
        assert damage(p) is not None
