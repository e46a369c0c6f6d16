"""Resumable steps: each ``ragno`` command of a study as its own process, with a log and a test of
whether it is done, and the summary numbers over seeds that the studies' reports print.

Shared by ``ragno study`` (``ragno.tasks.study``, the paper's experiments) and its learning studies
(``ragno.tasks.learning``); neither imports the other's internals.
"""

from __future__ import annotations

import json
import math
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from omegaconf import OmegaConf

from ragno.errors import RagnoError
from ragno.runtime.console import wide_console
from ragno.tasks.train import write_json

TIMES = "times.json"


@dataclass
class Step:
    """One ``ragno`` command of a study: its arguments, its output folder and whether it is done."""

    name: str
    kind: str  # "synth" | "train" | "eval" | "predict"
    args: list[str]
    out: Path
    done: Callable[[], bool]
    log: Path = field(default=Path())

    @property
    def command(self) -> str:
        return "ragno " + " ".join(shlex.quote(a) for a in self.args)


def str_list(node: Any) -> list[str]:
    """A config list (or None) as a list of strings, interpolations resolved."""
    return [str(v) for v in (OmegaConf.to_container(node, resolve=True) if node is not None else [])]


def hydra_list(paths: Sequence[Path]) -> str:
    """Paths as one Hydra list override value: ``["a","b"]``."""
    return "[" + ",".join(f'"{p}"' for p in paths) + "]"


def mtime(p: Path) -> float:
    """The modification time of ``p``; infinity when it does not exist."""
    return p.stat().st_mtime if p.exists() else math.inf


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, sample standard deviation (0 for one value), n) of the finite values; (nan, nan, 0) for none."""
    v = [float(x) for x in values if x is not None and x == x]
    if not v:
        return math.nan, math.nan, 0
    m = sum(v) / len(v)
    sd = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
    return m, sd, len(v)


def run_step(step: Step) -> float:
    """Run one step as its own process, output to its log; returns its seconds.

    Raises:
        RagnoError: the step failed (naming its log).
    """
    step.log.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(step.log, "w") as log:
        log.write(f"$ {step.command}\n")
        log.flush()
        rc = subprocess.call([sys.executable, "-m", "ragno.cli", *step.args],
                             stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    seconds = time.perf_counter() - start
    if rc != 0:
        tail = step.log.read_text().strip().splitlines()[-5:]
        raise RagnoError(f"study step '{step.name}' ({step.kind}) failed with exit code {rc}; log {step.log}:\n  " + "\n  ".join(tail))
    return seconds


def run_steps(
    steps: Sequence[Step], out: Path, force: bool, skip: Callable[[Step], str | None] = lambda st: None, accumulate: bool = False
) -> dict[str, Any]:
    """Run the steps not done yet (all with ``force``), in order, recording each one's seconds and
    command in ``out/times.json``; ``skip(step)`` may give a reason to pass a step over this time.
    ``accumulate``: a training's seconds add to what an earlier, killed invocation recorded. Returns the times."""
    times_path = out / TIMES
    times = json.loads(times_path.read_text()) if times_path.is_file() else {}
    console = wide_console()
    for i, step in enumerate(steps, 1):
        key = f"{step.kind}/{step.name}"
        if step.done() and not force:
            console.print(f"[{i}/{len(steps)}] {step.kind} {step.name}: done, kept ({step.out})")
            continue
        reason = skip(step)
        if reason:
            console.print(f"[{i}/{len(steps)}] {step.kind} {step.name}: {reason}")
            continue
        console.print(f"[{i}/{len(steps)}] {step.kind} {step.name}: running (log {step.log})")
        seconds = run_step(step)
        before = times.get(key, {}).get("seconds", 0.0) if accumulate and step.kind == "train" else 0.0
        times[key] = {"seconds": before + seconds, "command": step.command}
        write_json(times_path, times)
        console.print(f"[{i}/{len(steps)}] {step.kind} {step.name}: {seconds / 60:.1f} min")
    return times


def fmt(values: Sequence[float], scale: float = 100.0) -> str:
    """``mean ± std`` in percent (one value: the value alone; none: "-")."""
    m, s, n = mean_std(values)
    if n == 0:
        return "-"
    return f"{scale * m:.1f}" if n == 1 else f"{scale * m:.1f} ± {scale * s:.1f}"
