"""``ragno bench model``: parameter count, layer shapes and time per sample of a composed network.

Inputs are random but shaped like real ones: ``bench.voxels`` non-empty voxels spread over the
grid, with plausible NDT features, main pixels inside the image, and (for point-based encoders such
as PointPillars' PFN, ``voxel.max_group``) up to ``max_group`` raw points inside each voxel's column.

``bench.layers=true`` prints every module's output shape and parameters on the full-frame sample
(modules up to ``bench.layer_depth`` levels deep). ``compare=[cam_few, ...]`` also measures those
presets with the same overrides and prints a table of full-frame inference times with their ratio
to the first (``ragno bench model model=pp_all compare=[cam_few]``).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from contextlib import nullcontext
from typing import Any, Sequence

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig
from torch import Tensor, nn

from ragno.data.build import grid_from_config
from ragno.data.errors import DataError
from ragno.data.grid import BEVGrid
from ragno.structures import Batch, Boxes


def random_batch(
    grid: BEVGrid, hw: tuple[int, int], voxels: int, num_classes: int, device: str, seed: int = 0, max_group: int | None = None
) -> Batch:
    """One sample of ``voxels`` random distinct cells with NDT-like features and targets of zeros.

    ``max_group``: also ``grouped_points`` [V, max_group, 4] / ``grouped_mask`` with each voxel's
    first min(count, max_group) points uniform in its column (z in [-2, 0] m, intensity in [0, 1]).
    """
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
    num_points = torch.randint(1, 10, (v,), generator=g)
    grouped = grouped_mask = None
    if max_group:
        k = int(max_group)
        grouped_mask = torch.arange(k)[None, :] < num_points[:, None]
        grouped = torch.rand(v, k, 4, generator=g)
        grouped[..., 0] = xc[:, None] + (grouped[..., 0] - 0.5) * grid.cell
        grouped[..., 1] = yc[:, None] + (grouped[..., 1] - 0.5) * grid.cell
        grouped[..., 2] = grouped[..., 2] * 2 - 2
        grouped = grouped * grouped_mask[..., None]
    batch = Batch(
        images=torch.rand(1, 3, h, w, generator=g),
        image_sizes=torch.tensor([[h, w]]),
        lidar_to_image=torch.zeros(1, 3, 4),
        voxel_features=feats,
        voxel_num_points=num_points,
        voxel_coords=coords,
        main_pixels=torch.rand(v, 2, generator=g) * torch.tensor([w - 1.0, h - 1.0]),
        boxes=[Boxes.empty()],
        dontcare=[torch.zeros(0, 4)],
        infos=[],
        grouped_points=grouped,
        grouped_mask=grouped_mask,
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


def _shape(x: Any) -> str:
    """A module output's shape for people: [1, 64, 156, 156]; lists and dataclasses field by field."""
    if isinstance(x, Tensor):
        return str(list(x.shape))
    if isinstance(x, (list, tuple)):
        return ", ".join(_shape(v) for v in x)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        values = {f.name: getattr(x, f.name) for f in dataclasses.fields(x)}
        return "; ".join(f"{k} {_shape(v)}" for k, v in values.items() if isinstance(v, (Tensor, list, tuple)))
    return type(x).__name__


def layer_shapes(net: nn.Module, batch: Batch, depth: int = 3) -> list[dict[str, Any]]:
    """Output shape and parameters of every module up to ``depth`` levels deep, in call order.

    Runs one forward pass of ``net`` on ``batch`` (no gradients) with forward hooks; modules that
    are not called (containers such as ``ModuleList``) are left out. The top row is the network.
    """
    rows: list[dict[str, Any]] = []
    hooks = []
    for name, module in net.named_modules():
        if name and name.count(".") >= depth:
            continue

        def hook(mod: nn.Module, args: Any, out: Any, name: str = name) -> None:
            rows.append({
                "name": name or "(network)",
                "type": type(mod).__name__,
                "output": _shape(out),
                "parameters": sum(p.numel() for p in mod.parameters()),
            })

        hooks.append(module.register_forward_hook(hook))
    try:
        with torch.no_grad():
            net(batch)
    finally:
        for h in hooks:
            h.remove()
    # Hooks fire when a module returns: put each module before the modules it called (pre-order).
    order = {name or "(network)": i for i, (name, _) in enumerate(net.named_modules())}
    return sorted(rows, key=lambda r: order.get(r["name"], len(order)))


