"""``ragno bench model``: parameter count, layer shapes and time per sample of a composed network.

Inputs are random but shaped like real ones: ``bench.voxels`` non-empty voxels spread over the
grid, with plausible NDT features, main pixels inside the image, and (for point-based encoders such
as PointPillars' PFN, ``voxel.max_group``) up to ``max_group`` raw points inside each voxel's column.

``bench.layers=true`` prints every module's output shape and parameters on the full-frame sample
(modules up to ``bench.layer_depth`` levels deep). ``compare=[cam_few, ...]`` also measures those
presets with the same overrides and prints a table of full-frame inference times with their ratio
to the first (``ragno bench model model=pp_all compare=[cam_few]``).

``bench.flops=true`` (the default) adds, on the same samples the timing uses (``ragno.bench.flops``):
the FLOPs of each pass (``FlopCounterMode``: matmuls and convolutions), the achieved FLOP/s (FLOPs
over the measured median time) and its fraction of the machine's convolution limit, measured in the
same process and setting (a square matmul and a 3x3 convolution, ``bench.limit_*``, best of
``bench.limit_repeats``); with ``bench.components=true``, one full-frame forward split by component
(the network's top-level children, and R-AGNO-RPN's BEV FPN cores as ``bev_core``): FLOPs, time
(between global forward hooks at each change of component), FLOP/s and fraction of the limit, with
the rest (code between components: PointPillars' scatter, ...) on its own row. ``bench.json=PATH``
writes every figure to PATH.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import time
from contextlib import nullcontext
from typing import Any, Sequence

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig
from torch import Tensor, nn

from ragno.bench.flops import component_rows, count_flops, gflops, measure_limits, percent, rate, run_times, sync
from ragno.data.build import grid_from_config
from ragno.data.grid import BEVGrid
from ragno.errors import ConfigError
from ragno.runtime.speed import channels_last_choice, prepare_network
from ragno.structures import Batch, Boxes


def random_batch(
    grid: BEVGrid, hw: tuple[int, int], voxels: int, num_classes: int, device: str, seed: int = 0, max_group: int | None = None
) -> Batch:
    """One sample of ``voxels`` random distinct cells with NDT-like features, their points (``points``,
    uniform in each cell's column, as many as its count) and targets of zeros.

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
    # the points themselves (for a second stage): each voxel's count, uniform in its column
    cell_of = torch.repeat_interleave(torch.arange(v), num_points)
    points = torch.rand(cell_of.numel(), 4, generator=g)
    points[:, 0] = xc[cell_of] + (points[:, 0] - 0.5) * grid.cell
    points[:, 1] = yc[cell_of] + (points[:, 1] - 0.5) * grid.cell
    points[:, 2] = points[:, 2] * 2 - 2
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
        points=points,
        point_sample=torch.zeros(points.shape[0], dtype=torch.long),
    )
    return batch.to(device)


def _time(fn, repeats: int, device: str) -> float:
    """Median seconds of ``fn()`` over ``repeats`` runs after one warm-up run."""
    return statistics.median(run_times(fn, repeats, device))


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


_LIMITS: dict[tuple, dict[str, Any]] = {}


def limits_from_config(b: DictConfig, amp: Any = None) -> dict[str, Any]:
    """The machine's FLOP/s limits (``flops.measure_limits``) with ``bench``'s sizes, device, precision and
    memory format, at the current thread count: measured once per process and setting (the compared
    presets, and repeated runs in one process, reuse them)."""
    sizes = (int(b.get("limit_matmul", 2048)), tuple(int(v) for v in b.get("limit_conv", (128, 200, 200))),
             int(b.get("limit_repeats", 5)))
    channels_last = channels_last_choice(b.channels_last, "bench.channels_last", str(b.device).split(":")[0])
    key = (str(b.device), torch.get_num_threads(), str(b.precision), channels_last, *sizes)
    if key not in _LIMITS:
        _LIMITS[key] = measure_limits(str(b.device), *sizes, amp, channels_last)
    return _LIMITS[key]


