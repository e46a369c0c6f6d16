"""``ragno train``: fit a preset on a dataset; checkpoints, logs and a metrics JSON in the run directory.

Fine-tuning: ``init=PATH`` (a checkpoint file or a run directory) starts the network from another run's
weights, with a fresh optimiser, schedule and epoch count; ``freeze=[image_branch,encoder]`` keeps
components fixed. Resuming such a run (``ckpt_path=last``) takes everything from its own checkpoint.

Resume: ``ckpt_path=PATH`` continues a run exactly (global step, optimiser, LR scheduler, loops);
``ckpt_path=last hydra.run.dir=DIR`` continues the run in DIR from ``DIR/checkpoints/last.ckpt``
(a fresh start when there is none yet, so the same command can be re-issued after a kill).
``checkpoint_every_n_steps=N`` also refreshes last.ckpt every N optimiser steps, so that a run
killed mid-epoch loses at most N steps. The resumed run equals the uninterrupted one: the data
module's checkpointed state says where in which epoch it stopped (``RagnoDataModule.state_dict``).

DDP: ``trainer.strategy=ddp trainer.devices=N`` relaunches this command once per extra rank
(Lightning's subprocess launcher); ``relaunchable_argv`` makes that command line a ``ragno train``
one again. A Hydra multirun with such a strategy is refused (``check_multirun_ddp``).
"""

from __future__ import annotations

import contextlib
import inspect
import json
import logging
import math
import os
import sys
import warnings
from pathlib import Path
from typing import Any, Iterator, Sequence

import lightning as L
import torch
from hydra.core.hydra_config import HydraConfig
from lightning.pytorch.callbacks import EMAWeightAveraging, LearningRateMonitor, ModelCheckpoint, RichProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.utilities.exceptions import MisconfigurationException, SIGTERMException
from omegaconf import DictConfig, OmegaConf
from rich.table import Table

from ragno.compose.build import build_module
from ragno.data.build import build_datamodule
from ragno.data.io import write_text_atomic
from ragno.errors import CheckpointError, ConfigError, Stopped
from ragno.runtime.console import wide_console
from ragno.runtime.guard import DivergenceGuard, SaveOnSigterm, newest_checkpoint
from ragno.runtime.speed import StepTimes, channels_last_choice, flag, prepare_network
from ragno.runtime.threads import apply_cpu_threads

log = logging.getLogger(__name__)

# Strategies whose launcher re-runs the command line once per extra local rank.
SUBPROCESS_STRATEGIES = (
    "ddp",
    "ddp_find_unused_parameters_true",
    "ddp_find_unused_parameters_false",
    "ddp_static_graph",
    "fsdp",
    "deepspeed",
)


def run_dir(cfg: DictConfig) -> Path:
    """The Hydra run (or sweep job) directory; the current directory outside Hydra."""
    # Outside a Hydra app (the Python API, tests) there is no run directory, or only the stale
    # config of an earlier compose() whose runtime.output_dir is unset.
    if not HydraConfig.initialized():
        return Path.cwd()
    out = OmegaConf.select(HydraConfig.get(), "runtime.output_dir", default=None, throw_on_missing=False)
    return Path(out) if out else Path.cwd()


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (temporary name, then rename)."""
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def resolve_ckpt_path(cfg: DictConfig, out: Path) -> str | None:
    """The checkpoint ``trainer.fit`` resumes from: ``None`` (fresh), ``cfg.ckpt_path``, or for
    ``ckpt_path=last`` the run directory's ``checkpoints/last.ckpt`` (``None`` when it does not exist yet).

    Inside a submitit job (``hydra/launcher=submitit_local`` or ``slurm``: ``SUBMITIT_EXECUTOR`` is set)
    ``ckpt_path=null`` means ``last``: a job requeued after a preemption or a time-out runs the same
    command again in the same job directory and continues from its last checkpoint.

    Raises CheckpointError when an explicit path does not exist.
    """
    ckpt = cfg.get("ckpt_path")
    requeued = ckpt is None and bool(os.environ.get("SUBMITIT_EXECUTOR"))
    if requeued:
        ckpt = "last"
    if ckpt is None:
        return None
    if str(ckpt) == "last":
        last = out / "checkpoints" / "last.ckpt"
        if not last.is_file():
            return None
        check_intact(last, f"ckpt_path=last ({last})")
        if requeued:
            log.warning("submitit job with %s: continuing from it (a requeued job)", last)
        return str(last)
    path = Path(str(ckpt)).expanduser()
    if not path.is_file():
        raise CheckpointError(
            f"ckpt_path={ckpt}: no such checkpoint file (use ckpt_path=last with hydra.run.dir=<run dir> "
            "to continue a run from its last checkpoint)"
        )
    check_intact(path, f"ckpt_path={ckpt}")
    return str(path)


def damage(path: Path) -> str | None:
    """What is wrong with a checkpoint file, or None when it is intact: torch's zip format, every member
    present and matching its CRC (a truncated or overwritten file fails; nothing is unpickled)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
            names = z.namelist()
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        return f"not a readable checkpoint ({type(e).__name__}: truncated, or not a torch checkpoint)"
    if bad is not None:
        return f"damaged: member {bad} fails its CRC"
    if not any(n.endswith("data.pkl") for n in names):
        return "not a torch checkpoint (no data.pkl in the archive)"
    return None