def run(cfg: DictConfig) -> dict[str, Any]:
    """Measure the network of ``cfg`` (see the module docstring)."""
    from ragno.build import build_network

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
    loss = instantiate(cfg.loss)
    nc = len(cfg.data.classes)
    group = cfg.voxel.get("max_group")
    crop = random_batch(grid, tuple(b.crop), int(b.voxels), nc, device, max_group=group)
    full = random_batch(grid, tuple(b.full), int(b.voxels), nc, device, max_group=group)

    def forward(batch: Batch) -> None:
        with torch.no_grad(), amp:
            net(batch)

    def train_step() -> None:
        net.zero_grad(set_to_none=True)
        with amp:
            out = net(crop)
        loss(out, crop).total.backward()

    net.eval()
    layers = layer_shapes(net, full, int(b.get("layer_depth", 3))) if b.get("layers", False) else []
    t_crop = _time(lambda: forward(crop), int(b.repeats), device)
    t_full = _time(lambda: forward(full), int(b.repeats), device)
    net.train()
    t_train = _time(train_step, int(b.repeats), device)
    return {
        "preset": str(cfg.preset),
        "parameters": int(sum(params.values())),
        "parameters_by_part": params,
        "grid": [grid.nx, grid.ny],
        "cell": float(grid.cell),
        "width": int(cfg.net.width),
        "device": device,
        "threads": torch.get_num_threads(),
        "precision": str(b.precision),
        "voxels": int(b.voxels),
        "forward_crop_s": t_crop,
        "forward_backward_crop_s": t_train,
        "forward_full_s": t_full,
        "full_frames_per_s": 1.0 / t_full,
        "layers": layers,
    }


def print_report(r: dict[str, Any]) -> None:
    from rich.table import Table

    from ragno.console import wide_console

    console = wide_console()
    if r.get("layers"):
        shapes = Table(title=f"{r['preset']}: layers on the full-frame sample (output shapes, parameters)")
        for col, just in (("module", "left"), ("type", "left"), ("output", "left"), ("parameters", "right")):
            shapes.add_column(col, justify=just)  # type: ignore[arg-type]
        for row in r["layers"]:
            shapes.add_row(row["name"], row["type"], row["output"], f"{row['parameters']:,}")
        console.print(shapes)
    parts = ", ".join(f"{k} {v:,}" for k, v in r["parameters_by_part"].items())
    table = Table(title=f"{r['preset']}: {r['parameters']:,} parameters ({parts}); grid {r['grid'][0]} x {r['grid'][1]}, "
                        f"width {r['width']}, {r['voxels']} voxels; {r['device']}, {r['threads']} thread(s), {r['precision']}")
    for col in ("forward, crop (s)", "forward + backward, crop (s)", "forward, full frame (s)", "full frames / s"):
        table.add_column(col, justify="right")
    table.add_row(f"{r['forward_crop_s']:.3f}", f"{r['forward_backward_crop_s']:.3f}", f"{r['forward_full_s']:.3f}",
                  f"{r['full_frames_per_s']:.2f}")
    console.print(table)


def compare_overrides(overrides: Sequence[str], preset: str) -> list[str]:
    """``overrides`` with the preset replaced by ``preset`` and no ``compare``."""
    keep = [o for o in overrides if o.split("=", 1)[0].lstrip("+~") not in ("model", "compare")]
    return [*keep, f"model={preset}", "compare=null"]


def compose_preset(overrides: Sequence[str], preset: str) -> DictConfig:
    """The ``bench_model`` config of ``preset`` with the other ``overrides`` (inside or outside a Hydra app)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    ovs = compare_overrides(overrides, preset)
    if GlobalHydra.instance().is_initialized():
        return compose("bench_model", overrides=ovs)
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("bench_model", overrides=ovs)


def compare(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows of the comparison table: each preset's full-frame time and its ratio to the first's."""
    base = results[0]["forward_full_s"]
    return [
        {
            "preset": r["preset"],
            "parameters": r["parameters"],
            "grid": r["grid"],
            "cell": r["cell"],
            "forward_full_s": r["forward_full_s"],
            "ratio": r["forward_full_s"] / base,
        }
        for r in results
    ]


def print_comparison(rows: Sequence[dict[str, Any]], device: str, threads: int) -> None:
    from rich.table import Table

    from ragno.console import wide_console

    first = rows[0]["preset"]
    table = Table(title=f"Full-frame inference, {device}, {threads} thread(s): time and ratio to {first}")
    for col in ("preset", "parameters", "grid (cell)", "forward, full frame (s)", f"time / {first}"):
        table.add_column(col, justify="left" if col == "preset" else "right")
    for r in rows:
        table.add_row(r["preset"], f"{r['parameters']:,}", f"{r['grid'][0]} x {r['grid'][1]} ({r['cell']:g} m)",
                      f"{r['forward_full_s']:.3f}", f"{r['ratio']:.2f}")
    wide_console().print(table)


def run_from_config(cfg: DictConfig, overrides: Sequence[str] | None = None) -> dict[str, Any]:
    """``ragno bench model``: measure ``cfg``'s preset and, with ``compare=[...]``, those presets too.

    ``overrides``: the command line (default: the running Hydra app's), reused for the compared presets.
    """
    result = run(cfg)
    print_report(result)
    others = cfg.get("compare")
    if not others:
        return result
    if isinstance(others, str):
        others = [others]
    if not isinstance(others, (list, tuple, ListConfig)):
        raise DataError(f"compare must be a preset or a list of presets (e.g. compare=[cam_few]), got {others!r}")
    if overrides is None:
        from hydra.core.hydra_config import HydraConfig

        overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    results = [result]
    for preset in others:
        other = run(compose_preset(overrides, str(preset)))
        print_report(other)
        results.append(other)
    rows = compare(results)
    print_comparison(rows, result["device"], result["threads"])
    result["comparison"] = rows
    return result
