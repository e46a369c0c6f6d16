"""FLOPs, achieved FLOP/s and the machine's own FLOP/s limit, for ``ragno bench model``.

FLOPs are what ``torch.utils.flop_counter.FlopCounterMode`` counts: matrix products and
convolutions (forward and backward; a multiply-add is 2 FLOPs), not element-wise ops, norms,
pooling, sampling or scatters. So a figure is the network's dense arithmetic, and a stage made of
uncounted ops (a scatter, a sampler) shows FLOPs near 0 and a time of its own.

The limit is measured in the same process, thread setting, device and precision (autocast) as the
network: a large square float32 matmul and a 3x3 convolution C -> C on a [1, C, H, W] map, each
counted by the same ``FlopCounterMode``, timed ``repeats`` times after a warm-up run; the limit is
the best (shortest) run, the median is kept beside it.

``ComponentMeter`` splits one forward pass by component (a network's top-level child modules, and
for R-AGNO-RPN the fusion's BEV FPN cores as ``bev_core``): global module forward hooks keep a stack
of the components being run, and at every change of the innermost one the elapsed time (after a
device synchronisation on CUDA) and the FLOPs counted since the last change are charged to the
component that was running, or to ``OUTSIDE`` between components (the network's own glue). The
figures are exclusive (the fusion's row excludes its BEV core) and sum exactly to the whole pass.
"""

from __future__ import annotations

import statistics
import time
from collections import defaultdict
from contextlib import AbstractContextManager, nullcontext
from typing import Any, Callable, Iterable, Mapping, Sequence

import torch
from torch import Tensor, nn
from torch.utils.flop_counter import FlopCounterMode

OUTSIDE = "(outside the components)"
# Methods a parent may call on a component instead of calling the module itself (the R-AGNO-RPN
# backbone contract: ``backbone.sample(...)``); they are attributed to the component like its forward.
ENTRY_METHODS = ("sample",)


def sync(device: str | torch.device) -> None:
    """Wait for the device's queued work (CUDA), so that a timer read after it sees it done; no-op on CPU."""
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def run_times(fn: Callable[[], Any], repeats: int, device: str | torch.device) -> list[float]:
    """Seconds of each of ``repeats`` runs of ``fn()`` after one warm-up run (synchronised on CUDA)."""
    fn()
    times = []
    for _ in range(max(1, int(repeats))):
        sync(device)
        t = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t)
    return times


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of one call of ``fn()`` (``FlopCounterMode``; see the module docstring)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def measure_limits(
    device: str,
    matmul_size: int = 2048,
    conv: Sequence[int] = (128, 200, 200),
    repeats: int = 5,
    amp: AbstractContextManager | None = None,
    channels_last: bool = False,
) -> dict[str, Any]:
    """The machine's dense matmul and convolution FLOP/s, measured here.

    Args:
        device: where to run ("cpu", "cuda", ...).
        matmul_size: N of the [N, N] @ [N, N] float32 product.
        conv: (C, H, W): a 3x3 convolution C -> C (padding 1, no bias) on a [1, C, H, W] float32 map.
        repeats: timed runs of each, after a warm-up run.
        amp: the autocast context the network runs under (None: float32).
        channels_last: the convolution's map and weights in channels-last memory format, as the network's.

    Returns:
        ``{"statistic": "best", "repeats", "matmul": {...}, "conv": {...}}``, each op with its shape,
        ``flops`` (counted), ``best_s``, ``median_s``, ``flop_per_s`` (flops / best_s) and
        ``median_flop_per_s``.
    """
    amp = amp if amp is not None else nullcontext()
    g = torch.Generator().manual_seed(0)
    n = int(matmul_size)
    a = torch.randn(n, n, generator=g).to(device)
    b = torch.randn(n, n, generator=g).to(device)
    c, h, w = (int(v) for v in conv)
    layer = nn.Conv2d(c, c, 3, padding=1, bias=False).to(device)
    x = torch.randn(1, c, h, w, generator=g).to(device)
    if channels_last:
        layer = layer.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)

    def matmul() -> Tensor:
        with torch.no_grad(), amp:
            return a @ b

    def convolution() -> Tensor:
        with torch.no_grad(), amp:
            return layer(x)

    out: dict[str, Any] = {"statistic": "best", "repeats": int(repeats)}
    for name, fn, shape in (("matmul", matmul, [n, n, n]), ("conv", convolution, [1, c, c, h, w])):
        flops = count_flops(fn)
        times = run_times(fn, repeats, device)
        best, median = min(times), statistics.median(times)
        out[name] = {
            "shape": shape,
            "flops": flops,
            "best_s": best,
            "median_s": median,
            "flop_per_s": flops / best,
            "median_flop_per_s": flops / median,
        }
    return out