def check_intact(path: Path, option: str) -> None:
    """Stops with one line when the checkpoint to resume from is damaged, naming the newest intact one
    beside it (its step) and the override that resumes from it."""
    problem = damage(path)
    if problem is None:
        return
    others = sorted((p for p in path.parent.glob("*.ckpt") if p != path), key=lambda p: p.stat().st_mtime, reverse=True)
    intact = next((p for p in others if damage(p) is None), None)
    if intact is None:
        hint = "no intact checkpoint beside it: start again without ckpt_path, or from another run's weights with init="
    else:
        step = torch.load(intact, map_location="cpu", weights_only=False).get("global_step")
        hint = f"the newest intact one beside it is {intact} (step {step}): resume from it with ckpt_path={intact}"
    raise CheckpointError(f"{option}: {path} is {problem}; {hint}")


def world_size(cfg: DictConfig) -> int:
    """Processes the trainer asks for: devices x num_nodes (``devices`` an int, a list or "auto"/-1 = many)."""
    devices = cfg.trainer.get("devices", 1)
    if isinstance(devices, str) and devices.strip().lstrip("-").isdigit():
        devices = int(devices)
    if isinstance(devices, int):
        n = devices if devices > 0 else 2  # -1: all devices; count it as several
    elif isinstance(devices, str):
        n = 1 if devices == "auto" else len([d for d in devices.split(",") if d.strip()])
    else:
        n = len(devices)
    return n * int(cfg.trainer.get("num_nodes", 1) or 1)


def check_multirun_ddp(cfg: DictConfig) -> None:
    """Refuse a Hydra multirun job whose strategy relaunches the command line (``ddp`` and kin).

    Lightning's subprocess launcher re-runs ``sys.argv``: inside a sweep that is the whole ``-m``
    sweep again, once per rank. Raises ConfigError saying what to do instead. Allowed where the
    cluster starts the ranks itself (SLURM tasks, e.g. hydra-submitit-launcher jobs, or torchrun):
    then nothing is relaunched.
    """
    from hydra.types import RunMode
    from lightning.fabric.plugins.environments import SLURMEnvironment, TorchElasticEnvironment

    try:
        multirun = HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:
        return
    if SLURMEnvironment.detect() or TorchElasticEnvironment.detect():
        return
    strategy = str(cfg.trainer.get("strategy", "auto"))
    if multirun and world_size(cfg) > 1 and strategy in (*SUBPROCESS_STRATEGIES, "auto"):
        raise ConfigError(
            f"trainer.strategy={strategy} with {world_size(cfg)} processes in a Hydra multirun (-m): Lightning would "
            "relaunch the whole sweep in every rank. On a SLURM cluster run the sweep's jobs as SLURM jobs: "
            "hydra/launcher=slurm (pip install ragno[cluster]; one task per GPU, Lightning takes its ranks from SLURM); "
            "on one machine use trainer.strategy=ddp_spawn, or drop -m."
        )


@contextlib.contextmanager
def relaunchable_argv() -> Iterator[None]:
    """Within the block ``sys.argv`` re-runs this ``ragno <command>`` when Lightning relaunches it.

    ``ragno.cli`` sets ``sys.argv = ["ragno train", *overrides]`` for Hydra; Lightning's DDP launcher
    re-runs ``[python, abspath(sys.argv[0]), *sys.argv[1:]]`` (console script) or
    ``[python, -m, __main__.__spec__.name, *sys.argv[1:]]`` (``python -m ragno.cli``). Both need the
    script and the subcommand words back, which this restores (and undoes on exit).
    """
    import __main__

    saved = list(sys.argv)
    prog = saved[0].split() if saved else []
    if len(prog) > 1 and prog[0] == "ragno":
        script = getattr(__main__, "__file__", None) or prog[0]
        sys.argv = [script, *prog[1:], *saved[1:]]
    try:
        yield
    finally:
        sys.argv = saved


