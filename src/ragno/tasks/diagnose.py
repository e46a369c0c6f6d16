"""``ragno diagnose``: a heatmap network's output against every object of a split (``ragno.evaluation.diagnostics``).

Prints one table (per class: objects, own-class peak, wrong-class peak, recall of the top K at IoU
0.5, median score, (dx, dy, s) errors at the object's cell, the heads' merge share per scale), the
recall by LiDAR points inside the box and by range, and,
when the checkpoint's run directory has its ``metrics.csv``, the gradient norm of each component
over training (first, middle and last logged step). Writes ``diagnose.json`` (summary, every
object's record, gradient norms) and ``heatmaps/<frame>.png`` (target and predicted heatmaps side by
side, ground-truth squares and top-K proposals drawn on both) into the run directory.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch
from omegaconf import DictConfig
from rich.table import Table

from ragno.compose.inference import find_checkpoints, iter_proposals, load_model, loader, resolve_device
from ragno.data.build import build_targets, build_voxelizer, eval_stages
from ragno.data.grid import BEVGrid
from ragno.data.io import file_stem
from ragno.data.pipeline import PipelineDataset
from ragno.errors import CheckpointError, ConfigError
from ragno.evaluation.diagnostics import SCALES, breakdown, object_records, records_as_dicts, summarise
from ragno.models.decode import Proposals
from ragno.pictures.viz import BEVCanvas, class_color, legend
from ragno.runtime.console import wide_console
from ragno.runtime.threads import apply_cpu_threads
from ragno.tasks.evaluate import labelled_reader
from ragno.tasks.train import run_dir, write_json


def heatmap_rgb(heatmap: torch.Tensor, grid: BEVGrid, px_per_m: float) -> np.ndarray:
    """Heatmaps in [0, 1] (Tensor[C, NXo, NYo]) as one RGB picture in BEVCanvas orientation
    (x forward up, y left to the left): each class in its colour, scaled by its value."""
    h = heatmap.detach().float().clamp(0, 1).flip(1).flip(2)  # row = NXo-1-ix, col = NYo-1-iy
    colours = torch.tensor([class_color(c) for c in range(h.shape[0])], dtype=torch.float32)  # [C, 3]
    rgb = torch.einsum("chw,ck->hwk", h, colours).clamp(0, 255).to(torch.uint8).numpy()
    canvas = BEVCanvas(grid, px_per_m)
    return cv2.resize(rgb, (canvas.w, canvas.h), interpolation=cv2.INTER_NEAREST)


def heatmap_picture(
    target: torch.Tensor, predicted: torch.Tensor, boxes: Any, props: Proposals, grid: BEVGrid, classes: Sequence[str], frame: str,
    px_per_m: float = 8.0,
) -> np.ndarray:
    """Target | predicted heatmap, both with the ground-truth footprints and squares (class colours,
    IGNORE boxes grey); the predicted one also with the top-K proposals (green squares, brighter by score)."""
    panels = []
    for name, hm in (("target heatmap", target), ("predicted heatmap (sigmoid)", predicted)):
        canvas = BEVCanvas(grid, px_per_m)
        canvas.image = heatmap_rgb(hm, grid, px_per_m)
        canvas.boxes(boxes, thickness=1)
        for k in range(len(props) if name.startswith("predicted") else 0):  # drawing only: one rectangle per proposal
            half = float(props.side[k]) / 2
            x, y = float(props.center[k, 0]), float(props.center[k, 1])
            sq = canvas.to_px(torch.tensor([[x + half, y + half], [x - half, y - half]])).astype(np.int32)
            c = tuple(int(v * (0.35 + 0.65 * float(props.score[k]))) for v in (60, 255, 60))
            cv2.rectangle(canvas.image, tuple(int(v) for v in sq[0]), tuple(int(v) for v in sq[1]), c, 1)
        img = legend(canvas.image, tuple(classes))
        cv2.putText(img, f"{frame}: {name}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(img)
    gap = np.full((panels[0].shape[0], 6, 3), 255, dtype=np.uint8)
    return np.concatenate([panels[0], gap, panels[1]], axis=1)


def gradient_norms(run: Path) -> dict[str, list[tuple[int, float]]]:
    """``grad/<component>`` columns of a training run's ``csv/metrics.csv``: component -> [(step, norm)]."""
    path = run / "csv" / "metrics.csv"
    if not path.is_file():
        return {}
    out: dict[str, list[tuple[int, float]]] = {}
    with path.open() as f:
        for row in csv.DictReader(f):
            for k, v in row.items():
                if k and k.startswith("grad/") and v not in ("", None):
                    out.setdefault(k[len("grad/"):], []).append((int(row["step"]), float(v)))
    return out


def _fmt(v: float, pct: bool = False, digits: int = 2) -> str:
    if v != v:
        return "-"
    return f"{100 * v:.0f}%" if pct else f"{v:+.{digits}f}" if digits == 3 else f"{v:.{digits}f}"


