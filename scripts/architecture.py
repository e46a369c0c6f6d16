"""Draw the architecture page's two figures (docs/architecture.md).

    python scripts/architecture.py [--out docs/images]

writes ``architecture_pipeline.png`` (a frame on disk -> proposals and BEV AP by layers, each stage
with the file that implements it) and ``architecture_packages.png`` (the packages of ``src/ragno``
with their modules and which package imports which). Both are read from the source tree: the
package drawing walks ``src/ragno`` and parses every module's imports, and the pipeline drawing
stops if a stage's file is no longer where it says, so rerun this after moving modules.
"""

from __future__ import annotations

import argparse
import ast
import textwrap
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "src" / "ragno"

# Colours by role: data (blue), network (orange), composition and training (green), evaluation
# (purple), pictures (red), commands (grey), support (brown).
COLOURS = {
    "data": "#dbe9f6",
    "models": "#fde3c8",
    "compose": "#d9f0d3",
    "evaluation": "#e6dcf0",
    "pictures": "#f8d5d5",
    "tasks": "#e8e8e8",
    "runtime": "#eee2d0",
    "bench": "#eee2d0",
    "conf": "#f3f3d8",
    "top": "#ffffff",
}
EDGE = "#444444"


def box(
    ax,
    x: float,
    y: float,
    w: float,
    h: float,
    title: str,
    lines: list[str],
    colour: str,
    title_size: float = 10.5,
    line_size: float = 8.0,
    files: str = "",
) -> None:
    """A rounded box with (x, y) its lower-left corner: a bold title, small lines, files at the foot."""
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02,rounding_size=0.6", facecolor=colour, edgecolor=EDGE, linewidth=1.0))
    ax.text(x + w / 2, y + h - 0.9, title, ha="center", va="top", fontsize=title_size, fontweight="bold", linespacing=1.1)
    if lines:
        top = y + h - 1.0 - 2.0 * (title.count("\n") + 1) - 0.4
        ax.text(x + w / 2, top, "\n".join(lines), ha="center", va="top", fontsize=line_size, linespacing=1.35)
    if files:
        ax.text(x + w / 2, y + 0.8, files, ha="center", va="bottom", fontsize=6.6, family="monospace", color="#333333", linespacing=1.3)


def arrow(
    ax,
    a: tuple[float, float],
    b: tuple[float, float],
    rad: float = 0.0,
    colour: str = EDGE,
    width: float = 1.2,
    label: str | None = None,
    label_at: float = 0.5,
    label_dy: float = 1.0,
) -> None:
    ax.add_patch(
        FancyArrowPatch(
            a,
            b,
            arrowstyle="-|>",
            mutation_scale=12,
            linewidth=width,
            color=colour,
            connectionstyle=f"arc3,rad={rad}",
            shrinkA=0,
            shrinkB=0,
        )
    )
    if label:
        x = a[0] + (b[0] - a[0]) * label_at
        y = a[1] + (b[1] - a[1]) * label_at + label_dy
        ax.text(x, y, label, ha="center", va="bottom", fontsize=7.5, style="italic", color="#333333")


def path_arrow(ax, points: list[tuple[float, float]], label: str | None = None, label_seg: int = 1) -> None:
    """An arrow along straight segments through ``points`` (a route around the boxes)."""
    xs, ys = zip(*points)
    ax.plot(xs[:-1], ys[:-1], color=EDGE, linewidth=1.2, solid_capstyle="round")
    arrow(ax, points[-2], points[-1])
    if label:
        (x0, y0), (x1, y1) = points[label_seg], points[label_seg + 1]
        ax.text((x0 + x1) / 2, (y0 + y1) / 2 + 0.6, label, ha="center", va="bottom", fontsize=7.5, style="italic", color="#333333")


def need(*paths: str) -> str:
    """The paths (relative to src/ragno) of a stage, checked to exist; joined for the drawing."""
    for p in paths:
        if not (PKG / p).exists():
            raise SystemExit(f"scripts/architecture.py: src/ragno/{p} is gone: update the pipeline drawing")
    return ", ".join(paths)