def rate(flops: int, seconds: float, limits: Mapping[str, Any] | None) -> dict[str, Any]:
    """``flops`` done in ``seconds``: FLOP/s and its fraction of the measured convolution limit (None without one)."""
    per_s = flops / seconds if seconds > 0 else 0.0
    limit = limits["conv"]["flop_per_s"] if limits else None
    return {"flops": int(flops), "seconds": float(seconds), "flop_per_s": per_s,
            "fraction_of_conv_limit": per_s / limit if limit else None}


def components(net: nn.Module) -> dict[str, list[nn.Module]]:
    """The parts of ``net`` to measure: its top-level children by name, and (R-AGNO-RPN) the fusion's
    BEV FPN cores as ``bev_core`` (``RAGNORPN.grad_components``' parts), which then leave ``fusion``'s row."""
    from ragno.models.fpn import FPNCore

    parts: dict[str, list[nn.Module]] = {}
    for name, m in net.named_children():
        parts[name] = [m]
        if name == "fusion" and hasattr(net, "grad_components"):
            cores = [c for c in m.modules() if isinstance(c, FPNCore)]
            if cores:
                parts["bev_core"] = cores
    return parts


class ComponentMeter:
    """Exclusive time and FLOPs per component of the calls made inside its ``with`` block.

    Args:
        parts: name -> modules (``components``); a part nested in another (listed after it) owns its
            modules, and its time and FLOPs leave the outer part's row.
        device: the device the network runs on (synchronised at each change of component on CUDA).
        counter: an active ``FlopCounterMode`` whose running total is read at each change (None: no FLOPs).

    After the block: ``seconds`` and ``flops`` map each part that ran, and ``OUTSIDE``, to its
    share; ``total_s`` / ``total_flops`` are the whole block (the sums of those, exactly).
    """

    def __init__(self, parts: Mapping[str, Iterable[nn.Module]], device: str, counter: FlopCounterMode | None = None) -> None:
        self.parts = {k: list(v) for k, v in parts.items()}
        self.owner: dict[int, str] = {}
        for name, mods in self.parts.items():
            for top in mods:
                for m in top.modules():
                    self.owner[id(m)] = name
        self.device = device
        self.counter = counter
        self.seconds: dict[str, float] = defaultdict(float)
        self.flops: dict[str, int] = defaultdict(int)
        self.total_s = 0.0
        self.total_flops = 0
        self._stack: list[str] = []
        self._handles: list[Any] = []
        self._patched: list[tuple[nn.Module, str]] = []

    def _now(self) -> tuple[float, int]:
        sync(self.device)
        return time.perf_counter(), int(self.counter.get_total_flops()) if self.counter is not None else 0

    def _charge(self) -> None:
        t, f = self._now()
        key = self._stack[-1] if self._stack else OUTSIDE
        self.seconds[key] += t - self._t
        self.flops[key] += f - self._f
        self._t, self._f = t, f

    def _enter(self, name: str) -> None:
        if not self._stack or self._stack[-1] != name:
            self._charge()
        self._stack.append(name)

    def _exit(self, name: str) -> None:
        if len(self._stack) < 2 or self._stack[-2] != name:
            self._charge()
        if self._stack:
            self._stack.pop()

    def _pre(self, mod: nn.Module, args: Any) -> None:
        name = self.owner.get(id(mod))
        if name is not None:
            self._enter(name)

    def _post(self, mod: nn.Module, args: Any, out: Any) -> None:
        name = self.owner.get(id(mod))
        if name is not None:
            self._exit(name)

    def _patch(self) -> None:
        for name, mods in self.parts.items():
            for m in mods:
                for attr in ENTRY_METHODS:
                    method = getattr(m, attr, None)
                    if not callable(method) or attr in m.__dict__:
                        continue

                    def wrapped(*args: Any, _method: Callable = method, _name: str = name, **kwargs: Any) -> Any:
                        self._enter(_name)
                        try:
                            return _method(*args, **kwargs)
                        finally:
                            self._exit(_name)

                    m.__dict__[attr] = wrapped
                    self._patched.append((m, attr))

    def __enter__(self) -> ComponentMeter:
        from torch.nn.modules.module import register_module_forward_hook, register_module_forward_pre_hook

        self.seconds.clear()
        self.flops.clear()
        self._stack = []
        self._patch()
        self._handles = [register_module_forward_pre_hook(self._pre), register_module_forward_hook(self._post)]
        self._t, self._f = self._now()
        self._t0, self._f0 = self._t, self._f
        return self

    def __exit__(self, *exc: Any) -> None:
        self._charge()
        for h in self._handles:
            h.remove()
        for m, attr in self._patched:
            del m.__dict__[attr]
        self._handles, self._patched = [], []
        self.total_s, self.total_flops = self._t - self._t0, self._f - self._f0


