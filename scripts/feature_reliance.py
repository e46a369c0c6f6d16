"""Which per-voxel features a fused (Cam3D) model relies on, at all and at few layers (a probe of
docs/results/discussion.md).

    python scripts/feature_reliance.py CKPT [CKPT ...] --data data=synthetic data.root=... [--layers 64 8]

For each checkpoint of a concat-fusion model: BEV AP (IoU 0.5) on the val split as ``ragno eval``
computes it, intact, with the image features and with the LiDAR (NDT encoder) features replaced by
their mean over the batch's voxels (the branch keeps its input scale but loses what tells voxels
apart). The larger the drop, the more the network relies on that input.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from hydra import compose, initialize_config_module

from ragno.compose.inference import load_model
from ragno.tasks.evaluate import evaluate_model, labelled_reader


def ablate(which: str):
    """A forward pre-hook of the fusion module replacing its image (0) or LiDAR (1) input by the mean voxel."""
    index = {"image": 0, "lidar": 1}[which]

    def hook(module, args):
        args = list(args)
        x = args[index]
        args[index] = x.mean(dim=0, keepdim=True).expand_as(x).contiguous()
        return tuple(args)

    return hook


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpts", nargs="+", type=Path)
    ap.add_argument("--data", nargs="+", default=["data=synthetic"], help="ragno eval overrides naming the data")
    ap.add_argument("--layers", nargs="+", type=int, default=[64, 8])
    args = ap.parse_args()
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("eval", overrides=[*args.data, "split=val"])
    reader = labelled_reader(cfg)
    torch.set_grad_enabled(False)
    print("| checkpoint | layers | intact mAP | image features -> mean | LiDAR features -> mean |")
    print("|---|---|---|---|---|")
    for path in args.ckpts:
        model = load_model(path, "cpu")
        fusion = model.module.model.fusion
        if not (getattr(fusion, "uses_image", False) and getattr(fusion, "uses_lidar", False)):
            raise SystemExit(f"{path}: fusion {type(fusion).__name__} does not take both image and LiDAR features")
        for n in args.layers:
            cells = []
            for which in (None, "image", "lidar"):
                handle = fusion.register_forward_pre_hook(ablate(which)) if which else None
                row, _ = evaluate_model(model, model.name, cfg, reader, n, per_camera=False)
                if handle is not None:
                    handle.remove()
                cells.append(f"{100 * row.mAP:.1f}")
            print(f"| {path} | {n} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
