"""Ground-truth sampling ("copy-paste", SECOND's database sampling, OpenPCDet's ``gt_sampling``): objects of
other training samples, with their LiDAR points, pasted into the sample being trained on.

For few real frames (``sampling=gt``; docs/results/real.md): 30 keyframes of one street hold a few hundred
cars, each seen in one place; pasting them elsewhere shows the network the same objects against other
backgrounds and at other azimuths, as OpenPCDet does for every KITTI and nuScenes LiDAR training.

* ``build_bank``: once per training, every class box of the training split with at least ``min_points``
  LiDAR points inside (after the field-of-view filter), with those points (x, y, z, intensity, layer), in
  the LiDAR frame of its own sample.
* ``GTSampling``: for each class, ``max(0, count - boxes of that class already there)`` objects drawn from
  the bank (uniformly, with replacement); each is turned about the sensor's z axis to an azimuth drawn
  uniformly over the sample's points' azimuths (its range, height, yaw relative to the ray, ring of every
  point and point density are kept: a rotation about the spinning LiDAR's axis is a pose it could have been
  seen in), then kept if its centre projects into the image and its bird's-eye square (side: the box's
  diagonal + ``margin``) overlaps no box of the sample (``IGNORE`` boxes included) and no earlier draw.
  The sample's points inside a pasted box are removed (counted as ``"gt_sampling"``), the object's points
  that project outside the image are not pasted, and the boxes are appended (``box2d`` unknown, NaN).

The image is not changed: for image models the pasted objects have no image content (mmdetection3d's
multi-modal configs paste without image patches too); the stage is meant for LiDAR-only presets, and a
warning says so when an image branch is configured. Before the layer trim: a ``_few`` model then trims
the pasted objects' rings with the scene's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import torch
from torch import Tensor

from ragno.errors import ConfigError, DataError
from ragno.geometry import in_image, points_in_boxes, project, rotation_z
from ragno.structures import IGNORE, Boxes, Sample

__all__ = ["GTSampling", "ObjectBank", "build_bank"]

REASON = "gt_sampling"


@dataclass(frozen=True)
class ObjectBank:
    """Objects to paste, with their points.

    Attributes:
        points (Tensor[M, 4], float32): every object's points (x, y, z, intensity), object after object, each in
            the LiDAR frame of the sample it was taken from.
        layer (Tensor[M], long): each point's laser layer.
        offsets (Tensor[K + 1], long): object k's points are ``points[offsets[k]:offsets[k + 1]]``.
        center, size (Tensor[K, 3]); yaw (Tensor[K]); label (Tensor[K], long): the objects' boxes.
        names (tuple[str, ...]): the dataset's type name of each object.
        num_layers: the sensor's layer count (every sample the bank is pasted into must have it).
        classes (tuple[str, ...]): the class names that ``label`` indexes.
    """

    points: Tensor
    layer: Tensor
    offsets: Tensor
    center: Tensor
    size: Tensor
    yaw: Tensor
    label: Tensor
    names: tuple[str, ...]
    num_layers: int
    classes: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.label.shape[0])

    def counts(self) -> dict[str, int]:
        """Objects per class name."""
        return {c: int((self.label == i).sum()) for i, c in enumerate(self.classes)}


def object_points(sample: Sample) -> tuple[Tensor, Tensor]:
    """Which class box each point of ``sample`` lies in: (point index, box index), both Tensor[Q] long, sorted by box
    (a point inside two boxes counts for the first). ``IGNORE`` boxes take no points."""
    b = sample.boxes
    cls = torch.nonzero(b.label != IGNORE).flatten()
    if not len(cls) or not sample.points.shape[0]:
        empty = torch.zeros(0, dtype=torch.long)
        return empty, empty
    inside = points_in_boxes(sample.points, b.center[cls], b.size[cls], b.yaw[cls])  # [N, P]
    hit = inside.any(dim=0)
    first = inside.to(torch.uint8).argmax(dim=0)  # the first box holding each point
    idx = torch.nonzero(hit).flatten()
    box = cls[first[idx]]
    order = torch.argsort(box, stable=True)
    return idx[order], box[order]


def build_bank(samples: Iterable[Sample], classes: Sequence[str], min_points: int = 5) -> ObjectBank:
    """Every class box of ``samples`` with at least ``min_points`` points inside, and those points.

    Raises:
        ConfigError: ``min_points`` below 1.
        DataError: samples of sensors with different layer counts.
    """
    if int(min_points) < 1:
        raise ConfigError(f"sampling.min_points must be >= 1 (an object without points teaches nothing), got {min_points}")
    parts: dict[str, list] = {k: [] for k in ("points", "layer", "count", "center", "size", "yaw", "label")}
    names: list[str] = []
    num_layers = None
    for s in samples:
        if num_layers is None:
            num_layers = s.num_layers
        elif s.num_layers != num_layers:
            raise DataError(f"{s.info.frame_id}: a {s.num_layers}-layer scan among {num_layers}-layer ones: one bank is one sensor's")
        idx, box = object_points(s)
        count = torch.bincount(box, minlength=len(s.boxes))
        keep = (count >= int(min_points)) & (s.boxes.label != IGNORE)
        take = keep[box]
        parts["points"].append(s.points[idx[take]])
        parts["layer"].append(s.layer[idx[take]])
        parts["count"].append(count[keep])
        for k in ("center", "size", "yaw", "label"):
            parts[k].append(getattr(s.boxes, k)[keep])
        names += [n for n, k in zip(s.boxes.names, keep.tolist()) if k]
    if num_layers is None:
        raise DataError("sampling=gt: the training split has no sample to take objects from")
    cat = {k: torch.cat(v) if v else torch.zeros(0) for k, v in parts.items()}
    offsets = torch.zeros(len(cat["label"]) + 1, dtype=torch.long)
    offsets[1:] = torch.cumsum(cat["count"].long(), 0)
    return ObjectBank(cat["points"].float(), cat["layer"].long(), offsets, cat["center"].float(), cat["size"].float(),
                      cat["yaw"].float(), cat["label"].long(), tuple(names), int(num_layers), tuple(classes))


def _bev_overlap(a_center: Tensor, a_side: Tensor, b_center: Tensor, b_side: Tensor) -> Tensor:
    """Bool Tensor[A, B]: axis-aligned BEV squares (centre x, y; side) of a and b overlap."""
    d = (a_center[:, None, :2] - b_center[None, :, :2]).abs()
    reach = (a_side[:, None] + b_side[None, :]) / 2
    return (d < reach[..., None]).all(dim=-1)


class GTSampling:
    """Paste objects of the ``bank`` into each training sample (see the module's docstring).

    Args:
        bank: the objects (``build_bank`` of the training split; ``ragno.data.build`` makes it).
        counts: class name -> how many objects of that class a sample should hold after pasting (OpenPCDet's
            ``SAMPLE_GROUPS``: Car 15, Pedestrian 10, Cyclist 10 on KITTI's whole front view).
        margin: metres added to each square's side in the collision test.
        p: probability of sampling at all in a sample.
        min_depth: a pasted centre nearer than this to the camera (m) is not pasted.
    """

    def __init__(self, bank: ObjectBank, counts: Mapping[str, int], margin: float = 0.5, p: float = 1.0,
                 min_depth: float = 0.1) -> None:
        unknown = [c for c in counts if c not in bank.classes]
        if unknown:
            raise ConfigError(f"sampling.counts names classes the data does not have: {unknown} (classes: {list(bank.classes)})")
        if any(int(v) < 0 for v in counts.values()):
            raise ConfigError(f"sampling.counts must be >= 0 per class, got {dict(counts)}")
        if not 0.0 <= float(p) <= 1.0:
            raise ConfigError(f"sampling.p must be a probability in [0, 1], got {p}")
        if float(margin) < 0:
            raise ConfigError(f"sampling.margin must be >= 0 m, got {margin}")
        self.bank, self.counts = bank, {str(k): int(v) for k, v in counts.items()}
        self.margin, self.p, self.min_depth = float(margin), float(p), float(min_depth)
        self._by_class = {c: torch.nonzero(bank.label == bank.classes.index(c)).flatten() for c in self.counts}

    def draw(self, sample: Sample, generator: torch.Generator) -> Tensor:
        """Bank indices of the candidates for ``sample`` (before relocation and collision tests)."""
        picks = []
        for c, want in self.counts.items():
            pool = self._by_class[c]
            n = want - int((sample.boxes.label == self.bank.classes.index(c)).sum())
            if n > 0 and len(pool):
                picks.append(pool[torch.randint(len(pool), (n,), generator=generator)])
        return torch.cat(picks) if picks else torch.zeros(0, dtype=torch.long)

    def __call__(self, sample: Sample, generator: torch.Generator) -> Sample:
        if sample.num_layers != self.bank.num_layers:
            raise DataError(f"{sample.info.frame_id}: a {sample.num_layers}-layer scan, the sampling bank's objects are of a "
                            f"{self.bank.num_layers}-layer sensor")
        if float(torch.rand((), generator=generator)) >= self.p or sample.points.shape[0] == 0:
            return sample
        pick = self.draw(sample, generator)
        if not len(pick):
            return sample
        bank = self.bank
        # Turn each candidate about z to an azimuth drawn over the sample's own points' azimuths.
        az = torch.atan2(sample.points[:, 1], sample.points[:, 0])
        lo, hi = float(az.min()), float(az.max())
        target = lo + (hi - lo) * torch.rand(len(pick), generator=generator)
        centre = bank.center[pick]
        turn = target - torch.atan2(centre[:, 1], centre[:, 0])
        R = rotation_z(turn)  # [K, 3, 3]
        centre = (R @ centre[:, :, None])[..., 0]
        yaw = torch.remainder(bank.yaw[pick] + turn + math.pi, 2 * math.pi) - math.pi
        size = bank.size[pick]
        side = torch.linalg.norm(size[:, :2], dim=1) + self.margin
        # Kept: centre in the image, no overlap with the sample's boxes nor with an earlier candidate.
        cuv, cdepth = project(centre, sample.lidar_to_image)
        ok = in_image(cuv, cdepth, sample.image_hw, self.min_depth)
        b = sample.boxes
        if len(b):
            ok &= ~_bev_overlap(centre, side, b.center, b.diagonal + self.margin).any(dim=1)
        earlier = torch.tril(_bev_overlap(centre, side, centre, side), diagonal=-1)
        ok &= ~earlier.any(dim=1)
        if not bool(ok.any()):
            return sample
        keep = torch.nonzero(ok).flatten()
        pick, R, centre, yaw, size = pick[keep], R[keep], centre[keep], yaw[keep], size[keep]
        # Their points, turned with them (vectorised over objects: one index per point).
        n = bank.offsets[pick + 1] - bank.offsets[pick]
        owner = torch.repeat_interleave(torch.arange(len(pick)), n)
        start = torch.repeat_interleave(bank.offsets[pick], n)
        within = torch.arange(int(n.sum())) - torch.repeat_interleave(torch.cumsum(n, 0) - n, n)
        src = start + within
        pts = bank.points[src].clone()
        pts[:, :3] = (R[owner] @ pts[:, :3, None])[..., 0]
        layer = bank.layer[src]
        seen = in_image(*project(pts, sample.lidar_to_image), sample.image_hw, self.min_depth)
        pts, layer = pts[seen], layer[seen]
        # The scene's points inside a pasted box go (counted); the objects' points and boxes come in.
        out = sample.keep_points(~points_in_boxes(sample.points, centre, size, yaw).any(dim=0), REASON)
        new = Boxes.create(centre, size, yaw, bank.label[pick], names=tuple(bank.names[i] for i in pick.tolist()))
        boxes = new if not len(b) else Boxes.create(
            torch.cat([b.center, new.center]), torch.cat([b.size, new.size]), torch.cat([b.yaw, new.yaw]),
            torch.cat([b.label, new.label]), box2d=torch.cat([b.box2d, new.box2d]), names=(*b.names, *new.names),
            truncated=torch.cat([b.truncated, new.truncated]), occluded=torch.cat([b.occluded, new.occluded]),
            score=torch.cat([b.score, new.score]),
        )
        return out.replace(points=torch.cat([out.points, pts.to(out.points.dtype)]), layer=torch.cat([out.layer, layer]),
                           boxes=boxes)

    def __repr__(self) -> str:
        return f"GTSampling({len(self.bank)} objects {self.bank.counts()}, counts={self.counts}, margin={self.margin}, p={self.p})"