def canvas(height: float, title: str):
    """A figure 160 units wide and ``height`` high (10 units an inch), no axes, a title at the top."""
    fig, ax = plt.subplots(figsize=(16, height / 10))
    ax.set_xlim(0, 160)
    ax.set_ylim(0, height)
    ax.axis("off")
    ax.text(1, height - 1, title, fontsize=14, fontweight="bold", va="top")
    return fig, ax


def draw_pipeline(out: Path) -> None:
    fig, ax = canvas(101, "ragno: from a frame on disk to proposals and BEV AP by number of laser layers")
    legend = [
        ("data", "data pipeline: per sample, in the DataLoader's workers (ragno/data)"),
        ("models", "network: RAGNORPN (models/rpn.py), components chosen by config groups (plugins add more)"),
        ("compose", "training and validation: RPNModule (compose/module.py)"),
        ("evaluation", "evaluation (ragno/evaluation)"),
    ]
    for i, (key, text) in enumerate(legend):
        lx, ly = 2 + (i % 2) * 80, 94.5 - (i // 2) * 3.2
        ax.add_patch(
            FancyBboxPatch((lx, ly - 0.9), 2.4, 1.8, boxstyle="square,pad=0", facecolor=COLOURS[key], edgecolor=EDGE, linewidth=0.8)
        )
        ax.text(lx + 3.4, ly, text, va="center", fontsize=9)

    # Row 1: the data pipeline.
    y, h, w = 70, 17, 27
    stages = [
        (
            "reader",
            ["KITTI, nuScenes or the built-in", "simulator: points, image,", "calibration, boxes, the laser", "layer of each point"],
            need("data/kitti.py", "data/nuscenes.py") + "\n" + need("data/synthetic", "data/layers.py"),
        ),
        ("field of view", ["the points that project", "into the image"], need("data/fov.py")),
        (
            "layer trimming\n+ augmentation",
            [
                "train (_few): keep a random 20-40 %",
                "of the layers; crop, flip, colour",
                "jitter; test: N evenly spaced",
                "layers, the same for every model",
            ],
            need("data/trim.py", "data/augment.py"),
        ),
        (
            "column voxels",
            ["15 NDT features (mean,", "covariance, min, max),", "point count, main point", "and its pixel"],
            need("data/voxelize.py"),
        ),
        (
            "targets",
            ["class heatmaps (Gaussian,", "1 at the object's cell),", "(dx, dy, s) regression,", "positive and ignore masks"],
            need("data/targets.py"),
        ),
    ]
    gap = (156 - len(stages) * w) / (len(stages) - 1)
    xs = [2 + i * (w + gap) for i in range(len(stages))]
    for x, (title, lines, files) in zip(xs, stages):
        box(ax, x, y, w, h, title, lines, COLOURS["data"], title_size=9.5, files=files)
    for x0, x1 in zip(xs, xs[1:]):
        arrow(ax, (x0 + w + 0.4, y + h / 2), (x1 - 0.4, y + h / 2))

    # Row 2: Batch and the network.
    r2 = 24  # the row's bottom
    box(
        ax,
        2,
        r2 + 9,
        18,
        18,
        "typed Batch",
        ["padded images,", "concatenated", "voxels, targets,", "boxes, infos"],
        COLOURS["data"],
        title_size=9.5,
        files=need("structures.py") + "\n" + need("data/collate.py"),
    )
    path_arrow(ax, [(xs[-1] + w / 2, y - 0.4), (xs[-1] + w / 2, 64), (11, 64), (11, r2 + 27.4)], label="collate", label_seg=1)
    bx, bw = 26, 31
    box(
        ax,
        bx,
        r2 + 17,
        bw,
        15,
        "image branch (backbone=)",
        ["image FPN (ResNet18FPN), its map", "sampled at each main point's pixel"],
        COLOURS["models"],
        title_size=9.5,
        files=need("models/backbones.py") + "\n" + need("models/sampling.py"),
    )
    box(
        ax,
        bx,
        r2,
        bw,
        15,
        "voxel encoder (encoder=)",
        ["a row per voxel: NDTEncoder,", "PointPillars' PFN, or a plugin's"],
        COLOURS["models"],
        title_size=9.5,
        files=need("models/encoders.py") + "\n" + need("models/pfn.py"),
    )
    fx, fw = 63, 23
    box(
        ax,
        fx,
        r2 + 7,
        fw,
        18,
        "fusion (fusion=)",
        ["concat (Cam3D), none", "(Cam or 3D) or late;", "rows scattered to", "the BEV grid"],
        COLOURS["models"],
        title_size=9.5,
        files=need("models/fusion.py") + "\n" + need("models/scatter.py"),
    )
    gx, gw = 92, 26
    box(
        ax,
        gx,
        r2 + 7,
        gw,
        18,
        "BEV FPN",
        ["Base conv + ResNet18", "stages + top-down 1x1", "convs: out16, out8, out4"],
        COLOURS["models"],
        title_size=9.5,
        files=need("models/fpn.py") + "\n" + need("models/sparse_conv.py"),
    )
    hx, hw = 124, 34
    box(
        ax,
        hx,
        r2 + 17,
        hw,
        15,
        "classification head",
        ["class heatmaps, merged over the", "scales by max or softmax (merge=)"],
        COLOURS["models"],
        title_size=9.5,
        files=need("models/heads.py", "models/merge.py"),
    )
    box(
        ax,
        hx,
        r2,
        hw,
        15,
        "regression head",
        ["(dx, dy, s) per output cell", "(log s at the CPU scale)"],
        COLOURS["models"],
        title_size=9.5,
        files=need("models/heads.py"),
    )
    arrow(ax, (20.4, r2 + 22), (bx - 0.4, r2 + 24.5))
    arrow(ax, (20.4, r2 + 14), (bx - 0.4, r2 + 7.5))
    arrow(ax, (bx + bw + 0.4, r2 + 24.5), (fx - 0.4, r2 + 19))
    arrow(ax, (bx + bw + 0.4, r2 + 7.5), (fx - 0.4, r2 + 13))
    arrow(ax, (fx + fw + 0.4, r2 + 16), (gx - 0.4, r2 + 16))
    arrow(ax, (gx + gw + 0.4, r2 + 19), (hx - 0.4, r2 + 24.5))
    arrow(ax, (gx + gw + 0.4, r2 + 13), (hx - 0.4, r2 + 7.5))

    # Row 3: loss in training; decode and BEV AP in validation, ragno eval and ragno predict.
    box(
        ax,
        2,
        1,
        44,
        15,
        "decode (validation, eval, predict)",
        ["3x3 local maxima, top K per class,", "axis-aligned BEV squares: the proposals"],
        COLOURS["compose"],
        title_size=9.5,
        files=need("models/decode.py"),
    )
    box(
        ax,
        54,
        1,
        62,
        15,
        "BEV AP by number of test layers",
        ["IoU 0.5, 40/11/101-point interpolation, at 64, 48, 32, 24,", "16 and 8 layers; the KITTI measure on rotated boxes beside it"],
        COLOURS["evaluation"],
        title_size=9.5,
        files=need("evaluation/metrics.py", "evaluation/kitti_bev.py"),
    )
    box(
        ax,
        124,
        1,
        34,
        15,
        "loss (training)",
        ["focal loss on the heatmaps (alpha 2,", "beta 4) + smooth L1 on (dx, dy, s)", "against the Batch's targets"],
        COLOURS["compose"],
        title_size=9.5,
        files=need("models/losses.py"),
    )
    arrow(ax, (hx + hw / 2, r2 - 0.4), (hx + hw / 2, 16.4))
    path_arrow(ax, [(hx + 6, r2 - 0.4), (hx + 6, 20), (24, 20), (24, 16.4)], label="raw maps", label_seg=1)
    arrow(ax, (46.4, 8.5), (53.6, 8.5))
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)