def component_rows(
    net: nn.Module, fn: Callable[[], Any], device: str, repeats: int, limits: Mapping[str, Any] | None
) -> dict[str, Any]:
    """Per component FLOPs and time of one ``fn()`` (a forward pass of ``net``).

    FLOPs: one counted run. Time: ``repeats`` metered runs after a warm-up; the rows are those of the
    run whose total is the median, so that they add up to the total shown. Returns ``{"statistic",
    "rows": [...], "total": {...}}``; each row: ``name``, ``type``, ``parameters`` (its own, exclusive),
    ``flops``, ``seconds``, ``flop_per_s``, ``fraction_of_conv_limit``, ``flops_share``, ``time_share``.
    """
    parts = components(net)
    with FlopCounterMode(display=False) as counter, ComponentMeter(parts, device, counter) as counted:
        fn()
    fn()  # warm-up, unmetered
    runs = []
    for _ in range(max(1, int(repeats))):
        with ComponentMeter(parts, device) as timed:
            fn()
        runs.append(timed)
    runs.sort(key=lambda m: m.total_s)
    timed = runs[(len(runs) - 1) // 2]
    owner = ComponentMeter(parts, device).owner
    params: dict[str, int] = defaultdict(int)
    for m in net.modules():
        name = owner.get(id(m))
        if name is not None:
            params[name] += sum(p.numel() for p in m.parameters(recurse=False))
    total_f, total_s = counted.total_flops, timed.total_s
    rows = []
    for name in [*parts, OUTSIDE]:
        if name == OUTSIDE:
            if not counted.flops.get(OUTSIDE) and timed.seconds.get(OUTSIDE, 0.0) == 0.0:
                continue
            kind, n_params = "code between components", 0
        else:
            kind = ", ".join(sorted({type(m).__name__ for m in parts[name]}))
            n_params = params[name]
        f, s = int(counted.flops.get(name, 0)), float(timed.seconds.get(name, 0.0))
        rows.append({"name": name, "type": kind, "parameters": n_params, **rate(f, s, limits),
                     "flops_share": f / total_f if total_f else 0.0, "time_share": s / total_s if total_s else 0.0})
    total = {"name": "total", "type": type(net).__name__, "parameters": sum(p.numel() for p in net.parameters()),
             **rate(total_f, total_s, limits), "flops_share": 1.0, "time_share": 1.0}
    return {"statistic": f"the median of {len(runs)} metered run(s) by total time", "rows": rows, "total": total}


def gflops(flops: float) -> str:
    """FLOPs for a table, in GFLOP to 4 significant digits: 12.35, 0.0004719."""
    return f"{flops / 1e9:.4g}"


def percent(fraction: float | None) -> str:
    """A fraction for a table: 12.3 %."""
    return "-" if fraction is None else f"{100 * fraction:.1f} %"
