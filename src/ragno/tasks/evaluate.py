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

``results=`` scores any detector's KITTI-format result folders instead of (or beside) checkpoints, one
folder per test layer count (``results_layers``), several detectors at once (``ragno.evaluation.results``): the
same table, JSON, CSV and figure with the paper's measure, and the standard KITTI BEV AP on rotated
boxes (``ragno.evaluation.kitti_bev``: R40 and R11, easy / moderate / hard) in a second table, ``eval_kitti.csv``
and ``eval_kitti.png``. The layers of a result folder are whatever its detector saw: ``ragno data
reduce`` writes the copies of the split that such a detector is run on.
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

from ragno.compose.inference import TrainedModel, find_checkpoints, iter_proposals, load_model, loader, model_names, resolve_device
from ragno.compose.module import boxes_on_grid
from ragno.data.build import build_reader, build_targets, build_voxelizer, eval_stages
from ragno.data.grid import BEVGrid
from ragno.data.io import write_text_atomic
from ragno.data.kitti import KittiReader, parse_calib
from ragno.data.nuscenes import NuScenesReader
from ragno.data.pipeline import PipelineDataset
from ragno.data.trim import eval_trim
from ragno.errors import CheckpointError, ConfigError, DataError
from ragno.evaluation.export import box_cuboids, camera_transform, image_boxes, kitti_objects
from ragno.evaluation.kitti_bev import DIFFICULTIES, KittiFrameObjects, kitti_bev_ap
from ragno.evaluation.metrics import BEVAveragePrecision
from ragno.evaluation.nuscenes_det import DIST_THS, TP_ERRORS, FrameBoxes, NuScenesDetResult, nuscenes_ap
from ragno.evaluation.results import FolderRead, detections_to_proposals, read_folder, result_folders
from ragno.models.decode import Proposals
from ragno.models.two_stage import TwoStage
from ragno.runtime.console import wide_console
from ragno.runtime.speed import CallTimes, channels_last_choice, flag, prepare_network
from ragno.runtime.threads import apply_cpu_threads
from ragno.structures import ProcessedSample
from ragno.tasks.train import run_dir, write_json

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
    # results= rows: the KITTI BEV AP on rotated boxes (``kitti_summary``), frames of the split
    # without a result file (no detections), detections centred outside the search space and of other types
    kitti: dict[str, Any] | None = None
    # the same for KITTI's 3D AP (results= rows, and checkpoints with a second stage's boxes)
    kitti3d: dict[str, Any] | None = None
    # nuScenes' detection measure of a second stage's boxes on nuScenes data (``nuscenes_summary``)
    nuscenes: dict[str, Any] | None = None
    missing_frames: int = 0
    outside: int = 0
    other_types: int = 0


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
        ConfigError: a count outside [1, num_layers] or a value of the wrong type.
    """
    if spec is None:
        return [None]
    if isinstance(spec, str):
        if spec != "auto":
            raise ConfigError(f"eval.layers must be a list of layer counts, an int, null or auto, got {spec!r}")
        return sorted({max(1, round(n * num_layers / 64)) for n in PAPER_LAYERS}, reverse=True)
    values = list(spec) if isinstance(spec, (list, tuple, ListConfig)) else [spec]
    if not values:
        return [None]
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"eval.layers entries must be integers, got {v!r}")
        if not 1 <= v <= num_layers:
            raise ConfigError(f"eval.layers={v} is not in [1, {num_layers}]: the data has {num_layers} layers (data.num_layers)")
        out.append(int(v))
    return out


def _check_classes(models: Sequence[TrainedModel], classes: tuple[str, ...]) -> None:
    for m in models:
        if tuple(m.classes) != classes:
            raise CheckpointError(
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
    # KITTI's measures for a second stage's boxes, on KITTI-layout data (the label files' objects)
    kitti = isinstance(reader, KittiReader) and flag(cfg.eval.get("kitti", True), "eval.kitti")
    gt_frames: list[KittiFrameObjects] = []
    det_frames: list[KittiFrameObjects] = []
    # nuScenes' measure (centre distance) for a second stage's boxes on nuScenes data
    nus = isinstance(reader, NuScenesReader) and flag(cfg.eval.get("nuscenes", True), "eval.nuscenes")
    nus_gt: list[FrameBoxes] = []
    nus_det: list[FrameBoxes] = []
    stage = str(cfg.eval.get("stage", "final"))
    for items, batch, props in iter_proposals(model, batches, cfg.eval.topk, str(cfg.eval.precision), times, stage):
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
        if kitti and all(p.box is not None for p in props):
            for it, p in zip(items, props):
                fid = it.sample.info.frame_id
                objects, _, _ = reader.labels(fid, parse_calib(reader.files(fid)["calib"]))
                gt_frames.append(KittiFrameObjects.from_objects(objects))
                det_frames.append(refined_objects(it, p, classes))
        if nus and all(p.box is not None for p in props):
            nus_gt += [FrameBoxes.of_boxes(b) for b in boxes]
            nus_det += [FrameBoxes.of_detections(p.box, p.label, p.score) for p in props]
        frames += batch.size
        points += sum(int(it.sample.points.shape[0]) for it in items)
        if progress is not None:
            progress.advance(task, batch.size)
    row = _row(total.compute_result(), name, model.path, layers, trim, "all", frames, points)
    if det_frames and len(det_frames) == frames:
        row.kitti, row.kitti3d = kitti_measures(gt_frames, det_frames, classes)
    if nus_det and len(nus_det) == frames:
        row.nuscenes = nuscenes_summary(nuscenes_ap(nus_gt, nus_det, classes))
    cam_rows = [
        _row(cameras[c].compute_result(), name, model.path, layers, trim, c, frames_per_camera[c], points_per_camera[c])
        for c in sorted(cameras)
    ]
    return row, cam_rows


@dataclass
class FrameTruth:
    """One frame's ground truth for scoring result files: the paper's measure's boxes (LiDAR frame, on
    the search space), DontCare regions and projection, and the label file's objects (KITTI's measure)."""

    calib: Any
    boxes: Any
    dontcare: Any
    lidar_to_image: Any
    objects: Any  # ``KittiFrameObjects`` of the label file (None without KITTI's measure)


def frame_truths(reader: KittiReader, grid: BEVGrid, kitti: bool) -> dict[str, FrameTruth]:
    """Every frame's ``FrameTruth`` from its label and calibration files (no scan or image is read),
    once for all result folders."""
    out: dict[str, FrameTruth] = {}
    for fid in reader.frame_ids:
        calib = parse_calib(reader.files(fid)["calib"])
        objects, boxes, dontcare = reader.labels(fid, calib)
        kitti_objects = KittiFrameObjects.from_objects(objects) if kitti else None
        out[fid] = FrameTruth(calib, boxes_on_grid([boxes], grid)[0], dontcare, calib.lidar_to_image(reader.camera), kitti_objects)
    return out


def results_grid(cfg: DictConfig) -> BEVGrid:
    """The search space of ``eval.results_range`` (a grid whose cell size does not matter here)."""
    r = cfg.eval.get("results_range") or {"x": [0.0, 50.0], "y": [-25.0, 25.0]}
    try:
        x, y = (float(r["x"][0]), float(r["x"][1])), (float(r["y"][0]), float(r["y"][1]))
    except (KeyError, TypeError, IndexError, ValueError):
        raise ConfigError(f"eval.results_range must be {{x: [min, max], y: [min, max]}} (m), got {r}") from None
    if not (x[0] < x[1] and y[0] < y[1]):
        raise ConfigError(f"eval.results_range must have min < max, got x {list(x)}, y {list(y)}")
    cell = min(x[1] - x[0], y[1] - y[0]) / 8
    return BEVGrid(x, y, cell, 1)


def evaluate_results(
    read: FolderRead, cfg: DictConfig, reader: KittiReader, truths: dict[str, FrameTruth], grid: BEVGrid, kitti: bool
) -> EvalRow:
    """The paper's BEV AP (and KITTI's, with ``kitti``) of one result folder on the command's split."""
    classes = tuple(cfg.data.classes)
    metric = _metric(cfg, classes)
    topk = cfg.eval.topk
    outside = other = 0
    kept_dets = 0
    gt_frames, det_frames = [], []
    for fid in reader.frame_ids:
        t = truths[fid]
        objs = read.objects.get(fid, [])
        props, n_other = detections_to_proposals(objs, t.calib, classes, reader.class_map, read.box_rule)
        other += n_other
        inside = grid.inside(props.center)
        outside += int((~inside).sum())
        props = _take(props, inside)
        if topk is not None and len(props) > int(topk):
            props = _take(props, slice(0, int(topk)))
        kept_dets += len(props)
        metric.update([props], [t.boxes], [t.dontcare], t.lidar_to_image[None])
        if kitti:
            gt_frames.append(t.objects)
            det_frames.append(KittiFrameObjects.from_objects(objs))
    row = _row(metric.compute_result(), read.folder.detector, read.folder.path, read.folder.layers, "results", "all",
               len(reader.frame_ids), 0)
    row.num_det = kept_dets
    row.missing_frames, row.outside, row.other_types = len(read.missing), outside, other
    if kitti:
        row.kitti, row.kitti3d = kitti_measures(gt_frames, det_frames, classes)
    return row


