"""``ragno eval``: BEV AP at IoU 0.5 of trained models by number of test laser layers.

For every checkpoint (a file, a run directory, a sweep directory, or a list of them) and every test
layer count of ``eval.layers`` the split is trimmed deterministically (``EvenLayers``: the same
evenly spaced layers for every model and frame; ``eval.trim=uniform``: the same share of points,
chosen by a generator seeded by the frame id), the network proposes, and ``BEVAveragePrecision``
scores the proposals. One table (rows: layer counts x models; columns: classes and mAP) goes to the
terminal, ``eval.json`` and ``eval.csv``; ``eval.png`` is the paper's figure (AP against layers,
one panel per class and one for the mean). On nuScenes (or with ``eval.per_camera=true``) AP per
camera is added (``eval_cameras.csv``). Everything is written to the Hydra run directory.

The network, its grid and classes come from each checkpoint; the data (``data=...``) from the
command, so a KITTI-trained model is evaluated on nuScenes with ``data=nuscenes eval.topk=40``.
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

from omegaconf import DictConfig, ListConfig, OmegaConf
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from ragno.console import wide_console
from ragno.data.build import build_reader, build_targets, build_voxelizer, eval_stages
from ragno.data.errors import DataError
from ragno.data.io import write_text_atomic
from ragno.data.pipeline import PipelineDataset
from ragno.data.trim import eval_trim
from ragno.inference import TrainedModel, find_checkpoints, iter_proposals, load_model, loader, model_names, resolve_device
from ragno.metrics import BEVAveragePrecision
from ragno.module import boxes_on_grid
from ragno.speed import CallTimes, channels_last_choice, flag, prepare_network
from ragno.tasks.train import run_dir, write_json
from ragno.threads import apply_cpu_threads

#: The paper's test layer counts for a 64-layer sensor, as fractions of the sensor's layers.
PAPER_LAYERS = (64, 48, 32, 24, 16, 8)


@dataclass
class EvalRow:
    """AP of one model at one test layer count (``layers`` None: the unaltered clouds), on all
    frames (``camera`` "all") or on one camera's."""

    model: str
    checkpoint: str
    layers: int | None
    trim: str
    camera: str
    ap: dict[str, float]
    mAP: float
    num_gt: dict[str, int]
    num_det: int
    frames: int
    points: int = 0  # points the model saw, all frames (after the field of view and the trim)


@dataclass
class EvalReport:
    """What ``ragno eval`` measured; ``rows`` on all frames, ``camera_rows`` per camera (if asked)."""

    classes: tuple[str, ...]
    data: str
    split: str
    trim: str
    top_k: int | None
    rows: list[EvalRow] = field(default_factory=list)
    camera_rows: list[EvalRow] = field(default_factory=list)
    seconds: float = 0.0
    out: str = ""


def resolve_layers(spec: Any, num_layers: int) -> list[int | None]:
    """Test layer counts of ``eval.layers``: a list of ints, one int, ``null`` (the unaltered clouds
    only) or ``auto``: the paper's 64, 48, 32, 24, 16, 8 scaled to the sensor (32 layers: 32, 24,
    16, 12, 8, 4).

    Raises:
        DataError: a count outside [1, num_layers] or a value of the wrong type.
    """
    if spec is None:
        return [None]
    if isinstance(spec, str):
        if spec != "auto":
            raise DataError(f"eval.layers must be a list of layer counts, an int, null or auto, got {spec!r}")
        return sorted({max(1, round(n * num_layers / 64)) for n in PAPER_LAYERS}, reverse=True)
    values = list(spec) if isinstance(spec, (list, tuple, ListConfig)) else [spec]
    if not values:
        return [None]
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int):
            raise DataError(f"eval.layers entries must be integers, got {v!r}")
        if not 1 <= v <= num_layers:
            raise DataError(f"eval.layers={v} is not in [1, {num_layers}]: the data has {num_layers} layers (data.num_layers)")
        out.append(int(v))
    return out


def _check_classes(models: Sequence[TrainedModel], classes: tuple[str, ...]) -> None:
    for m in models:
        if tuple(m.classes) != classes:
            raise DataError(
                f"ckpt={m.path}: the model's classes {list(m.classes)} differ from data.classes {list(classes)} "
                "(set data.classes to the model's, in the same order)"
            )


def _metric(cfg: DictConfig, classes: tuple[str, ...]) -> BEVAveragePrecision:
    e = cfg.eval
    return BEVAveragePrecision(
        classes=classes, iou_threshold=float(e.iou), interpolation=str(e.interpolation), gt_region=str(e.gt_region)
    )


