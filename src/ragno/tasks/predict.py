"""``ragno predict``: a checkpoint's proposals on every frame of a split, as KITTI label files and JSON.

Everything goes into the Hydra run directory::

    predictions/<split>/<frame>.txt   KITTI label lines of the frame's proposals (``ragno.evaluation.export``)
    predictions/<split>.json          checkpoint, model, split, layers, top_k and every frame's proposals
    viz/<frame>.png                   with viz=true: image with the proposal cuboids above a BEV

Works on unlabelled data (KITTI ``testing/``): the files are the same, the pictures show no ground truth.
The network, its grid and classes come from the checkpoint; the data and the test-time trim from the command.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from ragno.compose.inference import TrainedModel, find_checkpoints, iter_proposals, load_model, loader, resolve_device
from ragno.data.build import build_reader, build_voxelizer, eval_stages, split_label, split_value
from ragno.data.io import file_stem, write_text_atomic
from ragno.data.kitti import KittiObject
from ragno.data.pipeline import PipelineDataset
from ragno.data.trim import eval_trim
from ragno.errors import ConfigError, DataError
from ragno.evaluation.export import (
    GroundEstimate,
    camera_transform,
    class_heights,
    image_boxes,
    kitti_objects,
    label_text,
    proposal_cuboids,
    proposal_records,
)
from ragno.models.decode import Proposals
from ragno.runtime.console import wide_console
from ragno.runtime.speed import CallTimes, channels_last_choice, flag, prepare_network
from ragno.runtime.threads import apply_cpu_threads
from ragno.structures import IGNORE, Boxes, ProcessedSample
from ragno.tasks.train import run_dir

PRECISIONS = ("32", "bf16", "16")


@dataclass
class PredictReport:
    """What ``ragno predict`` wrote.

    Attributes:
        out: the run directory. labels: the folder of label files. json: the JSON file.
        viz: the picture folder (None without viz=true).
        frames: frames predicted; labelled: how many of them have ground truth.
        proposals: proposals written, per class name; scores: their scores, per class name.
        seconds: wall time.
    """

    out: Path
    labels: Path
    json: Path
    viz: Path | None
    frames: int = 0
    labelled: int = 0
    proposals: dict[str, int] = field(default_factory=dict)
    scores: dict[str, list[float]] = field(default_factory=dict)
    seconds: float = 0.0


def _check_options(cfg: DictConfig) -> None:
    """The command's own options, checked before any heavy work (errors name the option)."""
    split_value(cfg, str(cfg.split))  # a data.splits entry, or any ImageSets name / split file where the reader takes one
    if str(cfg.test_trim) not in ("layers", "uniform", "none"):
        raise ConfigError(f"test_trim must be layers, uniform or none, got {cfg.test_trim!r}")
    layers = cfg.layers
    num_layers = int(cfg.data.num_layers)
    if layers is not None and (isinstance(layers, bool) or not isinstance(layers, int) or not 1 <= layers <= num_layers):
        raise ConfigError(f"layers={layers!r} must be null or a number of layers in [1, {num_layers}] (data.num_layers={num_layers})")
    top_k = cfg.top_k
    if top_k is not None and (isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1):
        raise ConfigError(f"top_k={top_k!r} must be null (the checkpoint's) or a positive number of proposals per frame")
    if not isinstance(cfg.min_score, (int, float)) or not 0.0 <= float(cfg.min_score) <= 1.0:
        raise ConfigError(f"min_score={cfg.min_score!r} must be a score in [0, 1]")
    if str(cfg.precision) not in PRECISIONS:
        raise ConfigError(f"precision={cfg.precision!r} must be one of {', '.join(PRECISIONS)}")
    if not isinstance(cfg.viz, bool):
        raise ConfigError(f"viz={cfg.viz!r} must be true or false")


def load_one_model(cfg: DictConfig, device: torch.device) -> TrainedModel:
    """The model of ``ckpt=`` (a file, or a run directory holding ``checkpoints/last.ckpt``).

    Raises:
        CheckpointError: no such checkpoint.
        ConfigError: ``ckpt=`` naming several.
    """
    paths = find_checkpoints(cfg.ckpt, "last")
    if len(paths) != 1:
        shown = ", ".join(str(p) for p in paths[:3]) + (", ..." if len(paths) > 3 else "")
        raise ConfigError(f"ckpt={cfg.ckpt}: names {len(paths)} checkpoints ({shown}); ragno predict takes one")
    return load_model(paths[0], device)


