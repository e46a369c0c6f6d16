"""Collate processed samples into a ``Batch`` (variable voxel counts and image sizes)."""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from ragno.structures import Batch, ProcessedSample


def collate(items: Sequence[ProcessedSample]) -> Batch:
    """Stack images (zero-padded to the largest), concatenate voxels, stack targets.

    Voxel coordinates gain the sample index as first column: ``voxel_coords`` (Tensor[V, 3]) is
    (b, ix, iy); the points are concatenated with their sample index (``point_sample``). Targets are
    stacked only when every sample has them (labelled data).
    """
    if not items:
        raise ValueError("collate needs at least one sample")
    hs = [it.sample.image.shape[0] for it in items]
    ws = [it.sample.image.shape[1] for it in items]
    H, W = max(hs), max(ws)
    images = torch.stack(
        [
            F.pad(it.sample.image.permute(2, 0, 1), (0, W - it.sample.image.shape[1], 0, H - it.sample.image.shape[0]))
            for it in items
        ]
    ).float().div_(255.0)

    vox = [it.voxels for it in items]
    b_idx = torch.cat([torch.full((len(v),), i, dtype=torch.long) for i, v in enumerate(vox)])
    coords = torch.cat([b_idx[:, None], torch.cat([v.coords for v in vox])], dim=1)
    grouped = grouped_mask = None
    if all(v.grouped is not None for v in vox):
        grouped = torch.cat([v.grouped for v in vox])
        grouped_mask = torch.cat([v.grouped_mask for v in vox])

    targets = [it.targets for it in items]
    labelled = all(t is not None for t in targets)
    return Batch(
        images=images,
        image_sizes=torch.tensor([hs, ws], dtype=torch.long).T.contiguous(),
        lidar_to_image=torch.stack([it.sample.lidar_to_image.to(torch.float32) for it in items]),
        voxel_features=torch.cat([v.features for v in vox]),
        voxel_num_points=torch.cat([v.num_points for v in vox]),
        voxel_coords=coords,
        main_pixels=torch.cat([v.main_pixel for v in vox]),
        boxes=[it.sample.boxes for it in items],
        dontcare=[it.sample.dontcare for it in items],
        infos=[it.sample.info for it in items],
        grouped_points=grouped,
        grouped_mask=grouped_mask,
        heatmap=torch.stack([t.heatmap for t in targets]) if labelled else None,
        regression=torch.stack([t.regression for t in targets]) if labelled else None,
        positive=torch.stack([t.positive for t in targets]) if labelled else None,
        ignore=_ignore(targets) if labelled else None,
        points=torch.cat([it.sample.points[:, :4] for it in items]).float(),
        point_sample=torch.cat([torch.full((it.sample.points.shape[0],), i, dtype=torch.long) for i, it in enumerate(items)]),
    )


def _ignore(targets) -> torch.Tensor | None:
    """The samples' ignore masks stacked (a sample without one: no cell), None when no sample has one."""
    if all(t.ignore is None for t in targets):
        return None
    return torch.stack([t.ignore if t.ignore is not None else torch.zeros_like(t.positive) for t in targets])