def _row(result: Any, model: str, ckpt: Path, layers: int | None, trim: str, camera: str, frames: int, points: int) -> EvalRow:
    ap = {c: float(v) for c, v in zip(result.classes, result.ap.tolist())}
    return EvalRow(
        model=model,
        checkpoint=str(ckpt),
        layers=layers,
        trim=trim,
        camera=camera,
        ap=ap,
        mAP=float(result.mean_ap),
        num_gt={c: int(v) for c, v in zip(result.classes, result.num_gt.tolist())},
        num_det=int(result.num_det.sum()),
        frames=frames,
        points=points,
    )


def labelled_reader(cfg: DictConfig) -> Any:
    """The reader of the command's split, checked to have frames with labels.

    Raises:
        DataError: an empty split, or one without labels (pointing to ``ragno predict``).
    """
    reader = build_reader(cfg, str(cfg.split))
    if len(reader) == 0:
        raise DataError(f"split={cfg.split} of data={cfg.data.name} has no frames")
    if not reader[0].has_labels:
        raise DataError(
            f"split={cfg.split} of data={cfg.data.name} has no labels: AP needs ground truth. "
            f"`ragno predict ckpt=... data={cfg.data.name} split={cfg.split}` writes proposals without them"
        )
    return reader


def evaluate_model(
    model: TrainedModel,
    name: str,
    cfg: DictConfig,
    reader: Any,
    layers: int | None,
    per_camera: bool,
    progress: Progress | None = None,
    times: CallTimes | None = None,
) -> tuple[EvalRow, list[EvalRow]]:
    """AP of one model at one layer count on ``reader`` (the command's split); per camera too if asked.
    ``times`` collects the network's seconds per batch (``iter_proposals``)."""
    classes = tuple(cfg.data.classes)
    trim = str(cfg.eval.trim)
    dataset = PipelineDataset(
        reader,
        eval_stages(cfg, eval_trim(trim, layers)),
        build_voxelizer(model.cfg),
        build_targets(model.cfg),
        seed=int(cfg.seed),
        train=False,
    )
    total = _metric(cfg, classes)
    cameras: dict[str, BEVAveragePrecision] = {}
    frames_per_camera: dict[str, int] = {}
    points_per_camera: dict[str, int] = {}
    task = progress.add_task(f"{name} @ {layers or 'all'} layers", total=len(dataset)) if progress else None
    batches = loader(dataset, int(cfg.eval.batch_size), int(cfg.eval.num_workers))
    frames = points = 0
    for items, batch, props in iter_proposals(model, batches, cfg.eval.topk, str(cfg.eval.precision), times):
        if not all(it.sample.has_labels for it in items):
            missing = [it.sample.info.frame_id for it in items if not it.sample.has_labels]
            raise DataError(f"split={cfg.split} of data={cfg.data.name}: frame(s) {missing} have no labels")
        boxes = boxes_on_grid(batch.boxes, model.grid)
        total.update(props, boxes, batch.dontcare, batch.lidar_to_image)
        if per_camera:
            for i, info in enumerate(batch.infos):  # per sample, not per point: a handful per batch
                cam = info.camera or "?"
                if cam not in cameras:
                    cameras[cam] = _metric(cfg, classes)
                cameras[cam].update([props[i]], [boxes[i]], [batch.dontcare[i]], batch.lidar_to_image[i : i + 1])
                frames_per_camera[cam] = frames_per_camera.get(cam, 0) + 1
                points_per_camera[cam] = points_per_camera.get(cam, 0) + int(items[i].sample.points.shape[0])
        frames += batch.size
        points += sum(int(it.sample.points.shape[0]) for it in items)
        if progress is not None:
            progress.advance(task, batch.size)
    row = _row(total.compute_result(), name, model.path, layers, trim, "all", frames, points)
    cam_rows = [
        _row(cameras[c].compute_result(), name, model.path, layers, trim, c, frames_per_camera[c], points_per_camera[c])
        for c in sorted(cameras)
    ]
    return row, cam_rows


def _pct(v: float) -> str:
    return "-" if v != v else f"{100 * v:.2f}"


def results_table(rows: Sequence[EvalRow], classes: Sequence[str], title: str, by: str = "layers") -> Table:
    """A rich table as the paper's: one block per layer count (or camera), a row per model, the best
    value of each column within a block in bold."""
    table = Table(title=title)
    table.add_column("layers" if by == "layers" else "camera", justify="right")
    table.add_column("model")
    for c in (*classes, "mAP"):
        table.add_column(c, justify="right")
    keys: list[Any] = []
    for r in rows:
        k = r.layers if by == "layers" else r.camera
        if k not in keys:
            keys.append(k)
    for bi, k in enumerate(keys):
        block = [r for r in rows if (r.layers if by == "layers" else r.camera) == k]
        cols = [[r.ap[c] for r in block] for c in classes] + [[r.mAP for r in block]]
        best = [max((v for v in col if v == v), default=math.nan) for col in cols]
        for i, r in enumerate(block):
            label = ("all" if k is None else str(k)) if i == 0 else ""
            cells = []
            for j, col in enumerate(cols):
                text = _pct(col[i])
                cells.append(f"[bold]{text}[/bold]" if len(block) > 1 and col[i] == best[j] else text)
            table.add_row(label, r.model, *cells, end_section=i == len(block) - 1 and bi < len(keys) - 1)
    return table