# ---- the package layout, read from the tree ---------------------------------------------------


@dataclass
class Unit:
    name: str  # a subpackage's folder name, or "top" for the top-level modules
    modules: list[str] = field(default_factory=list)


def units() -> dict[str, Unit]:
    """The packages of src/ragno (folders with .py files) and the top-level modules."""
    found: dict[str, Unit] = {"top": Unit("top")}
    for p in sorted(PKG.iterdir()):
        if p.is_dir() and not p.name.startswith(("_", ".")):
            mods = sorted(
                str(m.relative_to(p).with_suffix("")).replace("/", ".")
                for m in p.rglob("*.py")
                if m.name != "__init__.py" and "__pycache__" not in m.parts
            )
            yaml = sorted(q.name for q in p.iterdir() if q.is_dir() and not q.name.startswith("_")) if p.name == "conf" else []
            found[p.name] = Unit(p.name, mods or yaml)
        elif p.suffix == ".py" and p.name != "__init__.py":
            found["top"].modules.append(p.stem)
    return found


def unit_of(module: str, names: set[str]) -> str | None:
    parts = module.split(".")
    if parts[0] != "ragno" or len(parts) < 2:
        return None
    return parts[1] if parts[1] in names else "top"


def imports(names: set[str]) -> Counter:
    """(importer, imported) -> number of import statements, between units of src/ragno."""
    edges: Counter = Counter()
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG).parts
        src = rel[0] if len(rel) > 1 else "top"
        for node in ast.walk(ast.parse(path.read_text())):
            mods = (
                [node.module]
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0
                else ([a.name for a in node.names] if isinstance(node, ast.Import) else [])
            )
            for m in mods:
                dst = unit_of(m, names)
                if dst is not None and dst != src:
                    edges[(src, dst)] += 1
    return edges


