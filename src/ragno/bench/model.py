"""``ragno bench model``: parameter count and time per sample of a composed network.

Inputs are random but shaped like real ones: ``bench.voxels`` non-empty voxels spread over the
grid, with plausible NDT features, main pixels inside the image.
"""

from __future__ import annotations

import statistics
import time
from contextlib import nullcontext
from typing import Any

import torch
from omegaconf import DictConfig

from ragno.data.build import grid_from_config
from ragno.data.grid import BEVGrid
from ragno.structures import Batch


def random_batch(grid: BEVGrid, hw: tuple[int, int], voxels: int, num_classes: int, device: str, seed: int = 0) -> Batch:
    """One sample of ``voxels`` random distinct cells with NDT-like features and targets of zeros."""
    g = torch.Generator().manual_seed(seed)
    v = min(voxels, grid.nx * grid.ny)
    cells = torch.randperm(grid.nx * grid.ny, generator=g)[:v]
    coords = torch.stack([torch.zeros(v, dtype=torch.long), cells // grid.ny, cells % grid.ny], 1)
    xc, yc = grid.cell_center(coords[:, 1], coords[:, 2])
    feats = torch.zeros(v, 15)
    feats[:, 0], feats[:, 1], feats[:, 2] = xc, yc, -1.0
    feats[:, 3:9] = torch.rand(v, 6, generator=g) * 1e-3
    feats[:, 9:12], feats[:, 12:15] = feats[:, 0:3] - 0.02, feats[:, 0:3] + 0.02
    h, w = hw
    nx, ny = grid.out_shape
    batch = Batch(
        images=torch.rand(1, 3, h, w, generator=g),
        image_sizes=torch.tensor([[h, w]]),
        lidar_to_image=torch.zeros(1, 3, 4),
        voxel_features=feats,
        voxel_num_points=torch.randint(1, 10, (v,), generator=g),
        voxel_coords=coords,
        main_pixels=torch.rand(v, 2, generator=g) * torch.tensor([w - 1.0, h - 1.0]),
        boxes=[],
        dontcare=[],
        infos=[],
        grouped_points=None,
        grouped_mask=None,
        heatmap=torch.zeros(1, num_classes, nx, ny),
        regression=torch.zeros(1, 3, nx, ny),
        positive=torch.zeros(1, nx, ny, dtype=torch.bool),
    )
    return batch.to(device)


def _time(fn, repeats: int, device: str) -> float:
    """Median seconds of ``fn()`` over ``repeats`` runs after one warm-up run."""
    fn()
    times = []
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def run(cfg: DictConfig) -> dict[str, Any]:
    """Measure the network of ``cfg`` (see the module docstring)."""
    from ragno.build import build_network
    from ragno.models.losses import RPNLoss

    b = cfg.bench
    if b.threads is not None:
        torch.set_num_threads(int(b.threads))
    device = str(b.device)
    grid = grid_from_config(cfg)
    net = build_network(cfg).to(device)
    if b.channels_last:
        net = net.to(memory_format=torch.channels_last)
    params = {k: sum(p.numel() for p in m.parameters()) for k, m in net.named_children()}
    amp = torch.autocast(device.split(":")[0], dtype=torch.bfloat16) if str(b.precision) == "bf16" else nullcontext()
    loss = RPNLoss()
    nc = len(cfg.data.classes)
    crop = random_batch(grid, tuple(b.crop), int(b.voxels), nc, device)
    full = random_batch(grid, tuple(b.full), int(b.voxels), nc, device)

    def forward(batch: Batch) -> None:
        with torch.no_grad(), amp:
            net(batch)

    def train_step() -> None:
        net.zero_grad(set_to_none=True)
        with amp:
            out = net(crop)
        loss(out, crop).total.backward()

    net.eval()
    t_crop = _time(lambda: forward(crop), int(b.repeats), device)
    t_full = _time(lambda: forward(full), int(b.repeats), device)
    net.train()
    t_train = _time(train_step, int(b.repeats), device)
    return {
        "preset": str(cfg.preset),
        "parameters": int(sum(params.values())),
        "parameters_by_part": params,
        "grid": [grid.nx, grid.ny],
        "width": int(cfg.net.width),
        "device": device,
        "threads": torch.get_num_threads(),
        "precision": str(b.precision),
        "voxels": int(b.voxels),
        "forward_crop_s": t_crop,
        "forward_backward_crop_s": t_train,
        "forward_full_s": t_full,
        "full_frames_per_s": 1.0 / t_full,
    }


def print_report(r: dict[str, Any]) -> None:
    from rich.table import Table

    from ragno.console import wide_console

    parts = ", ".join(f"{k} {v:,}" for k, v in r["parameters_by_part"].items())
    table = Table(title=f"{r['preset']}: {r['parameters']:,} parameters ({parts}); grid {r['grid'][0]} x {r['grid'][1]}, "
                        f"width {r['width']}, {r['voxels']} voxels; {r['device']}, {r['threads']} thread(s), {r['precision']}")
    for col in ("forward, crop (s)", "forward + backward, crop (s)", "forward, full frame (s)", "full frames / s"):
        table.add_column(col, justify="right")
    table.add_row(f"{r['forward_crop_s']:.3f}", f"{r['forward_backward_crop_s']:.3f}", f"{r['forward_full_s']:.3f}",
                  f"{r['full_frames_per_s']:.2f}")
    wide_console().print(table)


def run_from_config(cfg: DictConfig) -> dict[str, Any]:
    result = run(cfg)
    print_report(result)
    return result