class RecordProgress(L.Callback):
    """Puts the final ``epoch`` and ``global_step`` into ``trainer.callback_metrics`` when fit ends.

    ``ddp_spawn`` trains in child processes and hands back only the weights and the callback
    metrics: this is how the main process learns how far training went.
    """

    def on_fit_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        trainer.callback_metrics["epoch"] = torch.tensor(float(trainer.current_epoch))
        trainer.callback_metrics["global_step"] = torch.tensor(float(trainer.global_step))


def make_trainer(cfg: DictConfig, out: Path, extra_callbacks: Sequence[L.Callback] = ()) -> L.Trainer:
    """A Lightning Trainer with ``cfg.trainer`` arguments, checkpoints (last + best val/mAP) and CSV logs."""
    ckdir = out / "checkpoints"
    callbacks = [
        *extra_callbacks,
        RecordProgress(),
        SaveOnSigterm(ckdir),
        ModelCheckpoint(dirpath=ckdir, filename="best", monitor="val/mAP", mode="max"),
        # last.ckpt after every training epoch, whether it validated or not (Lightning's save_last only follows
        # a new best one, and a checkpoint without a monitor waits for a validation when
        # check_val_every_n_epoch > 1: the last epochs of a run would not be saved).
        ModelCheckpoint(dirpath=ckdir, filename="last", monitor=None, save_top_k=1, enable_version_counter=False,
                        save_on_train_epoch_end=True),
        LearningRateMonitor(logging_interval="step"),
    ]
    every = cfg.get("checkpoint_every_n_steps")
    if every:
        # Refreshes last.ckpt every N steps (save_top_k=0: no other file), so a mid-epoch kill loses < N steps.
        callbacks.append(ModelCheckpoint(dirpath=ckdir, save_top_k=0, save_last=True, every_n_train_steps=int(every)))
    guard = cfg.get("guard")
    if guard is not None and guard is not False:
        try:
            window, warmup = int(guard.get("window", 50)), int(guard.get("warmup", 20))
            callbacks.insert(0, DivergenceGuard(ckdir, guard.get("factor", 100.0), window, warmup))
        except (ValueError, TypeError, AttributeError) as e:
            raise ConfigError(f"guard={guard}: {e} (guard: {{factor, window, warmup}} or null)") from None
    ema = ema_decay(cfg.get("ema"))
    if ema is not None:
        # Validation, last.ckpt / best.ckpt and the final weights are the average's (Lightning's callback; the
        # checkpoint also keeps the raw weights and the average's state, so a resumed run continues both).
        callbacks.append(EMAWeightAveraging(decay=ema))
    if wide_console().is_terminal:
        callbacks.append(RichProgressBar())
    loggers = [CSVLogger(out, name="csv", version=""), TensorBoardLogger(out, name="tensorboard", version="")]
    kwargs = {k: v for k, v in OmegaConf.to_container(cfg.trainer, resolve=True).items() if v is not None}
    unknown = sorted(set(kwargs) - set(inspect.signature(L.Trainer.__init__).parameters))
    if unknown:
        raise ConfigError(f"trainer.{unknown[0]}: lightning.Trainer has no such argument (trainer.* are Trainer arguments)")
    try:
        return L.Trainer(default_root_dir=str(out), callbacks=callbacks, logger=loggers, **kwargs)
    except (ValueError, TypeError, ImportError, MisconfigurationException) as e:  # a value Lightning refuses
        given = " ".join(f"trainer.{k}={v}" for k, v in kwargs.items() if k in str(e).lower())
        raise ConfigError(f"trainer options{' ' + given if given else ''}: {str(e).splitlines()[0]}") from e


