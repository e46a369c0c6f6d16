"""``ragno data inspect``: what the pipeline makes of each frame, as a table (and pictures)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig, ListConfig
from rich.progress import track
from rich.table import Table

from ragno.data.build import (
    build_reader,
    build_voxelizer,
    eval_stages,
    grid_from_config,
)
from ragno.data.io import file_stem
from ragno.data.pipeline import sample_generator
from ragno.data.trim import EvenLayers
from ragno.errors import ConfigError
from ragno.runtime.console import wide_console
from ragno.structures import IGNORE


@dataclass(frozen=True)
class FrameReport:
    """What ``inspect`` found in one frame."""

    frame_id: str
    image_hw: tuple[int, int]
    points: int
    layers: int
    sensor_layers: int
    points_in_view: int
    voxels: int
    objects: dict[str, int]
    ignore: int
    dontcare: int
    dropped: dict[str, int]


def select_indices(index, n: int) -> list[int]:
    """Frame indices from the ``index`` option (None = all, an int, or a list); errors name the option."""
    if index is None:
        return list(range(n))
    idx = list(index) if isinstance(index, (list, tuple, ListConfig)) else [index]
    for i in idx:
        if not isinstance(i, int) or not 0 <= i < n:
            raise ConfigError(f"index={i!r} is out of range: the split has {n} frames (0..{n - 1})")
    return idx


def inspect_frames(cfg: DictConfig) -> list[FrameReport]:
    """Run the evaluation pipeline (field of view, trim, voxels) on the selected frames."""
    from ragno.pictures.viz import inspect_picture, write_png

    reader = build_reader(cfg, cfg.split)
    layers = cfg.get("layers")
    stages = eval_stages(cfg, EvenLayers(int(layers)) if layers is not None else None)
    voxelize = build_voxelizer(cfg)
    grid = grid_from_config(cfg)
    classes = tuple(cfg.data.classes)
    out = Path(cfg.out) if cfg.get("out") else None
    reports = []
    indices = select_indices(cfg.get("index"), len(reader))
    for i in track(indices, description="inspecting", disable=len(indices) < 4, transient=True):
        raw = reader[i]
        s = raw
        g = sample_generator(int(cfg.seed), i)
        for stage in stages:
            s = stage(s, g)
        vox = voxelize(s)
        lab = raw.boxes.label
        reports.append(
            FrameReport(
                frame_id=raw.info.frame_id,
                image_hw=raw.image_hw,
                points=int(raw.points.shape[0]),
                layers=int(torch.unique(raw.layer).numel()),
                sensor_layers=raw.num_layers,
                points_in_view=int(s.points.shape[0]),
                voxels=len(vox),
                objects={c: int((lab == k).sum()) for k, c in enumerate(classes)},
                ignore=int((lab == IGNORE).sum()),
                dontcare=int(raw.dontcare.shape[0]),
                dropped={**s.dropped, "outside_grid": vox.num_outside},
            )
        )
        if out is not None:
            name = file_stem(raw.info.frame_id)
            write_png(out / f"{name}.png", inspect_picture(s, vox, grid, classes))
    return reports


def report_table(reports: list[FrameReport], classes: tuple[str, ...], title: str) -> Table:
    table = Table(title=title)
    for col in ("frame", "image", "points", "layers", "in view", "voxels", *classes, "ignore", "DontCare", "dropped"):
        table.add_column(col, justify="left" if col in ("frame", "dropped") else "right", no_wrap=col == "frame")
    for r in reports:
        dropped = ", ".join(f"{k} {v}" for k, v in r.dropped.items() if v) or "-"
        table.add_row(
            r.frame_id, f"{r.image_hw[1]}x{r.image_hw[0]}", str(r.points), f"{r.layers}/{r.sensor_layers}", str(r.points_in_view),
            str(r.voxels), *(str(r.objects[c]) for c in classes), str(r.ignore), str(r.dontcare), dropped,
        )
    if len(reports) > 1:
        table.add_section()
        table.add_row(
            f"{len(reports)} frames", "", str(sum(r.points for r in reports)), "", str(sum(r.points_in_view for r in reports)),
            str(sum(r.voxels for r in reports)), *(str(sum(r.objects[c] for r in reports)) for c in classes),
            str(sum(r.ignore for r in reports)), str(sum(r.dontcare for r in reports)), "",
        )
    return table


def run(cfg: DictConfig) -> list[FrameReport]:
    """Entry point of ``ragno data inspect``."""
    reports = inspect_frames(cfg)
    classes = tuple(cfg.data.classes)
    console = wide_console()
    console.print(report_table(reports, classes, f"{cfg.data.name} {cfg.split}: {cfg.data.root}"))
    if cfg.get("out"):
        console.print(f"pictures: {Path(cfg.out).resolve()}/<frame>.png")
    return reports