def kitti_measures(gt_frames: Sequence[KittiFrameObjects], det_frames: Sequence[KittiFrameObjects],
                   classes: Sequence[str]) -> tuple[dict[str, Any], dict[str, Any]]:  # fmt: skip
    """KITTI's BEV and 3D AP (``kitti_summary`` each) of the frames' detections."""
    return tuple(kitti_summary(kitti_bev_ap(gt_frames, det_frames, classes=classes, metric=m)) for m in ("bev", "3d"))  # type: ignore[return-value]


def refined_objects(item: ProcessedSample, props: Proposals, classes: Sequence[str]) -> KittiFrameObjects:
    """A second stage's boxes of one sample as KITTI detections (camera frame, 2D boxes projected), as
    ``ragno predict`` writes them."""
    s = item.sample
    cuboids = box_cuboids(props)
    cuboids = cuboids.replace(box2d=image_boxes(cuboids, s.lidar_to_image, s.image_hw))
    return KittiFrameObjects.from_objects(kitti_objects(cuboids, classes, camera_transform(s.info)))


def _take(p: Proposals, index: Any) -> Proposals:
    """The proposals ``index`` (a mask or a slice) selects, in their order."""
    return p.select(index)


def kitti_summary(res: Any) -> dict[str, Any]:
    """A ``KittiBEVResult`` as the JSON of an ``EvalRow``: AP by class, difficulty and interpolation
    (fractions; NaN without ground truth), valid ground truths, the mean over classes, the IoU thresholds."""
    return {
        "ap": {c: {d: {"r40": res.ap(c, d, "R40"), "r11": res.ap(c, d, "R11")} for d in DIFFICULTIES} for c in res.classes},
        "num_gt": {c: {d: int(res.num_gt[i, j]) for j, d in enumerate(DIFFICULTIES)} for i, c in enumerate(res.classes)},
        "mean": {d: {"r40": res.mean(d, "R40"), "r11": res.mean(d, "R11")} for d in DIFFICULTIES},
        "min_overlap": dict(zip(res.classes, (float(v) for v in res.min_overlap))),
    }