def run(cfg: DictConfig, limits: dict[str, Any] | None = None) -> dict[str, Any]:
    """Measure the network of ``cfg`` (see the module docstring).

    ``limits``: the machine's FLOP/s limits measured before (``limits_from_config``; ``compare`` reuses
    the first preset's); None measures them here when ``bench.flops`` is on.
    """
    from ragno.compose.build import build_network, with_refine

    b = cfg.bench
    if b.threads is not None:
        torch.set_num_threads(int(b.threads))
    device = str(b.device)
    grid = grid_from_config(cfg)
    net, loss = with_refine(cfg, build_network(cfg), instantiate(cfg.loss))  # refine=points: the two-stage network
    net = net.to(device)
    compiled = bool(b.get("compile", False))
    channels_last = channels_last_choice(b.channels_last, "bench.channels_last", device.split(":")[0])
    prepare_network(net, channels_last=channels_last, compile=compiled)
    params = {k: sum(p.numel() for p in m.parameters()) for k, m in net.named_children()}
    amp = torch.autocast(device.split(":")[0], dtype=torch.bfloat16) if str(b.precision) == "bf16" else nullcontext()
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

    cuda = device.startswith("cuda")

    def peak_mib(fn) -> float | None:
        """Peak CUDA memory (MiB) allocated while ``fn`` runs, weights and inputs included; None off CUDA."""
        if not cuda:
            return None
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        fn()
        torch.cuda.synchronize(device)
        return torch.cuda.max_memory_allocated(device) / 2**20

    def first_call(fn) -> float | None:
        """Seconds of ``fn``'s first call when compiled (the compile included), before the timed runs."""
        if not compiled:
            return None
        sync(device)
        t = time.perf_counter()
        fn()
        sync(device)
        return time.perf_counter() - t

    net.eval()
    with torch.compiler.set_stance("force_eager"):  # the shapes' hooks see the eager modules
        layers = layer_shapes(net, full, int(b.get("layer_depth", 3))) if b.get("layers", False) else []
    first_full = first_call(lambda: forward(full))
    t_crop = _time(lambda: forward(crop), int(b.repeats), device)
    t_full = _time(lambda: forward(full), int(b.repeats), device)
    mem_full = peak_mib(lambda: forward(full))
    net.train()
    first_train = first_call(train_step)
    t_train = _time(train_step, int(b.repeats), device)
    mem_train = peak_mib(train_step)
    figures: dict[str, Any] = {}
    if compiled:
        figures["compile_s"] = {"forward_full": max(first_full - t_full, 0.0), "forward_backward_crop": max(first_train - t_train, 0.0)}
    if b.get("flops", True):
        # Counted on the same samples and in the same modes as timed: eval for the forwards, train for
        # the step; on the eager modules when compiled (the same operations; the counter sees them all).
        with torch.compiler.set_stance("force_eager"):
            f_train = count_flops(train_step)
            net.eval()
            f_crop, f_full = count_flops(lambda: forward(crop)), count_flops(lambda: forward(full))
        if limits is None:
            limits = limits_from_config(b, amp)
        figures |= {
            "flops": {
                "forward_crop": rate(f_crop, t_crop, limits),
                "forward_backward_crop": rate(f_train, t_train, limits),
                "forward_full": rate(f_full, t_full, limits),
            },
            "limits": limits,
        }
        if b.get("components", True) and not compiled:  # per-component hooks time eager modules only
            figures["components"] = component_rows(net, lambda: forward(full), device, int(b.repeats), limits)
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
        "channels_last": channels_last,
        "compile": compiled,
        "voxels": int(b.voxels),
        "forward_crop_s": t_crop,
        "forward_backward_crop_s": t_train,
        "forward_full_s": t_full,
        "full_frames_per_s": 1.0 / t_full,
        "training_samples_per_s": 1.0 / t_train,
        "peak_memory_full_mib": mem_full,
        "peak_memory_train_mib": mem_train,
        "layers": layers,
        **figures,
    }


