"""How much of a scan survives when layers are removed, by BEV cell size (a probe of docs/results/discussion.md).

    python scripts/layer_survival.py KITTI_ROOT [KITTI_ROOT ...] [--split val] [--layers 8] [--frames 50]

For each KITTI-format folder (a real one, or the study's simulated cache under
outputs/study/data/synthetic/<hash>): the points the camera sees (ragno's FovFilter) inside the
search space (x 0-50 m, y +-25 m), at all layers and at ``--layers`` evenly spaced ones (ragno eval's
EvenLayers); prints the occupied BEV cells per frame at 0.0625 m (the paper's), 0.125 m (scale=cpu)
and 0.25 m, the fraction still occupied, and how many labelled objects keep at least 3 points
inside their square (side sqrt(w^2 + l^2), the height of the box).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ragno.data.fov import FovFilter
from ragno.data.kitti import KittiReader
from ragno.data.trim import EvenLayers

CELLS = (0.0625, 0.125, 0.25)


def survival(root: str, split: str, layers: int, frames: int) -> None:
    reader = KittiReader(root, split=split)
    n = min(frames, len(reader))
    occupied = {c: [0, 0] for c in CELLS}
    objects, kept = 0, [0, 0]
    for i in range(n):
        full = FovFilter()(reader[i])
        b = full.boxes
        real = b.label >= 0
        centre, size = b.center[real], b.size[real]
        half = torch.sqrt(size[:, 0] ** 2 + size[:, 1] ** 2)[:, None, None] / 2
        objects += int(real.sum())
        for k, s in enumerate((full, EvenLayers(layers)(full))):
            p = s.points
            p = p[(p[:, 0] >= 0) & (p[:, 0] < 50) & (p[:, 1] >= -25) & (p[:, 1] < 25)]
            for c in CELLS:
                ij = torch.floor(p[:, :2] / c).long()
                occupied[c][k] += torch.unique(ij[:, 0] * 1_000_000 + ij[:, 1]).numel()
            inside = ((p[None, :, :2] - centre[:, None, :2]).abs() <= half).all(-1)
            inside &= (p[None, :, 2] - centre[:, None, 2]).abs() <= size[:, None, 2] / 2
            kept[k] += int((inside.sum(1) >= 3).sum())
    print(f"{root} ({split}, {n} frames)")
    for c, (a, b) in occupied.items():
        print(f"  {c:6.4f} m cells: {a / n:7.0f} occupied per frame at all layers, {b / n:6.0f} at {layers}: {100 * b / max(a, 1):.1f} %")
    print(f"  objects with >= 3 points: {kept[0]} of {objects} at all layers, {kept[1]} at {layers} "
          f"({100 * kept[1] / max(kept[0], 1):.0f} %)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("roots", nargs="+", help="KITTI-format folders (holding training/ and ImageSets/)")
    ap.add_argument("--split", default=None, help="ImageSets list (default: val where it exists, else trainval)")
    ap.add_argument("--layers", type=int, default=8, help="layers kept, evenly spaced (default 8)")
    ap.add_argument("--frames", type=int, default=50, help="at most this many frames per folder (default 50)")
    args = ap.parse_args()
    for root in args.roots:
        split = args.split or ("val" if (Path(root) / "ImageSets" / "val.txt").is_file() else "trainval")
        survival(root, split, args.layers, args.frames)


if __name__ == "__main__":
    main()
