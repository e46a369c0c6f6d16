"""``ragno train`` end to end on the real KITTI sample: sweep summary, exact resume, DDP on CPU,
the multirun + DDP guard, bf16 autocast and channels-last. Each run is a tiny model on 4 train /
2 val frames."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch

from ragno.cli import main

from factories import Kill, kitti_split_overrides


def cheap(root: Path) -> list[str]:
    """Overrides of a seconds-long real training run (4 train frames, 2 val)."""
    return [
        "data=kitti",
        f"data.root={root}",
        "scale=cpu",
        "net.width=8",
        "data.loader.num_workers=0",
        "trainer.max_epochs=1",
        "trainer.limit_train_batches=2",
        "trainer.limit_val_batches=1",
        "trainer.enable_model_summary=false",
        "trainer.enable_progress_bar=false",
    ]


def compose(overrides: list[str]):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    with initialize_config_module("ragno.conf", version_base="1.3"):
        return hydra_compose("train", overrides=overrides)


@pytest.mark.slow
def test_sweep_writes_one_summary_of_every_job(kitti_root: Path, tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    splits = kitti_split_overrides(kitti_root, tmp_path, train=4, val=2)
    rc = main(["train", "-m", "merge=max,softmax", *cheap(kitti_root), *splits, f"hydra.sweep.dir={sweep}"])
    assert rc == 0
    assert (sweep / "0" / "metrics.json").is_file() and (sweep / "1" / "metrics.json").is_file()
    for job in ("0", "1"):  # each run: resolved config, checkpoints, CSV and TensorBoard logs
        d = sweep / job
        assert (d / ".hydra" / "config.yaml").is_file() and (d / "checkpoints" / "last.ckpt").is_file()
        assert (d / "csv" / "metrics.csv").is_file() and list((d / "tensorboard").glob("events.out.tfevents.*"))
    summary = json.loads((sweep / "summary.json").read_text())
    runs = summary["runs"]
    assert [r["job"] for r in runs] == ["0", "1"]
    assert [r["overrides"][0] for r in runs] == ["merge=max", "merge=softmax"]
    for r in runs:
        assert r["status"] == "ok"
        job = json.loads((sweep / r["job"] / "metrics.json").read_text())["metrics"]
        assert r["metrics"]["val/mAP"] == pytest.approx(job["val/mAP"])
        assert r["metrics"]["global_step"] == 1.0  # 4 training frames in one batch of 4: 1 step
    lines = (sweep / "summary.csv").read_text().splitlines()
    assert len(lines) == 3 and lines[0].startswith("job,overrides,status,preset,")
    assert lines[1].startswith("0,merge=max ")
    assert not list(sweep.glob("*.tmp"))


class Capture(L.Callback):
    """Records the restored step, optimiser and scheduler state when training (re)starts."""

    def on_train_start(self, trainer, module) -> None:
        self.step = trainer.global_step
        # Deep copies: a state_dict shares the live tensors, which training goes on updating.
        self.optimizer = copy.deepcopy(trainer.optimizers[0].state_dict())
        self.scheduler = copy.deepcopy(trainer.lr_scheduler_configs[0].scheduler.state_dict())


def assert_same(a, b) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    else:
        assert a == b


@pytest.mark.slow
def test_resume_mid_epoch_is_exact(kitti_root: Path, tmp_path: Path, monkeypatch) -> None:
    from ragno.tasks.train import run

    monkeypatch.chdir(tmp_path)  # outside Hydra the run directory is the current one
    overrides = [
        *cheap(kitti_root),
        *kitti_split_overrides(kitti_root, tmp_path, train=4, val=1),  # 4 steps of 1 frame, whatever the folder holds
        "data.loader.batch_size=1",
        "trainer.limit_train_batches=4",
        "checkpoint_every_n_steps=2",
        "ckpt_path=last",
    ]
    cfg = compose(overrides)
    with pytest.raises(RuntimeError, match="killed"):
        run(cfg, callbacks=[Kill(at=3)])  # killed at step 3 of 4, mid-epoch
    last = tmp_path / "checkpoints" / "last.ckpt"
    saved = torch.load(last, map_location="cpu", weights_only=False)
    assert saved["global_step"] == 2

    capture = Capture()
    metrics = run(cfg, callbacks=[capture])  # same command again: continues from last.ckpt
    assert capture.step == 2
    assert_same(capture.optimizer, saved["optimizer_states"][0])
    assert_same(capture.scheduler, saved["lr_schedulers"][0])
    assert capture.optimizer["state"][0]["step"].item() == 2.0  # Adam's own step count restored too
    assert metrics["global_step"] == 4.0
    assert json.loads((tmp_path / "metrics.json").read_text())["metrics"]["global_step"] == 4.0


def test_missing_checkpoint_is_a_clear_error(tmp_path: Path, capsys) -> None:
    rc = main(["train", "data=synthetic", f"data.root={tmp_path}", f"ckpt_path={tmp_path}/nope.ckpt", f"hydra.run.dir={tmp_path}/run"])
    assert rc == 2
    assert "nope.ckpt: no such checkpoint file" in capsys.readouterr().err


def test_multirun_with_ddp_is_refused(tmp_path: Path, capsys) -> None:
    rc = main(
        [
            "train",
            "-m",
            "merge=max",
            "data=synthetic",
            f"data.root={tmp_path}",
            "trainer.strategy=ddp",
            "trainer.devices=2",
            "trainer.accelerator=cpu",
            f"hydra.sweep.dir={tmp_path}/sweep",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "relaunch the whole sweep" in err and "trainer.strategy=ddp_spawn" in err and "hydra/launcher=slurm" in err
    assert (tmp_path / "sweep" / "0" / "failed.json").is_file()  # the sweep's summary lists the job as failed


@pytest.mark.slow
def test_ddp_two_cpu_processes_train_and_sync_validation(kitti_root: Path, tmp_path: Path) -> None:
    # 2 ranks x 2 batches of 1 frame: 4 training frames; 2 different validation frames, one a rank.
    splits = kitti_split_overrides(kitti_root, tmp_path, train=4, val=2, distinct_val=True)
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "ragno.cli",
        "train",
        *cheap(kitti_root),
        *splits,
        "data.loader.batch_size=1",
        "trainer.strategy=ddp",
        "trainer.devices=2",
        "trainer.accelerator=cpu",
        f"hydra.run.dir={out}",
    ]
    env = {**os.environ, "MASTER_PORT": str(29500 + os.getpid() % 1000)}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # Rank 1 is the same command relaunched by Lightning, logging under its own job name.
    assert (out / "train_ddp_process_1.log").is_file()
    metrics = json.loads((out / "metrics.json").read_text())["metrics"]
    # 2 batches per rank of 1 frame each, gradients all-reduced: 2 optimiser steps.
    assert metrics["global_step"] == 2.0

    # Each rank validated 1 of the 2 val frames; the logged values are those of both frames.
    from omegaconf import OmegaConf

    from ragno.compose.build import build_module
    from ragno.data.build import build_datamodule

    cfg = OmegaConf.load(out / ".hydra" / "config.yaml")
    module = build_module(cfg)
    ckpt = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    module.load_state_dict(ckpt["state_dict"])
    trainer = L.Trainer(
        accelerator="cpu", devices=1, limit_val_batches=2, logger=False, enable_progress_bar=False, enable_model_summary=False
    )
    (single,) = trainer.validate(module, datamodule=build_datamodule(cfg), verbose=False)
    assert metrics["val/loss"] == pytest.approx(single["val/loss"], rel=1e-5)
    assert metrics["val/mAP"] == pytest.approx(single["val/mAP"], abs=1e-6)
    # ... and not those of rank 0's frame alone: the sync did something.
    trainer = L.Trainer(
        accelerator="cpu", devices=1, limit_val_batches=1, logger=False, enable_progress_bar=False, enable_model_summary=False
    )
    (first,) = trainer.validate(module, datamodule=build_datamodule(cfg), verbose=False)
    assert first["val/loss"] != pytest.approx(single["val/loss"], rel=1e-3)


def test_bf16_autocast_and_channels_last_run(kitti_root: Path, tmp_path: Path) -> None:
    rc = main(
        [
            "train",
            *cheap(kitti_root),
            *kitti_split_overrides(kitti_root, tmp_path / "data", train=4, val=2),
            "trainer.precision=bf16-mixed",
            "trainer.fast_dev_run=true",
            "channels_last=true",
            f"hydra.run.dir={tmp_path}",
        ]
    )
    assert rc == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())["metrics"]
    assert metrics["train/loss"] == metrics["train/loss"]  # finite, not NaN


def test_last_checkpoint_holds_the_final_epoch_when_validation_is_sparse(kitti_root: Path, tmp_path: Path) -> None:
    """3 epochs validated every 2nd: last.ckpt is the third epoch's, not the second's (the one validated)."""
    rc = main([
        "train", *cheap(kitti_root), *kitti_split_overrides(kitti_root, tmp_path / "data", train=4, val=2),
        "trainer.max_epochs=3", "trainer.check_val_every_n_epoch=2", "trainer.limit_train_batches=1",
        f"hydra.run.dir={tmp_path / 'run'}",
    ])  # fmt: skip
    assert rc == 0
    last = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert last["epoch"] == 2 and last["global_step"] == 3
    best = torch.load(tmp_path / "run" / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=False)
    assert best["epoch"] == 1  # the only validation


@pytest.mark.slow
def test_sweep_with_ddp_spawn_works(kitti_root: Path, tmp_path: Path) -> None:
    # ddp_spawn forks ranks inside the job instead of re-running the command line: safe in a sweep.
    splits = kitti_split_overrides(kitti_root, tmp_path, train=4, val=2)  # 2 ranks x 2 batches of 1 frame
    sweep = tmp_path / "sweep"
    rc = main(
        [
            "train",
            "-m",
            "merge=max",
            *cheap(kitti_root),
            *splits,
            "data.loader.batch_size=1",
            "trainer.strategy=ddp_spawn",
            "trainer.devices=2",
            "trainer.accelerator=cpu",
            f"hydra.sweep.dir={sweep}",
        ]
    )
    assert rc == 0
    (r,) = json.loads((sweep / "summary.json").read_text())["runs"]
    assert r["status"] == "ok"
    assert r["metrics"]["global_step"] == 2.0  # 2 batches per rank, all-reduced: 2 steps
    assert r["metrics"]["epoch"] == 1.0


@pytest.mark.parametrize(
    ("devices", "nodes", "expected"),
    [(1, 1, 1), (2, 1, 2), ("4", 2, 8), ("0,1,2", 1, 3), ([0, 1], 3, 6), ("auto", 1, 1), (-1, 1, 2)],
)
def test_world_size_counts_devices_times_nodes(devices, nodes, expected) -> None:
    from omegaconf import OmegaConf

    from ragno.tasks.train import world_size

    cfg = OmegaConf.create({"trainer": {"devices": devices, "num_nodes": nodes}})
    assert world_size(cfg) == expected