def predict_dataset(cfg: DictConfig, model: TrainedModel) -> PipelineDataset:
    """The command's split through the evaluation stages (field of view, test-time trim) and the model's grid."""
    stages = eval_stages(cfg, eval_trim(str(cfg.test_trim), cfg.layers))
    return PipelineDataset(build_reader(cfg, str(cfg.split)), stages, build_voxelizer(model.cfg), None, seed=int(cfg.seed), train=False)


def layers_description(layers: int | None, trim: str) -> str:
    """How the clouds were thinned, for titles: "all layers", "8 layers", "points of 8 layers (uniform)"."""
    if layers is None or trim == "none":
        return "all layers"
    return f"{layers} layers" if trim == "layers" else f"points of {layers} layers (uniform)"


def keep_scores(props: Proposals, min_score: float) -> Proposals:
    """The proposals scoring at least ``min_score`` (still by decreasing score)."""
    keep = props.score >= min_score
    return props.select(keep)


def gt_in_model_classes(boxes: Boxes, data_classes: tuple[str, ...], model_classes: tuple[str, ...]) -> Boxes:
    """Ground-truth boxes relabelled from the data's class indices to the model's (by name; others IGNORE),
    so that a class has one colour in the pictures."""
    if data_classes == model_classes or len(boxes) == 0:
        return boxes
    table = torch.tensor([model_classes.index(c) if c in model_classes else IGNORE for c in data_classes], dtype=torch.long)
    label = torch.where(boxes.label >= 0, table[boxes.label.clamp(min=0)], boxes.label)
    return boxes.replace(label=label)


def frame_outputs(
    item: ProcessedSample, props: Proposals, classes: tuple[str, ...], heights: torch.Tensor, ground: GroundEstimate
) -> tuple[Boxes, list[KittiObject], list[dict[str, Any]]]:
    """The cuboids (with 2D boxes), KITTI objects and JSON records of one frame's proposals."""
    s = item.sample
    cuboids = proposal_cuboids(props, s.points, heights, ground)
    cuboids = cuboids.replace(box2d=image_boxes(cuboids, s.lidar_to_image, s.image_hw))
    objects = kitti_objects(cuboids, classes, camera_transform(s.info))
    return cuboids, objects, proposal_records(cuboids, objects, classes)


def _json_text(header: dict[str, Any], frames: list[dict[str, Any]]) -> str:
    """The predictions JSON: the header indented, one line per frame (a split of thousands stays readable)."""
    head = json.dumps(header, indent=2)[:-2]  # without the closing "\n}"
    lines = ",\n".join("    " + json.dumps(f, separators=(", ", ": ")) for f in frames)
    return f'{head},\n  "frames": [\n{lines}\n  ]\n}}\n'


def summary_table(report: PredictReport, classes: tuple[str, ...], title: str) -> Table:
    table = Table(title=title)
    for col in ("class", "proposals", "per frame", "mean score", "max score"):
        table.add_column(col, justify="left" if col == "class" else "right")
    n = max(report.frames, 1)
    for c in classes:
        sc = report.scores.get(c, [])
        table.add_row(
            c, str(report.proposals.get(c, 0)), f"{len(sc) / n:.1f}",
            f"{sum(sc) / len(sc):.3f}" if sc else "-", f"{max(sc):.3f}" if sc else "-",
        )
    return table


