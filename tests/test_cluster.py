"""Sweeps beyond one process (ragno[cluster]): hydra/launcher=submitit_local jobs as their own processes,
a failing job reported while the others finish, a preempted job requeued and continued from its
last.ckpt; hydra/launcher=slurm's submission script for 2 nodes x 8 GPUs and Lightning's view of the
SLURM environment; an Optuna search (search=recipe) of 3 tiny trials with its best trial written out."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
pytest.importorskip("hydra_plugins.hydra_optuna_sweeper")

from conftest import tiny_data_overrides  # noqa: E402

from ragno.cli import main  # noqa: E402

TINY = ["model=3d_all", "net.width=8", "trainer.max_epochs=1", "trainer.enable_model_summary=false",
        "trainer.enable_progress_bar=false"]


def _ragno(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ragno.cli", *args], capture_output=True, text=True, timeout=timeout)


def _summary(sweep: Path) -> dict:
    return json.loads((sweep / "summary.json").read_text())


def test_slurm_launcher_submission_script_for_2_nodes_of_8_gpus(tmp_path: Path, monkeypatch) -> None:
    """What hydra/launcher=slurm would hand to sbatch (no cluster here: the array submission is captured)."""
    import submitit

    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "srun").write_text("#!/bin/sh\nexit 1\n")  # submitit's SLURM executor looks for srun on PATH
    (fake / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake}{os.pathsep}{os.environ['PATH']}")
    captured: dict = {}

    def map_array(self, fn, *iterables):
        ex = self._executor
        captured["script"] = ex._make_submission_file_text(ex._submitit_command_str, "uid")
        captured["jobs"] = [list(job[0]) for job in zip(*iterables)]
        return []

    monkeypatch.setattr(submitit.AutoExecutor, "map_array", map_array)
    sweep = tmp_path / "sweep"
    rc = main(["train", "-m", "hydra/launcher=slurm", "model=cam_few,3d_all", "trainer.accelerator=gpu", "trainer.devices=8",
               "trainer.num_nodes=2", "trainer.strategy=ddp", "hydra.launcher.partition=gpu", "hydra.launcher.timeout_min=720",
               "hydra.launcher.setup=[module load cuda/12.4]", f"hydra.sweep.dir={sweep}", "data=synthetic", f"data.root={tmp_path}"])
    assert rc == 0
    script = captured["script"]
    header = {line.split("=")[0][len("#SBATCH "):]: line.split("=", 1)[1] for line in script.splitlines() if line.startswith("#SBATCH")}
    assert header["--nodes"] == "2" and header["--gpus-per-node"] == "8"
    assert header["--ntasks-per-node"] == "8"  # one task (one Lightning rank) per GPU
    assert header["--partition"] == "gpu" and header["--time"] == "720" and header["--cpus-per-task"] == "8"
    assert header["--job-name"] == "ragno-train-Cam_few"
    assert header["--signal"] == "USR2@120"  # the requeue signal, 120 s before the time limit
    assert header["--open-mode"] == "append"  # a requeued job's log continues
    lines = script.splitlines()
    srun = next(i for i, line in enumerate(lines) if line.startswith("srun "))
    assert lines.index("module load cuda/12.4") < lines.index("export SUBMITIT_EXECUTOR=slurm") < srun
    assert "-m submitit.core._submit" in lines[srun] and f"{sweep}/.submitit/%j" in lines[srun]
    assert [o for job in captured["jobs"] for o in job if o.startswith("model=")] == ["model=cam_few", "model=3d_all"]


def test_lightning_takes_its_ranks_from_slurm(tmp_path: Path, monkeypatch) -> None:
    """Task 11 of a 2 x 8 SLURM job: Lightning's SLURM environment, no process launcher of its own."""
    from hydra import compose, initialize_config_module
    from lightning.fabric.plugins.environments import SLURMEnvironment

    from ragno.tasks.train import make_trainer

    env = {"SLURM_NTASKS": "16", "SLURM_NTASKS_PER_NODE": "8", "SLURM_JOB_NUM_NODES": "2", "SLURM_PROCID": "11",
           "SLURM_LOCALID": "3", "SLURM_NODEID": "1", "SLURM_JOB_ID": "4242", "SLURM_JOB_NAME": "ragno-train-Cam_few",
           "SLURM_NODELIST": "gpu[07-08]"}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    for k in ("MASTER_ADDR", "MASTER_PORT"):  # Lightning's SLURM environment sets them in os.environ: undone after the
        monkeypatch.setenv(k, "-")             # test (else later DDP runs of this process's children would rendezvous
        monkeypatch.delenv(k)                  # at gpu07)
    import lightning.fabric.utilities.rank_zero as fabric_rank_zero
    import lightning.pytorch.utilities.rank_zero as pl_rank_zero
    import lightning_utilities.core.rank_zero as utils_rank_zero

    for fn in (pl_rank_zero.rank_zero_only, fabric_rank_zero.rank_zero_only, utils_rank_zero.rank_zero_only):
        monkeypatch.setattr(fn, "rank", fn.rank)  # the DDP strategy sets rank 11 process-wide: restored after the test
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("train", overrides=["trainer.accelerator=cpu", "trainer.devices=8", "trainer.num_nodes=2", "trainer.strategy=ddp"])
    trainer = make_trainer(cfg, tmp_path)
    cluster = trainer.strategy.cluster_environment
    assert isinstance(cluster, SLURMEnvironment)
    assert (trainer.world_size, trainer.global_rank, trainer.local_rank, trainer.node_rank) == (16, 11, 3, 1)
    assert cluster.main_address == "gpu07"
    assert cluster.creates_processes_externally  # srun started the ranks: Lightning's launcher starts none


