"""Benchmark of ``ragno.evaluation.metrics.BEVAveragePrecision``: seconds to evaluate a KITTI-val-sized split.

Synthetic frames shaped like KITTI val (3769 frames): up to 15 ground-truth boxes each (about 70%
Car, 15% Pedestrian, 5% Cyclist, 10% ``IGNORE``), up to 4 DontCare regions, and a fixed number of
proposals (20, the paper's K): jittered copies of the ground truth, duplicates and clutter. The
frames go through ``update`` in batches, as in an evaluation loop, then ``compute``; data generation
is not timed. Times are the median over repeats.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from typing import Any

import torch
from torch import Tensor

from ragno.errors import ConfigError
from ragno.evaluation.metrics import BEVAveragePrecision
from ragno.models.decode import Proposals
from ragno.structures import IGNORE, Boxes

#: A KITTI-like camera at the LiDAR origin looking along x (f = 720 px, 1242 x 375 image).
LIDAR_TO_IMAGE = torch.tensor(
    [[621.0, -720.0, 0.0, 0.0], [187.5, 0.0, -720.0, 0.0], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64
)


def synthetic_frames(frames: int, proposals: int, seed: int = 0) -> tuple[list[Proposals], list[Boxes], list[Tensor]]:
    """KITTI-val-like frames (module docstring): per frame ``Proposals``, ``Boxes`` and DontCare Tensor[D, 4]."""
    g = torch.Generator().manual_seed(seed)
    ps, ts, dcs = [], [], []
    label_choices = torch.tensor([0] * 14 + [1] * 3 + [2] + [IGNORE] * 2)
    for _ in range(frames):
        n = int(torch.randint(0, 16, (1,), generator=g))
        x = 5 + 45 * torch.rand(n, generator=g)
        center = torch.stack([x, (torch.rand(n, generator=g) - 0.5) * x, torch.full((n,), -0.9)], dim=1)
        label = label_choices[torch.randint(0, len(label_choices), (n,), generator=g)]
        size = torch.where((label == 0)[:, None], torch.tensor([3.9, 1.6, 1.5]), torch.tensor([0.8, 0.6, 1.7]))
        ts.append(Boxes.create(center, size, (torch.rand(n, generator=g) - 0.5) * 6.28, label))
        n_copy = min(n, proposals)
        side = torch.hypot(size[:n_copy, 0], size[:n_copy, 1])
        n_fp = proposals - n_copy
        xf = 5 + 45 * torch.rand(n_fp, generator=g)
        pc = torch.cat([center[:n_copy, :2] + 0.3 * torch.randn(n_copy, 2, generator=g),
                        torch.stack([xf, (torch.rand(n_fp, generator=g) - 0.5) * xf], dim=1)])
        ps_side = torch.cat([side * (0.8 + 0.4 * torch.rand(n_copy, generator=g)), 1 + 4 * torch.rand(n_fp, generator=g)])
        ps_label = torch.cat([label[:n_copy].clamp(min=0), torch.randint(0, 3, (n_fp,), generator=g)])
        score = torch.rand(proposals, generator=g)
        order = score.argsort(descending=True)
        ps.append(Proposals(pc[order], ps_side[order], score[order], ps_label[order]))
        d = int(torch.randint(0, 5, (1,), generator=g))
        uv = torch.rand(d, 2, generator=g) * torch.tensor([1142.0, 300.0])
        dcs.append(torch.cat([uv, uv + 10 + 90 * torch.rand(d, 2, generator=g)], dim=1))
    return ps, ts, dcs


def _to(value: Any, device: torch.device) -> Any:
    return value.to(device) if isinstance(value, Tensor) else value


def run(frames: int = 3769, proposals: int = 20, batch_size: int = 8, repeats: int = 3,
        device: str = "cpu", interpolation: str = "r40", seed: int = 0, threads: int | None = None) -> dict:
    """Time ``update`` (in batches) and ``compute`` of ``BEVAveragePrecision`` on synthetic frames.

    ``threads``: ``torch.set_num_threads`` during the run (restored afterwards); default unchanged.

    Returns:
        ``{"frames", "proposals", "gt_boxes", "dontcare", "batch_size", "repeats", "device",
        "interpolation", "threads", "update_s", "compute_s", "total_s", "result": {"AP/...": float,
        "mAP": float}}``; times (s) are medians over ``repeats``.
    """
    if frames < 1 or proposals < 1 or batch_size < 1 or repeats < 1:
        raise ConfigError(f"bench metric: frames, proposals, batch_size and repeats must be >= 1, got "
                        f"{frames}, {proposals}, {batch_size}, {repeats}")
    dev = torch.device(device)
    ps, ts, dcs = synthetic_frames(frames, proposals, seed)
    ps = [Proposals(p.center.to(dev), p.side.to(dev), p.score.to(dev), p.label.to(dev)) for p in ps]
    ts = [Boxes(**{f.name: _to(getattr(t, f.name), dev) for f in dataclasses.fields(t)}) for t in ts]
    dcs = [d.to(dev) for d in dcs]
    P = LIDAR_TO_IMAGE.to(dev)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def once() -> tuple[float, float, dict[str, float]]:
        metric = BEVAveragePrecision(interpolation=interpolation).to(dev)
        sync()
        t0 = time.perf_counter()
        for i in range(0, frames, batch_size):
            n = len(ps[i:i + batch_size])
            metric.update(ps[i:i + batch_size], ts[i:i + batch_size], dcs[i:i + batch_size], P.expand(n, 3, 4))
        sync()
        t1 = time.perf_counter()
        values = {k: float(v) for k, v in metric.compute().items()}
        sync()
        return t1 - t0, time.perf_counter() - t1, values

    updates, computes, result = [], [], {}
    saved_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        used_threads = torch.get_num_threads()
        once()  # warm-up
        for _ in range(repeats):
            u, c, result = once()
            updates.append(u)
            computes.append(c)
    finally:
        torch.set_num_threads(saved_threads)
    return dict(
        frames=frames,
        proposals=proposals,
        gt_boxes=sum(len(t) for t in ts),
        dontcare=sum(len(d) for d in dcs),
        batch_size=batch_size,
        repeats=repeats,
        device=str(dev) if dev.type != "cuda" else torch.cuda.get_device_name(dev),
        interpolation=interpolation,
        threads=used_threads,
        update_s=statistics.median(updates),
        compute_s=statistics.median(computes),
        total_s=statistics.median(u + c for u, c in zip(updates, computes)),
        result=result,
    )


def print_report(result: dict, console: Any = None) -> None:
    """Print ``run``'s result as a rich table."""
    from rich.table import Table

    from ragno.runtime.console import wide_console

    console = console or wide_console()
    table = Table(title=(
        f"BEVAveragePrecision ({result['interpolation']}) on {result['frames']} frames x {result['proposals']} "
        f"proposals, {result['gt_boxes']} boxes, {result['dontcare']} DontCare; {result['device']}, "
        f"{result['threads']} thread(s), batches of {result['batch_size']}, median of {result['repeats']}"
    ))
    for col in ("update s", "compute s", "total s", *result["result"].keys()):
        table.add_column(col, justify="right")
    table.add_row(f"{result['update_s']:.3f}", f"{result['compute_s']:.3f}", f"{result['total_s']:.3f}",
                  *(f"{v:.4f}" for v in result["result"].values()))
    console.print(table)


def run_from_config(cfg: Any) -> dict:
    """A ``ragno bench metric`` task: ``cfg`` has ``frames``, ``proposals`` (others optional)."""
    threads = cfg.get("threads", None)
    result = run(int(cfg.frames), int(cfg.proposals), int(cfg.get("batch_size", 8)), int(cfg.get("repeats", 3)),
                 str(cfg.get("device", "cpu")), str(cfg.get("interpolation", "r40")),
                 threads=None if threads is None else int(threads))
    print_report(result)
    return result


def main(argv: list[str] | None = None) -> None:
    """``python -m ragno.bench.metric [--frames 3769] [--proposals 20] [--device cuda] ...``."""
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=3769)
    p.add_argument("--proposals", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--interpolation", default="r40")
    p.add_argument("--threads", type=int, default=None)
    a = p.parse_args(argv)
    print_report(run(a.frames, a.proposals, a.batch_size, a.repeats, a.device, a.interpolation, threads=a.threads))


if __name__ == "__main__":
    main()
