"""``ragno bench pipeline``: samples per second per core of the training input pipeline, stage by stage.

What ``ragno train`` runs per sample in a DataLoader worker (``PipelineDataset[(epoch, index)]``, then
``collate``) is timed in this one process on ``bench.threads`` torch threads (1: a DataLoader worker's
setting), stage by stage:

* ``read``: ``reader[index]`` (points, image, calibration and labels from disk);
* every configured stage, named by its class: the field-of-view filter, the training trim, and each
  stage of the augmentation (``Augment``'s stages one by one: ``LabelCrop``, ``HorizontalFlip``,
  ``ColorJitter``), with the sample's generator ``sample_generator(seed, index, epoch)``;
* ``voxelise`` (NDT features, main points and their pixels), ``targets`` (labelled samples only);
* ``collate``: each batch of ``data.loader.batch_size`` samples into a ``Batch``, its time shared equally
  by the batch's samples.

The keys are those training uses: each of ``bench.repeats`` epochs visits the first ``bench.frames``
frames of the split in the training sampler's order for that epoch (``EpochSampler``), so augmentation
draws what it draws in training. ``bench.clock=cpu`` (the default) times CPU seconds of this process
(``time.process_time``: seconds of a core, whatever else the machine runs; reading a file that is not
in the page cache waits without counting); ``wall`` times elapsed seconds. Both are recorded.

Per stage: mean seconds per sample (its total over the samples divided by their number), the median,
the total, its share of the whole and samples per second per core; the whole is the sum of the stages
(its median is the median of the samples' sums). With ``bench.model=true`` the configured network's
training step (forward + backward of the loss) is timed on the first real batch of the pipeline, and
the loader workers a trainer needs are estimated as ceil(trainer samples/s / pipeline samples/s per
core): for that CPU trainer, and for ``bench.gpu_samples_per_s`` (the rate ``ragno bench model
bench.device=cuda`` prints for a GPU). ``bench.json=PATH`` writes every figure.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from typing import Any, Callable, Sequence

import torch
from omegaconf import DictConfig

from ragno.data.build import build_dataset, split_label
from ragno.data.collate import collate
from ragno.data.pipeline import PipelineDataset, Stage, sample_generator, split_key
from ragno.data.sampler import EpochSampler
from ragno.errors import ConfigError, DataError
from ragno.runtime.threads import apply_cpu_threads
from ragno.structures import Batch, ProcessedSample

CLOCKS = ("cpu", "wall")


def flat_stages(stages: Sequence[Stage]) -> list[Stage]:
    """``stages`` with each composite stage (one with a ``stages`` list, as ``Augment``) replaced by its
    stages in order: the same calls on the same generator, so the same sample."""
    out: list[Stage] = []
    for stage in stages:
        inner = getattr(stage, "stages", None)
        if isinstance(inner, (list, tuple)):
            out += flat_stages(inner)
        else:
            out.append(stage)
    return out


def stage_names(dataset: PipelineDataset) -> list[str]:
    """The rows of the table, in pipeline order: read, each stage's class name (a repeated one
    numbered: ``ColorJitter #2``), voxelise, targets, collate."""
    names, seen = [], {}
    for stage in flat_stages(dataset.stages):
        name = type(stage).__name__
        seen[name] = seen.get(name, 0) + 1
        names.append(name if seen[name] == 1 else f"{name} #{seen[name]}")
    return ["read", *names, "voxelise", "targets", "collate"]


def _now() -> tuple[float, float]:
    return time.process_time(), time.perf_counter()


def timed_item(dataset: PipelineDataset, key: Any, stages: Sequence[Stage]) -> tuple[ProcessedSample, list[tuple[float, float]]]:
    """``dataset[key]`` (``stages``: ``flat_stages(dataset.stages)``) with the (CPU, wall) seconds of
    read, each stage, voxelise and targets (0 for an unlabelled sample), in that order."""
    index, epoch = split_key(key, dataset.train)
    times: list[tuple[float, float]] = []

    def lap(t0: tuple[float, float]) -> tuple[float, float]:
        t1 = _now()
        times.append((t1[0] - t0[0], t1[1] - t0[1]))
        return t1

    t = _now()
    g = sample_generator(dataset.seed, index, epoch)
    s = dataset.reader[index]
    t = lap(t)
    for stage in stages:
        s = stage(s, g)
        t = lap(t)
    voxels = dataset.voxelize(s)
    t = lap(t)
    targets = dataset.targets(s.boxes) if (dataset.targets is not None and s.has_labels) else None
    lap(t)
    return ProcessedSample(sample=s, voxels=voxels, targets=targets), times