def limits_table(limits: dict[str, Any], device: str, threads: int, precision: str) -> Any:
    """A rich table of the machine's measured FLOP/s limits."""
    from rich.table import Table

    table = Table(title=f"Machine limits, measured here: {device}, {threads} thread(s), precision {precision}; "
                        f"{limits['statistic']} of {limits['repeats']} run(s) after a warm-up (median beside it)")
    for col in ("op", "shape", "GFLOP", "best (s)", "GFLOP/s (best)", "median (s)", "GFLOP/s (median)"):
        table.add_column(col, justify="left" if col in ("op", "shape") else "right")
    m, c = limits["matmul"], limits["conv"]
    n = m["shape"][0]
    _, ci, co, h, w = c["shape"]
    dtype = "float32" if precision == "32" else f"{precision} autocast"
    for op, shape, x in ((f"matmul ({dtype})", f"[{n}, {n}] @ [{n}, {n}]", m),
                         (f"conv2d 3x3 ({dtype})", f"[1, {ci}, {h}, {w}] -> {co} channels", c)):
        table.add_row(op, shape, gflops(x["flops"]), f"{x['best_s']:.4f}", f"{x['flop_per_s'] / 1e9:.2f}",
                      f"{x['median_s']:.4f}", f"{x['median_flop_per_s'] / 1e9:.2f}")
    return table


def flops_table(r: dict[str, Any]) -> Any:
    """A rich table of the FLOPs, time and achieved FLOP/s of each measured pass."""
    from rich.table import Table

    conv = r["limits"]["conv"]["flop_per_s"]
    table = Table(title=f"{r['preset']}: FLOPs (FlopCounterMode: matmuls and convolutions) and achieved FLOP/s; "
                        f"conv limit {conv / 1e9:.2f} GFLOP/s")
    for col in ("pass", "GFLOP", "time (s)", "GFLOP/s", "of conv limit"):
        table.add_column(col, justify="left" if col == "pass" else "right")
    for key, label in (("forward_crop", "forward, crop"), ("forward_backward_crop", "forward + backward, crop"),
                       ("forward_full", "forward, full frame")):
        x = r["flops"][key]
        table.add_row(label, gflops(x["flops"]), f"{x['seconds']:.3f}", f"{x['flop_per_s'] / 1e9:.2f}",
                      percent(x["fraction_of_conv_limit"]))
    return table


def components_table(r: dict[str, Any]) -> Any:
    """A rich table of one full-frame forward by component: FLOPs, time, FLOP/s and fraction of the conv limit."""
    from rich.table import Table

    c = r["components"]
    table = Table(title=f"{r['preset']}: one full-frame forward by component (exclusive; time between forward hooks "
                        f"at each change of component, {c['statistic']})")
    for col in ("component", "type", "parameters", "GFLOP", "FLOP share", "time (s)", "time share", "GFLOP/s",
                "of conv limit"):
        table.add_column(col, justify="left" if col in ("component", "type") else "right")
    for i, row in enumerate([*c["rows"], c["total"]]):
        table.add_row(row["name"], row["type"], f"{row['parameters']:,}", gflops(row["flops"]), percent(row["flops_share"]),
                      f"{row['seconds']:.4f}", percent(row["time_share"]), f"{row['flop_per_s'] / 1e9:.2f}",
                      percent(row["fraction_of_conv_limit"]), end_section=i == len(c["rows"]) - 1)
    return table


