"""``ragno train``: fit a preset on a dataset; checkpoints, logs and a metrics JSON in the run directory."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import lightning as L
from hydra.core.hydra_config import HydraConfig
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, RichProgressBar
from lightning.pytorch.loggers import CSVLogger
from omegaconf import DictConfig, OmegaConf
from rich.table import Table

from ragno.build import build_module
from ragno.console import wide_console
from ragno.data.build import build_datamodule


def run_dir(cfg: DictConfig) -> Path:
    """The Hydra run (or sweep job) directory; the current directory outside Hydra."""
    try:
        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        return Path.cwd()


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (temporary name, then rename)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


def make_trainer(cfg: DictConfig, out: Path) -> L.Trainer:
    """A Lightning Trainer with ``cfg.trainer`` arguments, checkpoints (last + best val/mAP) and CSV logs."""
    callbacks = [
        ModelCheckpoint(dirpath=out / "checkpoints", filename="best", monitor="val/mAP", mode="max", save_last=True),
        LearningRateMonitor(logging_interval="step"),
    ]
    if wide_console().is_terminal:
        callbacks.append(RichProgressBar())
    loggers = [CSVLogger(out, name="csv", version="")]
    try:
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers.append(TensorBoardLogger(out, name="tensorboard", version=""))
    except (ImportError, ModuleNotFoundError):  # tensorboard is optional
        pass
    kwargs = {k: v for k, v in OmegaConf.to_container(cfg.trainer, resolve=True).items() if v is not None}
    return L.Trainer(default_root_dir=str(out), callbacks=callbacks, logger=loggers, **kwargs)


def metrics_table(metrics: dict[str, float], classes: tuple[str, ...], title: str) -> Table:
    table = Table(title=title)
    for c in (*classes, "mAP"):
        table.add_column(c, justify="right")
    cells = [metrics.get(f"val/AP/{c}", math.nan) for c in classes] + [metrics.get("val/mAP", math.nan)]
    table.add_row(*(f"{100 * v:.2f}" if v == v else "-" for v in cells))
    return table


def run(cfg: DictConfig) -> dict[str, float]:
    """Entry point of ``ragno train``: returns (and writes to metrics.json) the final metrics."""
    out = run_dir(cfg)
    L.seed_everything(int(cfg.seed), workers=True)
    datamodule = build_datamodule(cfg)
    module = build_module(cfg)
    trainer = make_trainer(cfg, out)
    trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if getattr(v, "numel", lambda: 1)() == 1}
    metrics["epoch"] = float(trainer.current_epoch)
    metrics["global_step"] = float(trainer.global_step)
    if trainer.is_global_zero:
        write_json(out / "metrics.json", {"preset": cfg.preset, "metrics": metrics})
        classes = tuple(cfg.data.classes)
        wide_console().print(metrics_table(metrics, classes, f"{cfg.preset}: validation BEV AP at IoU 0.5 (%)"))
    return metrics