def epoch_keys(dataset: PipelineDataset, frames: int, epoch: int, seed: int) -> list[tuple[int, int]]:
    """The (epoch, index) keys of the training sampler's order for ``epoch``, frames < ``frames`` only."""
    sampler = EpochSampler(dataset, seed=seed, shuffle=True)
    return [(epoch, i) for i in sampler.indices(epoch) if i < frames]


def summarise(names: Sequence[str], per_stage: Sequence[Sequence[float]]) -> dict[str, Any]:
    """Figures of one clock: ``per_stage[k][j]`` is stage k's seconds on sample j.

    Each stage: ``total_s``, ``per_sample_s`` (total / samples), ``median_s``, ``share`` (of the whole's
    per-sample time), ``samples_per_s`` (1 / per_sample_s; None for a stage that took no time). The
    whole: ``total_s`` and ``per_sample_s`` are the sums of the stages' (in row order), ``median_s`` the
    median of the samples' sums.
    """
    n = len(per_stage[0])
    rows = [{"name": name, "total_s": sum(ts), "per_sample_s": sum(ts) / n, "median_s": statistics.median(ts)}
            for name, ts in zip(names, per_stage)]
    whole = {
        "name": "total",
        "total_s": sum(r["total_s"] for r in rows),
        "per_sample_s": sum(r["per_sample_s"] for r in rows),
        "median_s": statistics.median([sum(col) for col in zip(*per_stage)]),
    }
    for r in (*rows, whole):
        r["share"] = r["per_sample_s"] / whole["per_sample_s"] if whole["per_sample_s"] > 0 else None
        r["samples_per_s"] = 1.0 / r["per_sample_s"] if r["per_sample_s"] > 0 else None
    return {"stages": rows, "total": whole}


def _train_step(module: Any, batch: Batch) -> Callable[[], None]:
    net, loss = module.model, module.loss

    def step() -> None:
        net.zero_grad(set_to_none=True)
        loss(net(batch), batch).total.backward()

    return step


def time_model(cfg: DictConfig, batch: Batch, warmup: int, steps: int) -> dict[str, Any]:
    """Seconds of the configured network's training step (forward + loss + backward) on ``batch``, CPU,
    at the current thread count: ``steps`` timed runs after ``warmup`` untimed ones."""
    from ragno.compose.build import build_module

    module = build_module(cfg)
    module.train()
    step = _train_step(module, batch)
    for _ in range(max(0, warmup)):
        step()
    times = []
    for _ in range(max(1, steps)):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    median = statistics.median(times)
    return {
        "preset": str(cfg.preset),
        "device": "cpu",
        "threads": torch.get_num_threads(),
        "batch_size": batch.size,
        "warmup": max(0, warmup),
        "steps": max(1, steps),
        "step_s": times,
        "median_step_s": median,
        "samples_per_s": batch.size / median,
    }


def workers_needed(trainer_samples_per_s: float, pipeline_samples_per_s: float) -> int:
    """Loader workers (one core each) that keep up with a trainer: ceil(trainer rate / pipeline rate)."""
    return math.ceil(trainer_samples_per_s / pipeline_samples_per_s)


def _frames(b: DictConfig, available: int, split: str) -> int:
    if available < 1:
        raise DataError(f"split={split} has no frames")
    frames = b.get("frames")
    if frames is None:
        return min(available, int(b.get("max_frames", 50)))
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ConfigError(f"bench.frames must be a positive integer or null (all of the split, at most bench.max_frames), got {frames!r}")
    return min(frames, available)


def _positive(b: DictConfig, key: str, default: int) -> int:
    value = b.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"bench.{key} must be a positive integer, got {value!r}")
    return int(value)