@pytest.mark.slow
def test_submitit_local_sweep_runs_each_job_in_its_process_and_reports_the_failed_one(tiny_synthetic_root: Path, tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    res = _ragno("train", "-m", "hydra/launcher=submitit_local", "ema=null,0.5,7", *tiny_data_overrides(tiny_synthetic_root), *TINY,
                 f"hydra.sweep.dir={sweep}")
    assert res.returncode == 1, res.stderr[-3000:]  # one job failed: the sweep's command says so
    runs = _summary(sweep)["runs"]
    assert [(r["job"], r["status"]) for r in runs] == [("0", "ok"), ("1", "ok"), ("2", "failed")]
    assert "ema=7" in runs[2]["error"] and "job 2 failed: ema=7" in res.stdout
    for r in runs[:2]:
        d = Path(r["dir"])
        assert (d / "checkpoints" / "last.ckpt").is_file() and r["metrics"]["global_step"] == 1.0  # 3 frames, one batch
    submitted = sorted((sweep / ".submitit").glob("*/*_submitted.pkl"))
    assert len({p.parent.name for p in submitted}) == 3  # three submitit jobs, one process each


@pytest.mark.slow
def test_a_preempted_submitit_job_is_requeued_and_continues_from_its_last_checkpoint(tiny_synthetic_root: Path, tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "ragno.cli", "train", "-m", "hydra/launcher=submitit_local", *tiny_data_overrides(tiny_synthetic_root),
           *TINY, "trainer.max_epochs=40", "data.loader.batch_size=1", "checkpoint_every_n_steps=5",
           "trainer.check_val_every_n_epoch=40", f"hydra.sweep.dir={sweep}"]
    launcher = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        last = sweep / "0" / "checkpoints" / "last.ckpt"
        deadline = time.monotonic() + 300
        while not last.is_file() and launcher.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert last.is_file(), "the job wrote no checkpoint"
        tasks = [p for p in Path("/proc").glob("[0-9]*") if _cmdline(p).endswith(f"submitit.core._submit {sweep}/.submitit/%j")]
        assert len(tasks) == 1
        os.kill(int(tasks[0].name), signal.SIGUSR2)  # what SLURM sends before a preemption or the time limit
        out, _ = launcher.communicate(timeout=600)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 0, out[-3000:]
    logs = "".join(p.read_text() for p in (sweep / ".submitit").glob("*/*_log.*"))
    assert "this job is preempted" in logs and "Requeued job" in logs
    assert "continuing from it (a requeued job)" in logs and "Restoring states from the checkpoint path" in logs
    metrics = json.loads((sweep / "0" / "metrics.json").read_text())["metrics"]
    assert metrics["global_step"] == 120.0 and metrics["epoch"] == 40.0  # all 40 epochs x 3 steps, once


def _cmdline(proc: Path) -> str:
    try:
        return (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return ""


@pytest.mark.slow
def test_optuna_search_of_three_trials_writes_and_prints_the_best(tiny_synthetic_root: Path, tmp_path: Path) -> None:
    """search=recipe with 3 trials, minimising the validation loss (the tiny runs' mAP is 0 for all)."""
    sweep = tmp_path / "sweep"
    res = _ragno("train", "-m", "search=recipe", "hydra.sweeper.n_trials=3", "objective=val/loss", "hydra.sweeper.direction=minimize",
                 *tiny_data_overrides(tiny_synthetic_root), *TINY, f"hydra.sweep.dir={sweep}")
    assert res.returncode == 0, res.stderr[-3000:]
    summary = _summary(sweep)
    runs = summary["runs"]
    assert len(runs) == 3 and all(r["status"] == "ok" for r in runs)
    assert all({"optim.lr", "optim.pct_start", "net.prior", "label_crop"} <= {o.split("=")[0] for o in r["overrides"]} for r in runs)
    assert len({next(o for o in r["overrides"] if o.startswith("optim.lr=")) for r in runs}) == 3
    assert all("net.width=8" in r["overrides"] for r in runs)  # a plain override fixes a searched parameter
    losses = [r["metrics"]["val/loss"] for r in runs]
    assert len(set(losses)) > 1  # the trials differ
    best = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    assert best["best_value"] == pytest.approx(min(losses)) and "net.width" not in best["best_params"]
    assert summary["best"]["value"] == pytest.approx(min(losses))
    job = next(r for r in runs if r["job"] == summary["best"]["job"])
    assert job["metrics"]["val/loss"] == pytest.approx(min(losses)) and set(summary["best"]["overrides"]) <= set(job["overrides"])
    assert "best trial: " in res.stdout and f"val/loss = {min(losses):.4f}" in res.stdout


def test_the_summary_shows_sampled_floats_short_and_keeps_them_whole_in_its_files() -> None:
    from ragno.tasks.sweep import short_override

    assert short_override("optim.lr=0.0020554062603827007") == "optim.lr=0.002055"
    assert short_override("optim.pct_start=0.30031627823034684") == "optim.pct_start=0.3003"
    assert short_override("model=3d_all") == "model=3d_all"
    assert short_override("data.root=/data/kitti/training") == "data.root=/data/kitti/training"
    assert short_override("net.prior=0.01") == "net.prior=0.01" and short_override("-m") == "-m"