def nuscenes_summary(res: NuScenesDetResult) -> dict[str, Any]:
    """A ``NuScenesDetResult`` as the JSON of an ``EvalRow``: AP by class and distance threshold (fractions),
    each class's AP and the mAP, the true-positive errors by class and their means, the counts."""
    return {
        "ap": {c: {f"{t:g}": float(res.ap[i, j]) for j, t in enumerate(res.dist_ths)} for i, c in enumerate(res.classes)},
        "class_ap": {c: float(res.class_ap[i]) for i, c in enumerate(res.classes)},
        "mAP": res.mAP,
        "errors": {c: {e: float(res.errors[i, k]) for k, e in enumerate(TP_ERRORS)} for i, c in enumerate(res.classes)},
        "mean_errors": {e: res.mean_error(e) for e in TP_ERRORS},
        "num_gt": {c: int(res.num_gt[i]) for i, c in enumerate(res.classes)},
        "ignored": {c: int(res.ignored[i]) for i, c in enumerate(res.classes)},
    }


def nuscenes_table(rows: Sequence[EvalRow], classes: Sequence[str]) -> Table:
    """nuScenes' detection measure of the rows that have it: AP (%) per class and mAP, mATE (m), mASE, mAOE (rad)."""
    ths = ", ".join(f"{t:g}" for t in DIST_THS)
    table = Table(title=f"nuScenes detection AP of the boxes (%; centre distance {ths} m) and true-positive errors")
    table.add_column("layers", justify="right")
    table.add_column("detector")
    for c in (*classes, "mAP", "mATE", "mASE", "mAOE"):
        table.add_column(c, justify="right")
    for r in rows:
        k = r.nuscenes
        if k is None:
            continue
        errs = [("-" if v != v else f"{v:.3f}") for v in (k["mean_errors"][e] for e in TP_ERRORS)]
        table.add_row("all" if r.layers is None else str(r.layers), r.model, *(_pct(k["class_ap"][c]) for c in classes),
                      _pct(k["mAP"]), *errs)  # fmt: skip
    return table