def stop_message(sigterm: SaveOnSigterm, trainer: L.Trainer, out: Path) -> str:
    """What a SIGTERM-stopped run says: where it saved (or, stopped outside a training step, the newest
    checkpoint it has) and how to resume."""
    if sigterm.saved is not None:
        path, step = sigterm.saved
        return (f"SIGTERM at step {step} (epoch {trainer.current_epoch}): saved {path}; the same command with "
                f"ckpt_path=last hydra.run.dir={out} continues exactly from it")  # fmt: skip
    ckpt, step = newest_checkpoint(out / "checkpoints")
    where = f"the newest checkpoint is {ckpt} (step {step})" if ckpt is not None else "no checkpoint was written yet"
    return (f"SIGTERM outside a training step (step {trainer.global_step}, e.g. during validation): nothing new saved; "
            f"{where}; the same command with ckpt_path=last hydra.run.dir={out} continues from it")  # fmt: skip


def ema_decay(value: Any) -> float | None:
    """``ema``: None / false (off) or the decay of an exponential moving average of the weights, in (0, 1).

    Raises:
        ConfigError: anything else (``ema=1``, ``ema=true``, ``ema=fast``).
    """
    if value is None or value is False:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < float(value) < 1.0:
        raise ConfigError(f"ema={value}: the decay of the weights' moving average must be a number in (0, 1), e.g. ema=0.99, "
                        "or null (off)")
    return float(value)


def metrics_table(metrics: dict[str, float], classes: tuple[str, ...], title: str) -> Table:
    table = Table(title=title)
    for c in (*classes, "mAP"):
        table.add_column(c, justify="right")
    cells = [metrics.get(f"val/AP/{c}", math.nan) for c in classes] + [metrics.get("val/mAP", math.nan)]
    table.add_row(*(f"{100 * v:.2f}" if v == v else "-" for v in cells))
    return table


def _on_cpu(cfg: DictConfig) -> bool:
    acc = str(cfg.trainer.get("accelerator", "auto"))
    return acc == "cpu" or (acc == "auto" and not torch.cuda.is_available())


def run(cfg: DictConfig, callbacks: Sequence[L.Callback] = ()) -> dict[str, float]:
    """Entry point of ``ragno train``: returns (and writes to metrics.json) the final metrics.

    ``callbacks`` are added to the trainer's (for tests and programmatic use).
    """
    out = run_dir(cfg)
    check_multirun_ddp(cfg)
    ckpt_path = resolve_ckpt_path(cfg, out)
    L.seed_everything(int(cfg.seed), workers=True)
    if _on_cpu(cfg):
        apply_cpu_threads(cfg.get("threads", "auto"), int(cfg.data.loader.num_workers))
    # Lightning warns that a mid-epoch resume is not exact unless the DataLoader itself is stateful:
    # here the data module holds the position and the loader starts at the next batch (exact).
    warnings.filterwarnings("ignore", message="You're resuming from a checkpoint that ended before the epoch ended")
    channels_last = channels_last_choice(cfg.get("channels_last", "auto"), "channels_last", "cpu" if _on_cpu(cfg) else "cuda")
    compile_net = flag(cfg.get("compile", False), "compile")
    step_times = [StepTimes()] if compile_net else []
    trainer = make_trainer(cfg, out, [*callbacks, *step_times])  # first: a Trainer option Lightning refuses stops before any data is read
    datamodule = build_datamodule(cfg)
    module = build_module(cfg)
    if cfg.get("init") is not None and ckpt_path is None:  # a resumed run has its own weights
        from ragno.compose.inference import init_weights

        source = init_weights(module.model, cfg.init)
        log.info("init=%s: the network starts from its weights (fresh optimiser, schedule and epochs)", source)
    prepare_network(module.model, channels_last=channels_last, compile=compile_net)
    sigterm = next(c for c in trainer.callbacks if isinstance(c, SaveOnSigterm))
    try:
        with relaunchable_argv():
            trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
    except SIGTERMException:
        raise Stopped(stop_message(sigterm, trainer, out)) from None
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if getattr(v, "numel", lambda: 1)() == 1}
    metrics.setdefault("epoch", float(trainer.current_epoch))
    metrics.setdefault("global_step", float(trainer.global_step))
    if step_times and step_times[0].compile_seconds() is not None:
        metrics["compile_s"] = float(step_times[0].compile_seconds())
    if trainer.is_global_zero:
        write_json(out / "metrics.json", {"preset": cfg.preset, "metrics": metrics})
        classes = tuple(cfg.data.classes)
        wide_console().print(metrics_table(metrics, classes, f"{cfg.preset}: validation BEV AP at IoU 0.5 (%)"))
    return metrics