def print_report(r: dict[str, Any], limits: bool = True) -> None:
    """Print ``run``'s figures; ``limits``: with the table of the machine's limits (once per command)."""
    from rich.table import Table

    from ragno.runtime.console import wide_console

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
    cols = ["forward, crop (s)", "forward + backward, crop (s)", "forward, full frame (s)", "full frames / s", "training samples / s"]
    cells = [f"{r['forward_crop_s']:.3f}", f"{r['forward_backward_crop_s']:.3f}", f"{r['forward_full_s']:.3f}",
             f"{r['full_frames_per_s']:.2f}", f"{r['training_samples_per_s']:.2f}"]
    if r.get("peak_memory_full_mib") is not None:  # CUDA: peak memory allocated, weights included
        cols += ["peak MiB, full frame", "peak MiB, training step"]
        cells += [f"{r['peak_memory_full_mib']:,.0f}", f"{r['peak_memory_train_mib']:,.0f}"]
    for col in cols:
        table.add_column(col, justify="right")
    table.add_row(*cells)
    console.print(table)
    if "compile_s" in r:
        c = r["compile_s"]
        console.print(f"{r['preset']}: torch.compile (dense stages) took {c['forward_full']:.1f} s on the first full-frame "
                      f"forward and {c['forward_backward_crop']:.1f} s on the first training step (first call less the timed median)")
    if "flops" in r:
        if limits:
            console.print(limits_table(r["limits"], r["device"], r["threads"], r["precision"]))
        console.print(flops_table(r))
    if "components" in r:
        console.print(components_table(r))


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
            **({"flops_forward_full": r["flops"]["forward_full"]["flops"],
                "flop_per_s_full": r["flops"]["forward_full"]["flop_per_s"],
                "fraction_of_conv_limit": r["flops"]["forward_full"]["fraction_of_conv_limit"]} if "flops" in r else {}),
        }
        for r in results
    ]


def print_comparison(rows: Sequence[dict[str, Any]], device: str, threads: int) -> None:
    from rich.table import Table

    from ragno.runtime.console import wide_console

    first = rows[0]["preset"]
    table = Table(title=f"Full-frame inference, {device}, {threads} thread(s): time and ratio to {first}")
    flops = all("flops_forward_full" in r for r in rows)
    cols = ["preset", "parameters", "grid (cell)", "forward, full frame (s)", f"time / {first}"]
    if flops:
        cols += ["GFLOP, full frame", "GFLOP/s", "of conv limit"]
    for col in cols:
        table.add_column(col, justify="left" if col == "preset" else "right")
    for r in rows:
        cells = [r["preset"], f"{r['parameters']:,}", f"{r['grid'][0]} x {r['grid'][1]} ({r['cell']:g} m)",
                 f"{r['forward_full_s']:.3f}", f"{r['ratio']:.2f}"]
        if flops:
            cells += [gflops(r["flops_forward_full"]), f"{r['flop_per_s_full'] / 1e9:.2f}", percent(r["fraction_of_conv_limit"])]
        table.add_row(*cells)
    wide_console().print(table)


def run_from_config(cfg: DictConfig, overrides: Sequence[str] | None = None) -> dict[str, Any]:
    """``ragno bench model``: measure ``cfg``'s preset and, with ``compare=[...]``, those presets too.

    ``overrides``: the command line (default: the running Hydra app's), reused for the compared presets.
    """
    result = run(cfg)
    print_report(result)
    others = cfg.get("compare")
    if not others:
        write_json(cfg, [result], None)
        return result
    if isinstance(others, str):
        others = [others]
    if not isinstance(others, (list, tuple, ListConfig)):
        raise ConfigError(f"compare must be a preset or a list of presets (e.g. compare=[cam_few]), got {others!r}")
    if overrides is None:
        from hydra.core.hydra_config import HydraConfig

        overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    results = [result]
    for preset in others:
        other = run(compose_preset(overrides, str(preset)), limits=result.get("limits"))
        print_report(other, limits=False)
        results.append(other)
    rows = compare(results)
    print_comparison(rows, result["device"], result["threads"])
    result["comparison"] = rows
    write_json(cfg, results, rows)
    return result


def write_json(cfg: DictConfig, results: Sequence[dict[str, Any]], comparison: Sequence[dict[str, Any]] | None) -> None:
    """With ``bench.json=PATH``: every figure of the command (each preset's ``run``, the machine's limits,
    the comparison) written atomically to PATH."""
    path = cfg.bench.get("json")
    if not path:
        return
    from ragno.data.io import write_text_atomic

    doc = {
        "limits": results[0].get("limits"),
        "presets": [{k: v for k, v in r.items() if k not in ("limits", "comparison")} for r in results],
        "comparison": list(comparison) if comparison is not None else None,
    }
    write_text_atomic(str(path), json.dumps(doc, indent=2) + "\n")
    print(f"wrote {path}")
