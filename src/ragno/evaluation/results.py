"""Other detectors' KITTI-format result folders, read for ``ragno eval results=...``.

A result folder holds one ``<frame id>.txt`` per frame, KITTI label lines with a score (type,
truncation, occlusion, alpha, 2D box, h w l, location, rotation_y, score: what OpenPCDet's and
mmdetection3d's KITTI test scripts and ``ragno predict`` write). One folder per test layer count,
one list of folders per detector:

    results=[DIR_64,DIR_32,DIR_16,DIR_8] results_layers=[64,32,16,8]               (one detector)
    results=[[A_64,A_8],[B_64,B_8]] results_layers=[64,8] results_names=[A,B]       (several)

What is checked, at the boundary:

* a file whose frame id is not in the split stops the command, naming the file (a result folder of
  another split, or of the wrong dataset, would otherwise score as if the split's frames had none);
* a frame of the split without a file counts as a frame without detections, and the number of such
  frames is reported per folder (a detector that writes no file for an empty frame is common);
* a malformed line (field count, a non-number, no score) stops the command naming the file and line.

The paper's measure compares axis-aligned BEV squares. A ground truth's square has side
sqrt(w^2 + l^2) (``metrics.gt_regions``); a detection's square is, with ``results_box``:

* ``diagonal``: sqrt(w^2 + l^2), the ground truth's rule, for any detector's rotated boxes;
* ``side``: w (= l), for ragno's own square proposals (``ragno predict`` writes squares as w = l = side);
* ``auto`` (default): ``side`` for a folder that ``ragno predict`` wrote (its ``<folder>.json`` beside
  it names a checkpoint), else ``diagonal``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch
from omegaconf import ListConfig

from ragno.data.kitti import KittiCalib, KittiObject, camera_to_lidar_boxes, parse_label_file
from ragno.errors import ConfigError, DataError
from ragno.models.decode import Proposals

BOX_RULES = ("auto", "diagonal", "side")


@dataclass(frozen=True)
class ResultFolder:
    """One folder of one detector's results at one test layer count (None: unaltered clouds)."""

    detector: str
    path: Path
    layers: int | None


@dataclass
class FolderRead:
    """One folder's detections, by frame id, and what was not in it."""

    folder: ResultFolder
    objects: dict[str, list[KittiObject]]
    missing: list[str] = field(default_factory=list)  # frames of the split without a file (no detections)
    box_rule: str = "diagonal"

    @property
    def num_detections(self) -> int:
        return sum(len(v) for v in self.objects.values())


def _as_list(value: Any) -> list[Any]:
    if isinstance(value, (list, tuple, ListConfig)):
        return list(value)
    return [value]


def result_folders(results: Any, layers: Any, names: Any) -> list[ResultFolder]:
    """``results`` / ``results_layers`` / ``results_names`` as one ``ResultFolder`` per folder.

    ``results``: a folder, a list of folders (one detector) or a list of such lists (several);
    ``layers``: one layer count (or null) per folder of each detector; ``names``: one per detector
    (default: each detector's first folder's parent folder name, made unique).

    Raises:
        ConfigError: lists of different lengths, a layer count that is not a positive integer, names
            that repeat.
        DataError: a folder that does not exist.
    """
    items = _as_list(results)
    if not items:
        raise ConfigError("results= is an empty list: give one folder per test layer count")
    nested = any(isinstance(x, (list, tuple, ListConfig)) for x in items)
    if nested and not all(isinstance(x, (list, tuple, ListConfig)) for x in items):
        raise ConfigError("results= mixes folders and lists of folders: give a list of folders, or a list of such lists")
    detectors = [list(x) for x in items] if nested else [items]
    counts = [None] if layers is None else _as_list(layers)
    for d in detectors:
        if len(d) != len(counts):
            raise ConfigError(
                f"results_layers={list(counts)} has {len(counts)} entries but a detector has {len(d)} result folders "
                f"({[str(p) for p in d]}): give one layer count per folder"
            )
    for n in counts:
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ConfigError(f"results_layers entries must be positive integers (or null: unaltered clouds), got {n!r}")
    if len(set(counts)) != len(counts):
        raise ConfigError(f"results_layers={list(counts)} repeats a layer count")
    if names is None:
        base = [Path(str(d[0])).expanduser().resolve().parent.name or f"detector{i + 1}" for i, d in enumerate(detectors)]
        labels = [b if base.count(b) == 1 else f"{b}{i + 1}" for i, b in enumerate(base)]
    else:
        labels = [str(x) for x in _as_list(names)]
        if len(labels) != len(detectors):
            raise ConfigError(f"results_names={labels} has {len(labels)} names for {len(detectors)} detector(s)")
    if len(set(labels)) != len(labels):
        raise ConfigError(f"results_names={labels}: each detector needs its own name")
    out = []
    for label, folders in zip(labels, detectors):
        for folder, n in zip(folders, counts):
            path = Path(str(folder)).expanduser()
            if not path.is_dir():
                raise DataError(f"results: {path}: result folder not found")
            out.append(ResultFolder(label, path, None if n is None else int(n)))
    return out