def run(cfg: DictConfig, progress: Callable[[int, int], Any] | None = None) -> dict[str, Any]:
    """Measure ``cfg``'s training pipeline (and network): see the module docstring.

    ``progress``: called with (samples done, samples in all) after each sample (a progress bar).
    """
    b = cfg.bench
    clock = str(b.get("clock", "cpu"))
    if clock not in CLOCKS:
        raise ConfigError(f"bench.clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
    repeats = _positive(b, "repeats", 2)
    batch_size = int(cfg.data.loader.batch_size)
    if batch_size < 1:
        raise ConfigError(f"data.loader.batch_size must be >= 1, got {batch_size}")
    saved_threads = torch.get_num_threads()
    try:
        threads = apply_cpu_threads(b.get("threads", 1), 0, "bench.threads")
        split = str(cfg.get("split", "train"))
        dataset = build_dataset(cfg, split, train=True)  # a synthetic dataset's cache is made here
        frames = _frames(b, len(dataset), split)
        stages = flat_stages(dataset.stages)
        names = stage_names(dataset)
        seed = int(cfg.get("seed", 0))
        for i in range(min(int(b.get("warmup", 1)), frames)):  # untimed: imports, first-call caches
            collate([dataset[(0, i)]])
        per_sample: list[list[tuple[float, float]]] = []  # [sample][stage] (cpu, wall)
        first_batch: Batch | None = None
        for epoch in range(repeats):
            keys = epoch_keys(dataset, frames, epoch, seed)
            for start in range(0, len(keys), batch_size):
                items, rows = [], []
                for key in keys[start:start + batch_size]:
                    item, times = timed_item(dataset, key, stages)
                    items.append(item)
                    rows.append(times)
                    if progress is not None:
                        progress(len(per_sample) + len(rows), frames * repeats)
                t0 = _now()
                batch = collate(items)
                t1 = _now()
                share = ((t1[0] - t0[0]) / len(items), (t1[1] - t0[1]) / len(items))
                per_sample += [[*times, share] for times in rows]
                if first_batch is None:
                    first_batch = batch
        by_clock = {
            c: summarise(names, [[s[k][j] for s in per_sample] for k in range(len(names))])
            for j, c in enumerate(CLOCKS)
        }
        chosen = by_clock[clock]
        rate = chosen["total"]["samples_per_s"]
        result: dict[str, Any] = {
            "data": str(cfg.data.get("name", "?")),
            "split": split_label(split),
            "reader": type(dataset.reader).__name__,
            "preset": str(cfg.preset),
            "frames": frames,
            "split_frames": len(dataset),
            "repeats": repeats,
            "samples": len(per_sample),
            "batch_size": batch_size,
            "threads": threads,
            "clock": clock,
            "stages": chosen["stages"],
            "total": chosen["total"],
            "by_clock": by_clock,
            "pipeline_samples_per_s_per_core": rate,
            "model": None,
            "workers": [],
        }
        if b.get("model", True) and first_batch is not None:
            model_threads = b.get("model_threads")
            if model_threads is not None:
                apply_cpu_threads(model_threads, 0, "bench.model_threads")
            if first_batch.heatmap is None:
                result["model"] = {"skipped": f"split={split} is unlabelled: no training step"}
            else:
                m = time_model(cfg, first_batch, int(b.get("model_warmup", 1)), _positive(b, "model_steps", 3))
                result["model"] = m
                if rate:
                    result["workers"].append({
                        "trainer": f"{m['preset']} forward + backward measured here, cpu, {m['threads']} thread(s)",
                        "samples_per_s": m["samples_per_s"],
                        "workers": workers_needed(m["samples_per_s"], rate),
                    })
        gpu = b.get("gpu_samples_per_s")
        if gpu is not None:
            if isinstance(gpu, bool) or not isinstance(gpu, (int, float)) or gpu <= 0:
                raise ConfigError(f"bench.gpu_samples_per_s must be a positive number (samples/s of a GPU trainer) or null, got {gpu!r}")
            if rate:
                result["workers"].append({"trainer": "a GPU trainer, bench.gpu_samples_per_s", "samples_per_s": float(gpu),
                                          "workers": workers_needed(float(gpu), rate)})
        return result
    finally:
        torch.set_num_threads(saved_threads)


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:.3f}"