def run(cfg: DictConfig) -> PredictReport:
    """Entry point of ``ragno predict``: writes label files, the JSON and (viz=true) pictures; prints a summary."""
    from ragno.pictures.viz import predict_picture, write_png

    start = time.perf_counter()
    _check_options(cfg)
    out = run_dir(cfg)
    device = resolve_device(str(cfg.device), "device")
    if device.type == "cpu":
        apply_cpu_threads(cfg.get("threads", "auto"), int(cfg.num_workers))
    model = load_one_model(cfg, device)
    compile_net = flag(cfg.get("compile", False), "compile")
    prepare_network(model.module.model, channels_last_choice(cfg.get("channels_last", "auto"), "channels_last", device.type), compile_net)
    times = CallTimes()
    classes = tuple(model.classes)
    height_prior = OmegaConf.to_container(cfg.height, resolve=True)
    heights = class_heights(classes, height_prior)
    ground = GroundEstimate(float(cfg.ground.fallback_z), float(cfg.ground.quantile), int(cfg.ground.min_points))
    dataset = predict_dataset(cfg, model)
    if len(dataset) == 0:
        raise DataError(f"split={cfg.split} of data={cfg.data.name} has no frames")
    data_classes = tuple(cfg.data.classes)
    split = split_label(str(cfg.split))
    report = PredictReport(
        out=out, labels=out / "predictions" / split, json=out / "predictions" / f"{split}.json",
        viz=out / "viz" if cfg.viz else None,
    )
    top_k = int(cfg.top_k) if cfg.top_k is not None else int(model.module.top_k)
    layers_text = layers_description(cfg.layers, str(cfg.test_trim))
    records: list[dict[str, Any]] = []
    counts: Counter[str] = Counter()
    batches = loader(dataset, int(cfg.batch_size), int(cfg.num_workers))
    console = wide_console()
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True, disable=not console.is_terminal) as progress:
        task = progress.add_task(f"predict {model.name} on {cfg.data.name} {split}", total=len(dataset))
        for items, _batch, props in iter_proposals(model, batches, top_k, str(cfg.precision), times):
            for item, p in zip(items, props):  # per frame: files are written one frame at a time
                s = item.sample
                p = keep_scores(p, float(cfg.min_score))
                cuboids, objects, recs = frame_outputs(item, p, classes, heights, ground)
                stem = file_stem(s.info.frame_id)
                write_text_atomic(report.labels / f"{stem}.txt", label_text(objects))
                records.append({"frame_id": s.info.frame_id, "has_labels": bool(s.has_labels), "proposals": recs})
                for r in recs:
                    counts[r["class"]] += 1
                    report.scores.setdefault(r["class"], []).append(r["score"])
                if report.viz is not None:
                    gt = gt_in_model_classes(s.boxes, data_classes, classes) if s.has_labels else None
                    title = f"{s.info.frame_id}  |  {model.name}  |  {cfg.data.name} {split}, {layers_text}, top {top_k}"
                    write_png(report.viz / f"{stem}.png", predict_picture(s, cuboids, gt, model.grid, classes, title))
                report.frames += 1
                report.labelled += int(s.has_labels)
                progress.advance(task)
    header = {
        "checkpoint": str(model.path.resolve()),
        "model": model.name,
        "data": str(cfg.data.name),
        "split": split,
        "layers": cfg.layers,
        "test_trim": str(cfg.test_trim),
        "top_k": top_k,
        "min_score": float(cfg.min_score),
        "classes": list(classes),
        "height": {c: float(height_prior[c]) for c in classes},
        "ground": {"fallback_z": ground.fallback_z, "quantile": ground.quantile, "min_points": ground.min_points},
    }
    write_text_atomic(report.json, _json_text(header, records))
    report.proposals = {c: counts.get(c, 0) for c in classes}
    report.seconds = time.perf_counter() - start

    labelled = {report.frames: "all labelled", 0: "no labels"}.get(report.labelled, f"{report.labelled} labelled")
    frames = f"{report.frames} frame{'s' if report.frames != 1 else ''}"
    console.print(f"{model.name} on {cfg.data.name} {split}: {frames} ({labelled}), {layers_text}, top {top_k}")
    console.print(summary_table(report, classes, "proposals written"))
    console.print(f"labels:   {report.labels}/<frame>.txt ({frames}, KITTI format)")
    console.print(f"json:     {report.json}")
    if report.viz is not None:
        console.print(f"pictures: {report.viz}/<frame>.png")
    if compile_net:
        console.print(times.summary("batch"))
    console.print(f"predict: {frames} in {report.seconds:.1f} s -> {out}")
    return report