def box_rule(folder: Path, rule: str) -> str:
    """``results_box``'s rule for ``folder``: ``diagonal`` or ``side`` (module docstring)."""
    if rule not in BOX_RULES:
        raise ConfigError(f"eval.results_box must be one of {list(BOX_RULES)}, got {rule!r}")
    if rule != "auto":
        return rule
    manifest = folder.parent / f"{folder.name}.json"
    if manifest.is_file():
        try:
            doc = json.loads(manifest.read_text())
        except (OSError, ValueError):
            return "diagonal"
        if isinstance(doc, dict) and "checkpoint" in doc:
            return "side"
    return "diagonal"


def read_folder(folder: ResultFolder, frame_ids: Sequence[str], rule: str = "auto") -> FolderRead:
    """Every result file of ``folder`` for the split's ``frame_ids`` (module docstring's checks).

    Raises:
        DataError: a file of a frame that is not in the split, or a malformed line (file and line named).
    """
    wanted = set(frame_ids)
    files = sorted(p for p in folder.path.iterdir() if p.suffix == ".txt")
    stray = [p for p in files if p.stem not in wanted]
    if stray:
        more = f" (and {len(stray) - 1} more)" if len(stray) > 1 else ""
        raise DataError(
            f"{stray[0]}: frame {stray[0].stem!r} is not in the split being scored ({len(frame_ids)} frames){more}: "
            "results of another split or dataset?"
        )
    objects: dict[str, list[KittiObject]] = {}
    for p in files:
        objs = parse_label_file(p)
        for n, o in enumerate(objs, start=1):
            if o.score is None:
                raise DataError(f"{p}: object {n} ({o.type}) has no score: a result line has 16 fields, the last the score")
            if not all(math.isfinite(v) for v in (o.h, o.w, o.l, *o.location, o.rotation_y, o.score)):
                raise DataError(f"{p}: object {n} ({o.type}) has a value that is not finite")
        objects[p.stem] = objs
    missing = [f for f in frame_ids if f not in objects]
    return FolderRead(folder, objects, missing, box_rule(folder.path, rule))


def detections_to_proposals(
    objects: Sequence[KittiObject], calib: KittiCalib, classes: Sequence[str], class_map: Mapping[str, str], rule: str
) -> tuple[Proposals, int]:
    """A frame's result objects as the paper's BEV squares in the LiDAR frame, by decreasing score.

    Types that ``class_map`` does not map onto ``classes`` are left out and counted (second value).
    """
    index = {c: i for i, c in enumerate(classes)}
    keep = [o for o in objects if class_map.get(o.type, o.type) in index]
    other = len(objects) - len(keep)
    if not keep:
        e = torch.zeros(0)
        return Proposals(torch.zeros(0, 2), e, e.clone(), torch.zeros(0, dtype=torch.long)), other
    f64 = dict(dtype=torch.float64)
    center, size, _ = camera_to_lidar_boxes(
        torch.tensor([o.location for o in keep], **f64),
        torch.tensor([[o.h, o.w, o.l] for o in keep], **f64),
        torch.tensor([o.rotation_y for o in keep], **f64),
        calib,
    )
    l, w = size[:, 0], size[:, 1]
    side = w if rule == "side" else torch.sqrt(l * l + w * w)
    score = torch.tensor([float(o.score) for o in keep], dtype=torch.float32)
    label = torch.tensor([index[class_map.get(o.type, o.type)] for o in keep], dtype=torch.long)
    order = torch.sort(score, descending=True, stable=True).indices
    return Proposals(center[order, :2].float(), side[order].float(), score[order], label[order]), other
