"""Divergence: a training step whose loss or gradients have gone wrong stops the run before its weights move.

The rule (``DivergenceGuard``, checked after the backward pass and before the optimiser step, so that a
diverged step never changes the weights that a checkpoint would then save):

* the loss, or any of its logged terms, is not finite; or
* the gradient norm over all parameters is not finite, except under fp16 mixed precision, where the
  gradient scaler skips such a step and lowers its scale by design (counted, not a divergence); or
* after ``warmup`` steps, the loss exceeds ``factor`` times the median of the last ``window`` losses
  (default 100 x the median of 50: a healthy run's spikes stay within 10 x; the issue's lr=1000 run
  reached 1e21).

Then the run stops with ``TrainingDiverged``: one line naming the step, the loss terms, the rule that
fired and the newest checkpoint on disk (written before the divergence: last.ckpt is saved at epoch ends
and every ``checkpoint_every_n_steps``, never with diverged weights), and how to resume from it
(``ckpt_path=last``). ``ragno train`` exits with status 3.
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path
from statistics import median
from typing import Any

import lightning as L
import torch

from ragno.errors import TrainingDiverged


class SaveOnSigterm(L.Callback):
    """On SIGTERM (Lightning's notifier sets ``trainer.received_sigterm``; a scheduler sends it before it
    kills), saves ``last.ckpt`` at the end of the training step in progress, before Lightning stops the
    fit (its ``SIGTERMException`` right after this hook): the same command with ``ckpt_path=last``
    continues exactly from that step (the data module keeps the position in the epoch)."""

    def __init__(self, checkpoints: Path) -> None:
        self.checkpoints = Path(checkpoints)
        self.saved: tuple[Path, int] | None = None

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        if getattr(trainer, "received_sigterm", False) and self.saved is None:
            path = self.checkpoints / "last.ckpt"
            trainer.save_checkpoint(path)
            self.saved = (path, int(trainer.global_step))


def newest_checkpoint(folder: Path) -> tuple[Path | None, int | None]:
    """The most recently written ``*.ckpt`` in ``folder`` and its global step (None when there is none)."""
    ckpts = sorted(folder.glob("*.ckpt"), key=lambda p: p.stat().st_mtime) if folder.is_dir() else []
    if not ckpts:
        return None, None
    try:
        step = int(torch.load(ckpts[-1], map_location="cpu", weights_only=False).get("global_step"))
    except Exception:  # a damaged file: named without its step
        step = None
    return ckpts[-1], step


class DivergenceGuard(L.Callback):
    """Stops training at the first diverged step (module docstring).

    Args:
        checkpoints: the run's checkpoint folder (named in the message).
        factor, window, warmup: the explosion rule; ``factor=None`` keeps only the non-finite checks.
    """

    def __init__(self, checkpoints: Path, factor: float | None = 100.0, window: int = 50, warmup: int = 20) -> None:
        if factor is not None and not float(factor) > 1:
            raise ValueError(f"guard.factor must be > 1 (or null), got {factor}")
        self.checkpoints, self.factor = Path(checkpoints), None if factor is None else float(factor)
        self.window, self.warmup = int(window), int(warmup)
        self.history: deque[float] = deque(maxlen=self.window)
        self.skipped = 0  # fp16 steps with non-finite gradients that the scaler skipped
        self.seen = 0

    def state_dict(self) -> dict[str, Any]:
        return {"history": list(self.history), "skipped": self.skipped, "seen": self.seen}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.history = deque(state.get("history", []), maxlen=self.window)
        self.skipped, self.seen = int(state.get("skipped", 0)), int(state.get("seen", 0))

    def on_before_optimizer_step(self, trainer: L.Trainer, module: L.LightningModule, optimizer: Any) -> None:
        terms: dict[str, float] = getattr(module, "last_loss_terms", None) or {}
        if "loss" not in terms:
            return
        fp16 = "16" in str(trainer.precision) and "bf16" not in str(trainer.precision)
        verdict = divergence(terms, _grad_norm(module), list(self.history) if self.seen >= self.warmup else [], self.factor, fp16)
        if verdict == "skipped":
            self.skipped += 1  # the scaler skips this step and lowers its scale: not a divergence
            return
        if verdict is not None:
            self._stop(trainer, terms, verdict)
        self.history.append(terms["loss"])
        self.seen += 1

    def _stop(self, trainer: L.Trainer, terms: dict[str, float], problem: str) -> None:
        ckpt, step = newest_checkpoint(self.checkpoints)
        shown = ", ".join(f"{k} {v:.4g}" for k, v in terms.items())
        if ckpt is None:
            where = "no checkpoint was written before it (rerun from the start with another recipe: a lower optim.lr"
        else:
            at = f" (step {step})" if step is not None else ""
            where = (f"the last good checkpoint is {ckpt}{at}, untouched: ckpt_path=last resumes from it as it was, "
                     f"init={ckpt} starts a new run from its weights with another recipe (a lower optim.lr")
        raise TrainingDiverged(
            f"training diverged at step {trainer.global_step} (epoch {trainer.current_epoch}): {problem} [{shown}]; the "
            f"step was not taken and nothing was saved; {where}, trainer.gradient_clip_val set)"
        )


def divergence(terms: dict[str, float], grad_norm: float, history: list[float], factor: float | None, fp16: bool = False) -> str | None:
    """What is wrong with one step (module docstring), or None; "skipped" for fp16's non-finite gradients.

    Args:
        terms: the loss (``"loss"``) and its terms; grad_norm: over all parameters, before clipping;
        history: the recent losses the explosion rule compares with (empty: not yet); factor: None = no such rule.
    """
    bad = [k for k, v in terms.items() if not math.isfinite(v)]
    if bad:
        return f"non-finite {', '.join(bad)}"
    if not math.isfinite(grad_norm):
        return "skipped" if fp16 else "non-finite gradient norm"
    if factor is not None and history:
        level = median(history)
        if level > 0 and terms["loss"] > factor * level:
            return f"loss {terms['loss']:.3g} > {factor:g} x the median {level:.3g} of the last {len(history)} steps"
    return None


def _grad_norm(module: torch.nn.Module) -> float:
    norms = [p.grad.detach().float().norm() for p in module.parameters() if p.grad is not None]
    return float(torch.linalg.vector_norm(torch.stack(norms))) if norms else 0.0
