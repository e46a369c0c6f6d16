"""Figures of evaluation results (matplotlib, Agg backend: no display needed).

``ap_by_layers`` draws the paper's figure "Evolution of the Average Precision (IoU 0.5) depending on
the number of layers in point clouds": one panel per class and one for the mean, AP (%) against the
number of test layers, one line per model.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

#: A layer-count curve: layers -> AP in [0, 1] (NaN: no ground truth of the class).
Curve = Mapping[int, float]


def _family(name: str) -> str | None:
    """``X`` of a preset name ``X_all`` / ``X_few`` (its first word), else None."""
    first = name.split(" ")[0]
    return first[:-4] if first.endswith(("_all", "_few")) else None


def line_styles(models: Sequence[str]) -> list[tuple[str, str, str]]:
    """(colour, line style, marker) per model. Where ``X_all`` and ``X_few`` are each drawn once (the
    paper's presets), the family ``X`` has one colour and marker, ``_all`` dashed and ``_few`` solid, so a
    pair reads as one; every other model its own colour and marker, solid."""
    colors = [f"C{i}" for i in range(10)]
    markers = ["o", "s", "^", "D", "v", "P", "X", "*"]
    first = [m.split(" ")[0] for m in models]
    paired = {f for f in map(_family, models) if f and first.count(f + "_all") == 1 and first.count(f + "_few") == 1}
    out, keys = [], []
    for m, f in zip(models, first):
        fam = _family(m)
        key = fam if fam in paired else m
        if key not in keys:
            keys.append(key)
        k = keys.index(key)
        dashed = fam in paired and f.endswith("_all")
        out.append((colors[k % len(colors)], "--" if dashed else "-", markers[k % len(markers)]))
    return out


def ap_by_layers(
    results: Mapping[str, Mapping[str, Curve]],
    panels: Sequence[str],
    path: str | Path,
    title: str = "BEV AP (IoU 0.5) against the number of test laser layers",
    xlabel: str = "laser layers at test time",
    bands: Mapping[str, Mapping[str, Curve]] | None = None,
) -> Path:
    """Write the AP-against-layers figure as a PNG, atomically.

    Args:
        results: model name -> panel name (a class or "mAP") -> {layers: AP in [0, 1]}.
        panels: panel names in order (e.g. ``["Car", "Pedestrian", "Cyclist", "mAP"]``).
        path: the PNG to write.
        bands: the same keys -> {layers: half-width} (e.g. the std over seeds): a shaded band of
            ``results`` ± it around each line.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(panels)
    cols = min(n, 2) if n <= 4 else 3
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.9 * rows), squeeze=False)
    styles = line_styles(list(results))
    all_layers = sorted({k for per_model in results.values() for curve in per_model.values() for k in curve})
    for i, panel in enumerate(panels):
        ax = axes[i // cols][i % cols]
        for j, (model, per_model) in enumerate(results.items()):
            curve = per_model.get(panel, {})
            xs = sorted(curve)
            ys = [100.0 * curve[x] for x in xs]
            color, dash, marker = styles[j]
            (line,) = ax.plot(xs, ys, color=color, linestyle=dash, marker=marker, label=model, markersize=4, linewidth=1.5)
            half = (bands or {}).get(model, {}).get(panel, {})
            if half and any(half.get(x, 0.0) > 0 for x in xs):
                w = [100.0 * half.get(x, 0.0) for x in xs]
                ax.fill_between(xs, [y - d for y, d in zip(ys, w)], [y + d for y, d in zip(ys, w)], color=line.get_color(),
                                alpha=0.15, linewidth=0)
        ax.set_title("mean AP" if panel == "mAP" else panel)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("AP (%)")
        ax.set_ylim(0, 100)
        if all_layers:
            ax.set_xticks(all_layers)
            ax.set_xlim(max(all_layers) + 2, min(all_layers) - 2)  # as the paper: fewer layers to the right
        ax.grid(alpha=0.3)
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].axis("off")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), frameon=False)
    fig.suptitle(title)
    legend_rows = math.ceil(len(labels) / 4) if labels else 0
    fig.tight_layout(rect=(0, 0.04 + 0.035 * legend_rows, 1, 0.96))
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path
