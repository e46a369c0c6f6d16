"""Opt-in speed options of train, eval and predict: channels-last weights and ``torch.compile``.

``compile=true`` compiles the network's dense stages in place (``nn.Module.compile``: the state-dict
keys stay those of the eager network, so checkpoints are the same either way): the outermost FPN cores
and heads (the image branch's, the BEV core, the class and regression heads), PointPillars' backbone
and its convolution heads, where the FLOPs are and every shape is the same from sample to sample.
The per-voxel stages (encoders, per-voxel layers, the scatter to the BEV grid, the image sampling)
stay eager: their row count changes with every sample, and compiling the whole network with dynamic
shapes took over 10 minutes on this 2-core CPU and then failed inside inductor (torch 2.13, Cam_few,
width 8). The first call pays the compile time, and a new image size may pay again; ``CallTimes`` keeps
each call's seconds so that the commands report the first call against the median of the later ones.

Decision: off by default everywhere. The compile time is paid in every process (on this 2-core CPU,
a busy one: 230 s for the first training step of a width-8 Cam_few, 10 s for its first forward in
``ragno predict``), and whether the compiled stages are faster afterwards depends on the machine:
``ragno bench model bench.compile=true`` prints both before a long run is started with it.
"""

from __future__ import annotations

import logging
import statistics
import time
from dataclasses import dataclass, field
from typing import Any

import lightning as L
import torch
from torch import nn

from ragno.errors import ConfigError

log = logging.getLogger(__name__)


def flag(value: Any, option: str) -> bool:
    """A true/false option's value; anything else is a ConfigError naming ``option``."""
    if isinstance(value, bool):
        return value
    raise ConfigError(f"{option} must be true or false, got {value!r}")


def dense_modules(net: nn.Module) -> list[nn.Module]:
    """The outermost submodules of ``net`` that work on dense maps (module docstring), in module order."""
    from ragno.models.fpn import FPNCore, FPNHead
    from ragno.models.pointpillars import PillarBackbone

    found: list[nn.Module] = []

    def visit(module: nn.Module) -> None:
        for child in module.children():
            if isinstance(child, (FPNCore, FPNHead, PillarBackbone, nn.Conv2d)):
                found.append(child)
            else:
                visit(child)

    visit(net)
    return found


def channels_last_choice(value: Any, option: str, device_type: str) -> bool:
    """``channels_last``'s value: true, false, or auto = on the CPU only.

    Decision (auto): channels-last weights made every network faster on this CPU, one thread (Cam_few
    at the paper scale, full frame: 1.59 -> 1.46 s; training steps at ``scale=cpu`` 1.0-1.1x), as the
    max-pools and the convolutions' own layout conversions get cheaper; on a GPU that is not measured
    yet (``scripts/gpu_check.sh`` measures both), so auto leaves CUDA as PyTorch's default.
    """
    if value == "auto":
        return device_type == "cpu"
    if isinstance(value, bool):
        return value
    raise ConfigError(f"{option} must be true, false or auto, got {value!r}")


def prepare_network(net: nn.Module, channels_last: bool = False, compile: bool = False) -> nn.Module:
    """``net`` in place: its weights in channels-last memory format, and/or its dense stages compiled.

    Returns ``net`` itself (same parameters, same state-dict keys).
    """
    if channels_last:
        net.to(memory_format=torch.channels_last)
    if compile:
        for module in dense_modules(net):
            module.compile()
    return net


@dataclass
class CallTimes:
    """Seconds of each call of a network (``add``), for the compile-time line of a command's report."""

    seconds: list[float] = field(default_factory=list)

    def add(self, seconds: float) -> None:
        self.seconds.append(float(seconds))

    def summary(self, what: str = "call") -> str:
        """One line: the first call against the median of the later ones (the compile time is their difference)."""
        if not self.seconds:
            return f"torch.compile: no {what} ran"
        first = self.seconds[0]
        if len(self.seconds) == 1:
            return f"torch.compile: the first {what} took {first:.1f} s (compiling included); no later {what} to compare"
        rest = statistics.median(self.seconds[1:])
        return (
            f"torch.compile: the first {what} took {first:.1f} s, the later ones {rest:.3f} s (median of "
            f"{len(self.seconds) - 1}): about {max(first - rest, 0.0):.1f} s of compiling"
        )


class StepTimes(L.Callback):
    """Times each training step; at the end of fit logs ``CallTimes.summary`` (``ragno train compile=true``)
    and keeps the figures in ``times`` (metrics.json's ``compile_s``: the first step less the median)."""

    def __init__(self) -> None:
        self.times = CallTimes()
        self._start: float | None = None

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int) -> None:
        self._start = time.perf_counter()

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int) -> None:
        if self._start is not None:
            if pl_module.device.type == "cuda":
                torch.cuda.synchronize(pl_module.device)
            self.times.add(time.perf_counter() - self._start)
            self._start = None

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero:
            log.info(self.times.summary("training step"))

    def compile_seconds(self) -> float | None:
        """The first step's seconds less the later steps' median (None with fewer than 2 steps)."""
        s = self.times.seconds
        if len(s) < 2:
            return None
        return max(s[0] - statistics.median(s[1:]), 0.0)
