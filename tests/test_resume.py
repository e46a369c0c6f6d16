"""Exact resume after a crash: real ``ragno train`` processes killed with SIGKILL (the whole process
group, DataLoader workers too) at an epoch boundary and mid-epoch, with 0 and 2 loader workers, then
resumed with the same command; the resumed run must equal an uninterrupted one value for value
(``metrics.json``) and weight for weight. The data order and every training sample's randomness
depend on (seed, epoch, index) only (``ragno.data.sampler``), so one uninterrupted run with 0
workers is the reference for all of them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import tiny_data_overrides

from factories import group_rows

FRAMES = 16  # 8 train frames: 4 steps of 2 per epoch
STEPS_PER_EPOCH = 4
EPOCHS = 3


def command(data_root: Path, run: Path, workers: int, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "ragno.cli", "train", *tiny_data_overrides(data_root, frames=FRAMES),
        "model=3d_all", "scale=cpu", "net.width=8", "seed=3", f"trainer.max_epochs={EPOCHS}",
        "data.loader.batch_size=2", f"data.loader.num_workers={workers}", "threads=1",
        "trainer.enable_model_summary=false", "trainer.enable_progress_bar=false",
        f"hydra.run.dir={run}", "ckpt_path=last", *extra,
    ]


def run_to_end(cmd: list[str]) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]


def step_of(ckpt: Path) -> int | None:
    try:
        return int(torch.load(ckpt, map_location="cpu", weights_only=False)["global_step"])
    except Exception:  # not there yet
        return None


def kill_when(cmd: list[str], ckpt: Path, wanted, env: dict[str, str] | None = None, timeout: float = 600) -> int:
    """Start ``cmd``; as soon as ``ckpt`` holds a step that ``wanted(step)`` accepts, SIGKILL the
    process group (frozen with SIGSTOP while the checkpoint is checked, so it cannot move on).
    Returns the step the run was killed after."""
    log = ckpt.parent.parent / "killed_run.stderr"
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("wb") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True, env=env)
    seen, start = None, time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - start < timeout:
            mtime = ckpt.stat().st_mtime_ns if ckpt.is_file() else None
            if mtime is not None and mtime != seen:
                os.killpg(proc.pid, signal.SIGSTOP)
                step = step_of(ckpt)
                seen = ckpt.stat().st_mtime_ns
                if step is not None and wanted(step):
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                    return step
                os.killpg(proc.pid, signal.SIGCONT)
            time.sleep(0.02)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    raise AssertionError(f"the run ended (or timed out) before it could be killed: {log.read_text()[-2000:]}")


def final(run: Path) -> tuple[dict, dict]:
    metrics = json.loads((run / "metrics.json").read_text())["metrics"]
    weights = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    return metrics, weights


@pytest.fixture(scope="module")
def reference(tiny_synthetic_root: Path, tmp_path_factory) -> tuple[dict, dict]:
    run = tmp_path_factory.mktemp("resume") / "uninterrupted"
    run_to_end(command(tiny_synthetic_root, run, 0))
    return final(run)


def assert_same_run(got: tuple[dict, dict], reference: tuple[dict, dict]) -> None:
    metrics, weights = got
    ref_metrics, ref_weights = reference
    assert metrics["global_step"] == EPOCHS * STEPS_PER_EPOCH
    assert metrics == ref_metrics  # value for value: losses, AP, learning rate, gradient norms
    assert weights.keys() == ref_weights.keys()
    for k in weights:
        assert torch.equal(weights[k], ref_weights[k]), k


@pytest.mark.slow
def test_a_second_uninterrupted_run_with_workers_is_the_same(reference, tiny_synthetic_root: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    run_to_end(command(tiny_synthetic_root, run, 2))
    assert_same_run(final(run), reference)


@pytest.mark.slow
@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("where", ["epoch_boundary", "mid_epoch"])
def test_a_run_killed_and_resumed_equals_the_uninterrupted_one(
    reference, tiny_synthetic_root: Path, tmp_path: Path, where: str, workers: int
) -> None:
    run = tmp_path / "run"
    if where == "epoch_boundary":  # last.ckpt is written at the end of each epoch only
        cmd = command(tiny_synthetic_root, run, workers)
        wanted = lambda step: step == STEPS_PER_EPOCH  # noqa: E731
    else:  # last.ckpt refreshed every step too; killed after step 2 or 3 of the second epoch
        cmd = command(tiny_synthetic_root, run, workers, "checkpoint_every_n_steps=1")
        wanted = lambda step: step in (STEPS_PER_EPOCH + 2, STEPS_PER_EPOCH + 3)  # noqa: E731
    killed_at = kill_when(cmd, run / "checkpoints" / "last.ckpt", wanted)
    assert wanted(killed_at)
    assert not (run / "metrics.json").exists()  # it was killed, not finished
    run_to_end(cmd)  # the same command again continues from last.ckpt
    assert_same_run(final(run), reference)


@pytest.mark.slow
def test_ddp_run_killed_mid_epoch_resumes_at_its_step_with_each_ranks_data(tiny_synthetic_root: Path, tmp_path: Path) -> None:
    """Two gloo processes on CPU, 2 frames per rank and step (2 steps per epoch): killed after the
    third step (mid-epoch), resumed, equal to the uninterrupted DDP run. The all-reduced gradients
    depend on both ranks' batches, so equal weights need each rank to see its own share, in order."""
    ddp = ["trainer.strategy=ddp", "trainer.devices=2", "trainer.accelerator=cpu", "checkpoint_every_n_steps=1"]
    env = {**os.environ, "MASTER_PORT": str(29500 + os.getpid() % 1000)}

    def cmd(run: Path) -> list[str]:
        return command(tiny_synthetic_root, run, 0, *ddp)

    ref = tmp_path / "uninterrupted"
    proc = subprocess.run(cmd(ref), capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = tmp_path / "resumed"
    assert kill_when(cmd(run), run / "checkpoints" / "last.ckpt", lambda step: step == 3, env=env) == 3
    assert not (run / "metrics.json").exists()
    proc = subprocess.run(cmd(run), capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics, weights = final(run)
    ref_metrics, ref_weights = final(ref)
    assert metrics["global_step"] == EPOCHS * STEPS_PER_EPOCH // 2  # each step trains one batch of each rank
    assert metrics == ref_metrics
    for k in weights:
        assert torch.equal(weights[k], ref_weights[k]), k


@pytest.mark.slow
def test_a_study_killed_during_a_training_and_rerun_reports_the_same_numbers(tmp_path: Path) -> None:
    """``ragno study study=tiny`` (trainings of 3 steps per epoch, last.ckpt every step) killed in its
    first training after step 2, then rerun: its trainings' metrics and its evaluations' rows equal an
    uninterrupted study's."""
    train = "study.train=[" + ",".join(f"'{o}'" for o in [
        "scale=cpu", "seed=0", "net.width=8", "trainer.max_epochs=2", "trainer.enable_model_summary=false",
        "data.loader.batch_size=1", "checkpoint_every_n_steps=1"]) + "]"

    def cmd(out: Path) -> list[str]:
        return [sys.executable, "-m", "ragno.cli", "study", "study=tiny", f"out={out}", f"report={out / 'report'}",
                "study.real.root=null", "study.seeds=[0]", train]

    ref = tmp_path / "uninterrupted"
    run_to_end(cmd(ref))
    out = tmp_path / "killed"
    first = out / "runs" / "cam_few" / "seed0"
    assert kill_when(cmd(out), first / "checkpoints" / "last.ckpt", lambda step: step == 2) == 2
    assert not (first / "metrics.json").exists()
    run_to_end(cmd(out))
    for name in ("cam_few", "3d_all"):
        got = json.loads((out / "runs" / name / "seed0" / "metrics.json").read_text())
        assert got == json.loads((ref / "runs" / name / "seed0" / "metrics.json").read_text()), name
    for group in ("presets", "transfer"):
        rows = group_rows(out, group)
        ref_rows = group_rows(ref, group)
        strip = lambda rs: [{k: v for k, v in r.items() if k != "checkpoint"} for r in rs]  # noqa: E731
        assert strip(rows) == strip(ref_rows) and len(rows) > 0, group

    def tables(root: Path) -> list[str]:  # the report's table rows, less the run times (and the paths in them)
        text = (root / "report" / "README.md").read_text()
        return [line for line in text.splitlines() if line.startswith("| ") and "ragno " not in line and "| rpn |" not in line]

    assert tables(out) == tables(ref) and len(tables(ref)) > 5


@pytest.mark.slow
def test_sigterm_saves_at_the_next_step_and_the_same_command_resumes_exactly(reference, tiny_synthetic_root: Path, tmp_path: Path) -> None:
    """SIGTERM (a scheduler's warning before it kills) in the second epoch: the run saves last.ckpt at the end
    of the step in progress, says so in one line and exits with 143; the same command ends as the
    uninterrupted run, weight for weight."""
    run = tmp_path / "run"
    cmd = command(tiny_synthetic_root, run, 0)
    last = run / "checkpoints" / "last.ckpt"
    err = tmp_path / "stderr.txt"
    with err.open("wb") as f:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=f, start_new_session=True)
    start = time.monotonic()
    try:
        while step_of(last) != STEPS_PER_EPOCH:  # the first epoch's checkpoint: the second epoch is starting
            assert proc.poll() is None and time.monotonic() - start < 600, err.read_text()[-2000:]
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGTERM)
        rc = proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    text = err.read_text()
    assert rc == 143 and "Traceback" not in text, text[-3000:]
    (line,) = [ln for ln in text.splitlines() if ln.startswith("stopped:")]
    step = step_of(last)
    assert STEPS_PER_EPOCH < step < EPOCHS * STEPS_PER_EPOCH
    assert line.startswith(f"stopped: SIGTERM at step {step} (epoch 1): saved {last}; the same command with ckpt_path=last")
    assert not (run / "metrics.json").exists()
    run_to_end(cmd)
    assert_same_run(final(run), reference)