def _nuscenes_csv_text(rows: Sequence[EvalRow], classes: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["detector", "layers", "class", *(f"AP_{t:g}m" for t in DIST_THS), "AP", *TP_ERRORS, "num_gt", "checkpoint"])
    for r in rows:
        k = r.nuscenes
        if k is None:
            continue
        for c in classes:
            aps = [f"{k['ap'][c][f'{t:g}']:.6f}" for t in DIST_THS]
            errs = [f"{k['errors'][c][e]:.6f}" for e in TP_ERRORS]
            layers = "" if r.layers is None else r.layers
            w.writerow([r.model, layers, c, *aps, f"{k['class_ap'][c]:.6f}", *errs, k["num_gt"][c], r.checkpoint])
    return buf.getvalue()


#: EvalRow fields of KITTI's measures, their names in titles and their files (eval_<stem>.csv / .png).
KITTI_MEASURES: tuple[tuple[str, str, str], ...] = (("kitti", "BEV", "kitti"), ("kitti3d", "3D", "kitti3d"))


def kitti_table(rows: Sequence[EvalRow], classes: Sequence[str], interpolation: str, key: str = "kitti") -> Table:
    """KITTI's BEV (``key`` "kitti") or 3D ("kitti3d") AP (%) of the rows that have it: a column per class
    and difficulty, and the mean at moderate."""
    what = dict((k, m) for k, m, _ in KITTI_MEASURES)[key]
    table = Table(title=f"KITTI {what} AP|{interpolation.upper()} on rotated boxes (%; IoU 0.7 Car, 0.5 Pedestrian and Cyclist)")
    table.add_column("layers", justify="right")
    table.add_column("detector")
    for c in classes:
        for d in ("easy", "mod.", "hard"):
            table.add_column(f"{c} {d}", justify="right")
    table.add_column("mAP mod.", justify="right")
    for r in rows:
        k = getattr(r, key)
        if k is None:
            continue
        cells = [_pct(k["ap"][c][d][interpolation]) for c in classes for d in ("easy", "moderate", "hard")]
        table.add_row("all" if r.layers is None else str(r.layers), r.model, *cells, _pct(k["mean"]["moderate"][interpolation]))
    return table


def few_ground_truths(rows: Sequence[EvalRow], classes: Sequence[str]) -> str:
    """The classes and difficulties of KITTI's measure with 1-40 valid ground truths, and the highest AP|R40
    each allows (the devkit's quantisation: on small sets KITTI's AP is low whatever the boxes)."""
    if not rows:
        return ""
    num = rows[0].kitti["num_gt"]
    parts = [f"{c} {d} N = {num[c][d]}, at most {100 * (num[c][d] - 1) / 40:.1f} %"
             for c in classes for d in DIFFICULTIES if 0 < num[c][d] <= 40]  # fmt: skip
    return "; ".join(parts)