def wrap(items: list[str], width: int) -> list[str]:
    """Comma-separated items in lines of at most ``width`` characters."""
    lines, cur = [], ""
    for it in items:
        nxt = f"{cur}, {it}" if cur else it
        if len(nxt) > width and cur:
            lines.append(cur + ",")
            cur = it
        else:
            cur = nxt
    if cur:
        lines.append(cur)
    return lines


ROLES = {
    "data": "readers, simulator, pipeline stages",
    "models": "the networks and their parts",
    "compose": "configs -> components -> one LightningModule; checkpoints",
    "evaluation": "BEV AP, KITTI measure, result files, diagnostics",
    "pictures": "figures and per-frame drawings",
    "tasks": "the commands (ragno train, eval, ...)",
    "runtime": "threads, allocator, speed, console",
    "bench": "the benchmarks of ragno bench",
    "conf": "Hydra configs: the config groups",
    "top": "top-level modules",
}


def draw_packages(out: Path) -> None:
    found = units()
    names = set(found) - {"top"}
    edges = imports(names)
    chain = [n for n in ("data", "models", "compose", "evaluation", "pictures") if n in found]
    upper = [n for n in ("tasks",) if n in found]
    lower = ["top"] + [n for n in ("runtime", "bench", "conf") if n in found]
    others = sorted(names - set(chain) - set(upper) - set(lower))
    lower += others  # a new package shows up without editing this

    fig, ax = canvas(120, "src/ragno: packages, their modules, and which imports which (read from the tree)")

    def place(row: list[str], y_top: float, heights: dict[str, float], widths: dict[str, float]) -> dict[str, tuple]:
        total = sum(widths[n] for n in row)
        gap = (156 - total) / max(1, len(row) - 1) if len(row) > 1 else 0
        x, pos = 2.0, {}
        for n in row:
            h = heights[n]
            pos[n] = (x, y_top - h, widths[n], h)
            x += widths[n] + gap
        return pos

    def lines_of(n: str, width: int) -> list[str]:
        u = found[n]
        mods = u.modules
        if n == "data":  # the simulator's modules are many: one line
            sim = [m for m in mods if m.startswith("synthetic.")]
            mods = [m for m in mods if not m.startswith("synthetic.")] + ([f"synthetic/ ({len(sim)} modules)"] if sim else [])
        return textwrap.wrap(ROLES.get(n, ""), width) + [""] + wrap(mods, width)

    widths = {n: 29.0 for n in chain}
    widths.update({"tasks": 156.0, "top": 36.0, "runtime": 32.0, "bench": 32.0, "conf": 48.0})
    widths.update({n: 30.0 for n in others})
    chars = {n: int(widths[n] * 0.92) for n in widths}
    text = {n: lines_of(n, chars[n]) for n in found}
    heights = {n: 5.0 + 1.95 * len(text[n]) for n in found}
    row_h = max(heights[n] for n in chain)
    heights.update({n: row_h for n in chain})
    low_h = max(heights[n] for n in lower)
    heights.update({n: low_h for n in lower})

    pos = {}
    pos.update(place(upper, 112, heights, widths))
    mid_top = 112 - heights[upper[0]] - 8 if upper else 112
    pos.update(place(chain, mid_top, heights, widths))
    pos.update(place(lower, mid_top - row_h - 30, heights, widths))

    for n, (x, y, w, h) in pos.items():
        title = "ragno/*.py" if n == "top" else f"ragno/{n}/"
        colour = COLOURS.get(n, "#ffffff")
        box(ax, x, y, w, h, title, text[n], colour, title_size=10.5, line_size=7.6)

    # Imports along the chain (and back), drawn between neighbours as straight arrows and farther
    # pairs as arcs above the boxes; the count of import statements beside each.
    def mid(n):
        x, y, w, h = pos[n]
        return x + w / 2, y + h / 2

    idx = {n: i for i, n in enumerate(chain)}
    for (a, b), count in sorted(edges.items()):
        if a in idx and b in idx:
            xa, ya, wa, ha = pos[a]
            xb, yb, wb, hb = pos[b]
            if abs(idx[a] - idx[b]) == 1:
                yy = ya + ha * (0.62 if idx[a] > idx[b] else 0.38)
                start = (xa - 0.5, yy) if idx[a] > idx[b] else (xa + wa + 0.5, yy)
                end = (xb + wb + 0.5, yy) if idx[a] > idx[b] else (xb - 0.5, yy)
                arrow(ax, start, end, label=str(count), label_dy=0.5)
            else:  # farther pairs: arcs below the row
                span = abs(idx[a] - idx[b])
                left = idx[a] > idx[b]
                start = (xa + wa * (0.5 - 0.08 * span if left else 0.5 + 0.08 * span), ya - 0.5)
                end = (xb + wb * (0.5 + 0.08 * span if left else 0.5 - 0.08 * span), yb - 0.5)
                depth = 3.0 + 5.0 * span
                rad = 2 * depth / abs(end[0] - start[0]) * (-1 if left else 1)
                arrow(ax, start, end, rad=rad, colour="#666666", width=1.0)
                # the curve's lowest point (t = 0.5 of arc3's quadratic Bezier) gets the count
                cx = (start[0] + end[0]) / 2 + rad * (end[1] - start[1])
                cy = (start[1] + end[1]) / 2 - rad * (end[0] - start[0])
                ax.text(
                    0.25 * start[0] + 0.5 * cx + 0.25 * end[0],
                    0.25 * start[1] + 0.5 * cy + 0.25 * end[1] - 0.6,
                    str(count),
                    ha="center",
                    va="top",
                    fontsize=7.5,
                    style="italic",
                    color="#333333",
                )
    # Everything else (the commands, the benchmarks, support) imports many packages: one list each.
    summary = []
    for n in upper + lower:
        used = sorted((b for (a, b), _ in edges.items() if a == n), key=lambda b: (b == "top", b))
        if used:
            summary.append(
                f"{'ragno/*.py' if n == 'top' else n} imports: " + ", ".join("top-level modules" if u == "top" else u for u in used)
            )
    ax.text(
        2,
        pos[lower[0]][1] - 2.5,
        "\n".join(summary) + "\nArrows: importer -> imported package, with the number of import statements.",
        fontsize=8.5,
        va="top",
        linespacing=1.5,
    )
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    draw_pipeline(args.out / "architecture_pipeline.png")
    draw_packages(args.out / "architecture_packages.png")
    print(f"wrote {args.out / 'architecture_pipeline.png'} and {args.out / 'architecture_packages.png'}")


if __name__ == "__main__":
    main()