def _csv_text(rows: Sequence[EvalRow], classes: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    gt = [f"gt_{c}" for c in classes]
    w.writerow(["model", "layers", "trim", "camera", *classes, "mAP", *gt, "detections", "frames", "points", "checkpoint"])
    for r in rows:
        w.writerow([
            r.model, "" if r.layers is None else r.layers, r.trim, r.camera,
            *(f"{r.ap[c]:.6f}" for c in classes), f"{r.mAP:.6f}", *(r.num_gt[c] for c in classes),
            r.num_det, r.frames, r.points, r.checkpoint,
        ])
    return buf.getvalue()


def figure_data(rows: Sequence[EvalRow], classes: Sequence[str]) -> dict[str, dict[str, dict[int, float]]]:
    """model -> panel (class or "mAP") -> {layers: AP} of the rows with a layer count."""
    out: dict[str, dict[str, dict[int, float]]] = {}
    for r in rows:
        if r.layers is None:
            continue
        panels = out.setdefault(r.model, {p: {} for p in (*classes, "mAP")})
        for c in classes:
            panels[c][r.layers] = r.ap[c]
        panels["mAP"][r.layers] = r.mAP
    return out


def run(cfg: DictConfig) -> EvalReport:
    """Entry point of ``ragno eval``: evaluates, prints, writes eval.json / eval.csv / eval.png."""
    from ragno.plots import ap_by_layers

    start = time.perf_counter()
    out = run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    e = cfg.eval
    classes = tuple(cfg.data.classes)
    device = resolve_device(str(e.device), "eval.device")
    if device.type == "cpu":
        apply_cpu_threads(e.get("threads", "auto"), int(e.num_workers), "eval.threads")
    paths = find_checkpoints(cfg.ckpt, str(e.checkpoint))
    models = [load_model(p, device) for p in paths]
    compile_net = flag(e.get("compile", False), "eval.compile")
    channels_last = channels_last_choice(e.get("channels_last", "auto"), "eval.channels_last", device.type)
    for m in models:
        prepare_network(m.module.model, channels_last, compile_net)
    times = [CallTimes() for _ in models]
    _check_classes(models, classes)
    names = model_names(models)
    layers = resolve_layers(OmegaConf.to_object(e.layers) if isinstance(e.layers, ListConfig) else e.layers, int(cfg.data.num_layers))
    per_camera = str(cfg.data.name) == "nuscenes" if str(e.per_camera) == "auto" else bool(e.per_camera)
    reader = labelled_reader(cfg)
    report = EvalReport(classes, str(cfg.data.name), str(cfg.split), str(e.trim), e.topk, out=str(out))
    console = wide_console()
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True, disable=not console.is_terminal) as progress:
        for n in layers:
            for model, name, t in zip(models, names, times):
                row, cam_rows = evaluate_model(model, name, cfg, reader, n, per_camera, progress, t)
                report.rows.append(row)
                report.camera_rows += cam_rows
    report.seconds = time.perf_counter() - start

    what = f"{cfg.data.name} {cfg.split}, {'uniform point reduction' if e.trim == 'uniform' else 'test layers'}"
    console.print(results_table(report.rows, classes, f"BEV AP at IoU {float(e.iou):g} (%), {what}"))
    if report.camera_rows:
        for n in layers:
            sub = [r for r in report.camera_rows if r.layers == n]
            label = "all layers" if n is None else f"{n} layers"
            console.print(results_table(sub, classes, f"per camera, {label} (%)", by="camera"))
    write_json(out / "eval.json", {**asdict(report), "config": OmegaConf.to_container(cfg.eval, resolve=True)})
    write_text_atomic(out / "eval.csv", _csv_text(report.rows, classes))
    if report.camera_rows:
        write_text_atomic(out / "eval_cameras.csv", _csv_text(report.camera_rows, classes))
    fig = figure_data(report.rows, classes)
    if fig:
        xlabel = "laser layers at test time" + (" (points kept as a share of the layers)" if e.trim == "uniform" else "")
        ap_by_layers(fig, [*classes, "mAP"], out / "eval.png", title=f"BEV AP (IoU {float(e.iou):g}), {what}", xlabel=xlabel)
    if compile_net:
        for name, t in zip(names, times):
            console.print(f"{name}: {t.summary('batch')}")
    console.print(f"eval: {len(models)} model(s) x {len(layers)} layer count(s) in {report.seconds:.1f} s -> {out}")
    return report