def _kitti_csv_text(rows: Sequence[EvalRow], classes: Sequence[str], key: str = "kitti") -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["detector", "layers", "class", "difficulty", "AP_R40", "AP_R11", "num_gt", "folder"])
    for r in rows:
        k = getattr(r, key)
        if k is None:
            continue
        for c in (*classes, "mAP"):
            for d in ("easy", "moderate", "hard"):
                if c == "mAP":
                    v, n = k["mean"][d], ""
                else:
                    v, n = k["ap"][c][d], k["num_gt"][c][d]
                w.writerow([r.model, "" if r.layers is None else r.layers, c, d, f"{v['r40']:.6f}", f"{v['r11']:.6f}", n, r.checkpoint])
    return buf.getvalue()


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
    from ragno.pictures.plots import ap_by_layers

    start = time.perf_counter()
    out = run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    e = cfg.eval
    classes = tuple(cfg.data.classes)
    if cfg.get("ckpt") is None and cfg.get("results") is None:
        raise ConfigError("ragno eval needs ckpt=... (checkpoints, run or sweep folders) or results=... (KITTI-format result folders)")
    folders = result_folders(cfg.results, cfg.get("results_layers"), cfg.get("results_names")) if cfg.get("results") is not None else []
    models: list[TrainedModel] = []
    if cfg.get("ckpt") is not None:
        device = resolve_device(str(e.device), "eval.device")
        if device.type == "cpu":
            apply_cpu_threads(e.get("threads", "auto"), int(e.num_workers), "eval.threads")
        paths = find_checkpoints(cfg.ckpt, str(e.checkpoint))
        models = [load_model(p, device) for p in paths]
    stage = str(e.get("stage", "final"))
    if stage not in ("final", "rpn"):
        raise ConfigError(f"eval.stage must be final or rpn, got {stage!r}")
    for m in models if stage == "rpn" else []:
        if not isinstance(m.module.model, TwoStage):
            raise ConfigError(f"eval.stage=rpn scores a second-stage checkpoint's first stage; {m.path} has no second stage (refine=none)")
    compile_net = flag(e.get("compile", False), "eval.compile")
    if models:
        channels_last = channels_last_choice(e.get("channels_last", "auto"), "eval.channels_last", device.type)
        for m in models:
            prepare_network(m.module.model, channels_last, compile_net)
    times = [CallTimes() for _ in models]
    _check_classes(models, classes)
    names = model_names(models)
    layers = resolve_layers(OmegaConf.to_object(e.layers) if isinstance(e.layers, ListConfig) else e.layers, int(cfg.data.num_layers))
    per_camera = str(cfg.data.name) in ("nuscenes", "synthetic_nuscenes") if str(e.per_camera) == "auto" else bool(e.per_camera)
    reader = labelled_reader(cfg)
    if folders and not isinstance(reader, KittiReader):
        raise ConfigError(
            f"results= scores KITTI-format result files on KITTI-layout data (data=kitti or data=synthetic), not data={cfg.data.name}"
        )
    report = EvalReport(classes, str(cfg.data.name), str(cfg.split), str(e.trim), e.topk, out=str(out))
    console = wide_console()
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True, disable=not console.is_terminal) as progress:
        for n in layers if models else []:
            for model, name, t in zip(models, names, times):
                row, cam_rows = evaluate_model(model, name, cfg, reader, n, per_camera, progress, t)
                report.rows.append(row)
                report.camera_rows += cam_rows
        if folders:
            kitti = flag(e.get("kitti", True), "eval.kitti")
            grid = results_grid(cfg)
            truths = frame_truths(reader, grid, kitti)
            task = progress.add_task("result folders", total=len(folders))
            for folder in folders:
                read = read_folder(folder, reader.frame_ids, str(e.get("results_box", "auto")))
                report.rows.append(evaluate_results(read, cfg, reader, truths, grid, kitti))
                progress.advance(task)
    report.seconds = time.perf_counter() - start

    what = f"{cfg.data.name} {cfg.split}, {'uniform point reduction' if e.trim == 'uniform' else 'test layers'}"
    if not models:
        what = f"{cfg.data.name} {cfg.split}, result folders"
    report.rows.sort(key=lambda r: (0, 0) if r.layers is None else (1, -r.layers))  # unaltered first, then by layers (stable)
    console.print(results_table(report.rows, classes, f"BEV AP at IoU {float(e.iou):g} (%), {what}"))
    for r in report.rows:
        notes = []
        if r.missing_frames:
            notes.append(f"{r.missing_frames} of {r.frames} frames without a result file (no detections)")
        if r.outside:
            notes.append(f"{r.outside} detections centred outside the search space left out")
        if r.other_types:
            notes.append(f"{r.other_types} detections of other types left out")
        if notes:
            console.print(f"{r.model} @ {r.layers or 'all'} layers ({r.checkpoint}): " + "; ".join(notes))
    for key, _, _ in KITTI_MEASURES:
        kitti_rows = [r for r in report.rows if getattr(r, key) is not None]
        for interp in ("r40", "r11") if kitti_rows else ():
            console.print(kitti_table(kitti_rows, classes, interp, key))
    few = few_ground_truths([r for r in report.rows if r.kitti is not None], classes)
    if few:
        console.print(f"note: KITTI's AP|R40 cannot exceed (N - 1) / 40 with N valid ground truths (one score threshold per "
                      f"true positive, point 0 left out): {few}")  # fmt: skip
    nus_rows = [r for r in report.rows if r.nuscenes is not None]
    if nus_rows:
        console.print(nuscenes_table(nus_rows, classes))
    if report.camera_rows:
        for n in layers:
            sub = [r for r in report.camera_rows if r.layers == n]
            label = "all layers" if n is None else f"{n} layers"
            console.print(results_table(sub, classes, f"per camera, {label} (%)", by="camera"))
    write_json(out / "eval.json", {**asdict(report), "config": OmegaConf.to_container(cfg.eval, resolve=True)})
    write_text_atomic(out / "eval.csv", _csv_text(report.rows, classes))
    if report.camera_rows:
        write_text_atomic(out / "eval_cameras.csv", _csv_text(report.camera_rows, classes))
    for key, what, stem in KITTI_MEASURES:
        kitti_rows = [r for r in report.rows if getattr(r, key) is not None]
        if not kitti_rows:
            continue
        write_text_atomic(out / f"eval_{stem}.csv", _kitti_csv_text(kitti_rows, classes, key))
        kfig = {r.model: {c: {} for c in (*classes, "mAP")} for r in kitti_rows if r.layers is not None}
        for r in kitti_rows:
            if r.layers is not None:
                k = getattr(r, key)
                for c in classes:
                    kfig[r.model][c][r.layers] = k["ap"][c]["moderate"]["r40"]
                kfig[r.model]["mAP"][r.layers] = k["mean"]["moderate"]["r40"]
        if kfig:
            ap_by_layers(kfig, [*classes, "mAP"], out / f"eval_{stem}.png", title=f"KITTI {what} AP|R40, moderate, rotated boxes",
                         xlabel="laser layers at test time")
    if nus_rows:
        write_text_atomic(out / "eval_nuscenes.csv", _nuscenes_csv_text(nus_rows, classes))
        nfig = {r.model: {c: {} for c in (*classes, "mAP")} for r in nus_rows if r.layers is not None}
        for r in nus_rows:
            if r.layers is not None:
                for c in classes:
                    nfig[r.model][c][r.layers] = r.nuscenes["class_ap"][c]
                nfig[r.model]["mAP"][r.layers] = r.nuscenes["mAP"]
        if nfig:
            ap_by_layers(nfig, [*classes, "mAP"], out / "eval_nuscenes.png", title="nuScenes detection AP of the boxes (centre distance)",
                         xlabel="laser layers at test time")  # fmt: skip
    fig = figure_data(report.rows, classes)
    if fig:
        xlabel = "laser layers at test time" + (" (points kept as a share of the layers)" if e.trim == "uniform" else "")
        ap_by_layers(fig, [*classes, "mAP"], out / "eval.png", title=f"BEV AP (IoU {float(e.iou):g}), {what}", xlabel=xlabel)
    if compile_net:
        for name, t in zip(names, times):
            console.print(f"{name}: {t.summary('batch')}")
    done = f"{len(models)} model(s) x {len(layers)} layer count(s)" if models else ""
    if folders:
        done += (" and " if done else "") + f"{len(folders)} result folder(s)"
    console.print(f"eval: {done} in {report.seconds:.1f} s -> {out}")
    return report