def _rate(x: float | None) -> str:
    return "-" if x is None else f"{x:,.1f}"


def _share(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def table_cells(row: dict[str, Any]) -> list[str]:
    """A stage's (or the total's) cells as printed: stage, ms per sample, median ms, total s, share, samples/s."""
    return [row["name"], _ms(row["per_sample_s"]), _ms(row["median_s"]), f"{row['total_s']:.3f}",
            _share(row["share"]), _rate(row["samples_per_s"])]


def worker_line(w: dict[str, Any], pipeline_rate: float) -> str:
    return (f"a trainer at {w['samples_per_s']:,.1f} samples/s ({w['trainer']}) needs about "
            f"ceil({w['samples_per_s']:,.1f} / {pipeline_rate:,.1f}) = {w['workers']} loader worker{'s' if w['workers'] != 1 else ''}")


def print_report(r: dict[str, Any], console: Any = None) -> None:
    """Print ``run``'s figures: the stage table, the model's rate and the worker estimates."""
    from rich.table import Table

    from ragno.runtime.console import wide_console

    console = console or wide_console()
    clock = "CPU seconds of this process" if r["clock"] == "cpu" else "wall seconds"
    table = Table(title=(
        f"Training input pipeline: data={r['data']} split={r['split']} ({r['reader']}), {r['preset']}; "
        f"{r['frames']} of {r['split_frames']} frames x {r['repeats']} epoch(s) = {r['samples']} samples, "
        f"batches of {r['batch_size']}; {r['threads']} thread(s), {clock}"))
    for col in ("stage", "ms per sample", "median ms", "total s", "share of the total", "samples / s per core"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    for i, row in enumerate(r["stages"]):
        table.add_row(*table_cells(row), end_section=i == len(r["stages"]) - 1)
    table.add_row(*table_cells(r["total"]), style="bold")
    console.print(table)
    wall = r["by_clock"]["wall"]["total"] if r["clock"] == "cpu" else r["by_clock"]["cpu"]["total"]
    other = "wall" if r["clock"] == "cpu" else "CPU"
    console.print(f"pipeline: {_rate(r['pipeline_samples_per_s_per_core'])} samples/s per core "
                  f"({other} clock: {_ms(wall['per_sample_s'])} ms per sample)")
    m = r.get("model")
    if m and "skipped" in m:
        console.print(f"model: {m['skipped']}")
    elif m:
        console.print(f"model: {m['preset']} forward + backward on a batch of {m['batch_size']} from this pipeline, "
                      f"cpu, {m['threads']} thread(s): {m['median_step_s']:.3f} s per step (median of {m['steps']} "
                      f"after {m['warmup']} warm-up), {m['samples_per_s']:,.1f} samples/s")
    for w in r["workers"]:
        console.print(worker_line(w, r["pipeline_samples_per_s_per_core"]))


def write_json(cfg: DictConfig, r: dict[str, Any]) -> None:
    """With ``bench.json=PATH``: every figure of ``run`` written atomically to PATH."""
    path = cfg.bench.get("json")
    if not path:
        return
    from ragno.data.io import write_text_atomic

    write_text_atomic(str(path), json.dumps(r, indent=2) + "\n")
    print(f"wrote {path}")


def run_from_config(cfg: DictConfig) -> dict[str, Any]:
    """``ragno bench pipeline``: measure, print, and write ``bench.json``."""
    from ragno.runtime.console import wide_console

    console = wide_console()
    show = bool(cfg.bench.get("progress", True)) and console.is_terminal
    if show:
        from rich.progress import Progress

        with Progress(console=console, transient=True) as bar:
            task = bar.add_task("timing the pipeline (samples)", total=None)
            result = run(cfg, progress=lambda done, total: bar.update(task, completed=done, total=total))
    else:
        result = run(cfg)
    print_report(result, console)
    write_json(cfg, result)
    return result