def summary_table(summary: dict[str, dict[str, float]], title: str) -> Table:
    table = Table(title=title)
    cols = [
        ("class", None), ("objects", None), ("own peak", "peak"), ("wrong-class peak", "wrong_class"),
        ("found (IoU 0.5)", "found"), ("median score", "score_median"), ("|dx| m", "dx_abs_median"),
        ("|dy| m", "dy_abs_median"), ("s err m", "s_err_median"), ("s err rel", "s_rel_err_median"),
        *((f"merge {s}", f"merge_{s}") for s in SCALES),
    ]
    for name, _ in cols:
        table.add_column(name, justify="left" if name == "class" else "right")
    for cls, e in summary.items():
        if not e.get("objects"):
            table.add_row(cls, "0", *("-" for _ in cols[2:]))
            continue
        cells = [cls, str(int(e["objects"]))]
        for _, key in cols[2:]:
            v = e.get(key, math.nan)
            pct = key in ("peak", "wrong_class", "found", "s_rel_err_median") or key.startswith("merge_")
            cells.append(_fmt(v, pct=pct, digits=3 if key in ("s_err_median",) else 2))
        table.add_row(*cells, end_section=cls == list(summary)[-2])
    return table


def breakdown_table(rows: list[dict[str, Any]]) -> Table:
    table = Table(title="by LiDAR points inside the box and by range (found: recall of the top K at the IoU)")
    for name in ("class", "by", "bin", "objects", "found", "own peak", "median score"):
        table.add_column(name, justify="left" if name in ("class", "by", "bin") else "right")
    for k, r in enumerate(rows):
        last = k + 1 == len(rows) or rows[k + 1]["class"] != r["class"]
        table.add_row(r["class"], r["by"], r["bin"], str(r["objects"]), _fmt(r["found"], pct=True), _fmt(r["peak"], pct=True),
                      _fmt(r["score_median"]), end_section=last)
    return table


def grad_table(norms: dict[str, list[tuple[int, float]]]) -> Table:
    table = Table(title="gradient norm per component during training (metrics.csv)")
    table.add_column("component")
    steps = sorted({s for v in norms.values() for s, _ in v})
    picks = sorted({steps[0], steps[len(steps) // 2], steps[-1]}) if steps else []
    for s in picks:
        table.add_column(f"step {s}", justify="right")
    table.add_column("median", justify="right")
    for comp, values in norms.items():
        by_step = dict(values)
        med = float(np.median([v for _, v in values]))
        table.add_row(comp, *(f"{by_step[s]:.3g}" if s in by_step else "-" for s in picks), f"{med:.3g}")
    return table


def run(cfg: DictConfig) -> dict[str, Any]:
    """Entry point of ``ragno diagnose``; returns what it writes to diagnose.json."""
    out = run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(str(cfg.device))
    if device.type == "cpu":
        apply_cpu_threads(cfg.get("threads", "auto"), int(cfg.num_workers))
    paths = find_checkpoints(cfg.ckpt)
    if len(paths) != 1:
        raise ConfigError(f"ckpt={cfg.ckpt}: ragno diagnose takes one checkpoint, found {len(paths)}")
    model = load_model(paths[0], device)
    net = model.module.model
    if not all(hasattr(net, a) for a in ("pyramid", "heads", "cls_head")):
        raise CheckpointError(f"ckpt={paths[0]}: ragno diagnose reads heatmap networks (R-AGNO-RPN); {model.name} has none")
    classes = tuple(cfg.data.classes)
    if tuple(model.classes) != classes:
        raise CheckpointError(f"ckpt={paths[0]}: the model's classes {list(model.classes)} differ from data.classes {list(classes)}")
    reader = labelled_reader(cfg)
    dataset = PipelineDataset(
        reader, eval_stages(cfg), build_voxelizer(model.cfg), build_targets(model.cfg), seed=int(cfg.seed), train=False
    )
    if cfg.frames is not None:
        if int(cfg.frames) < 1:
            raise ConfigError(f"frames must be >= 1 or null, got {cfg.frames}")
        dataset = torch.utils.data.Subset(dataset, range(min(int(cfg.frames), len(dataset))))
    pictures = out / "heatmaps"
    records, drawn = [], 0
    for items, batch, props in iter_proposals(model, loader(dataset, 1, int(cfg.num_workers)), cfg.top_k):
        batch_dev = batch.to(device)
        records += object_records(net, batch_dev, props, model.grid, int(cfg.near), float(cfg.iou),
                                  points=[it.sample.points for it in items])
        if drawn < int(cfg.pictures):
            with torch.no_grad():
                pred = torch.sigmoid(net(batch_dev).heatmap[0].float()).cpu()
            frame = file_stem(batch.infos[0].frame_id)
            img = heatmap_picture(batch.heatmap[0], pred, batch.boxes[0], props[0], model.grid, classes, frame)
            pictures.mkdir(parents=True, exist_ok=True)
            tmp = pictures / f"{frame}.tmp.png"
            cv2.imwrite(str(tmp), img[:, :, ::-1])
            tmp.replace(pictures / f"{frame}.png")
            drawn += 1
    summary = summarise(records, classes)
    norms = gradient_norms(paths[0].parent.parent)
    console = wide_console()
    top = cfg.top_k or model.module.top_k
    console.print(summary_table(summary, f"{model.name} on {cfg.data.name} {cfg.split} ({len(dataset)} frames, top {top})"))
    parts = breakdown(records, classes)
    if parts:
        console.print(breakdown_table(parts))
    if norms:
        console.print(grad_table(norms))
    result = {
        "checkpoint": str(paths[0]),
        "model": model.name,
        "split": str(cfg.split),
        "frames": len(dataset),
        "summary": summary,
        "breakdown": parts,
        "grad_norms": {k: v for k, v in norms.items()},
        "objects": records_as_dicts(records),
    }
    write_json(out / "diagnose.json", result)
    console.print(f"diagnose: {len(records)} objects in {len(dataset)} frames -> {out}")
    return result
