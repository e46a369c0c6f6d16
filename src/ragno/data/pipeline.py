"""A reader plus the per-sample stages, as a torch ``Dataset`` of ``ProcessedSample``.

reader[i] -> stage_1 -> ... -> stage_n -> voxelize -> targets

Each stage is a callable ``(Sample, torch.Generator) -> Sample``. The generator of a sample is
seeded from (seed, index) for evaluation, so every model sees the same points; for training it
also mixes in the DataLoader worker's seed (new each epoch), so augmentation varies by epoch while
``seed_everything`` keeps whole runs repeatable.
"""

from __future__ import annotations

from typing import Callable, Protocol, Sequence

import torch
from torch.utils.data import Dataset, get_worker_info

from ragno.structures import Boxes, ProcessedSample, Sample, Targets, Voxels

Stage = Callable[[Sample, torch.Generator], Sample]


class Reader(Protocol):
    """What a dataset reader provides (KittiReader, NuScenesReader, ...)."""

    frame_ids: list[str]

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Sample: ...


def sample_generator(seed: int, index: int, train: bool) -> torch.Generator:
    """The random generator for one sample (see module docstring)."""
    g = torch.Generator()
    base = seed
    if train:
        info = get_worker_info()
        base = info.seed if info is not None else int(torch.randint(0, 2**62, (1,)).item())
    g.manual_seed((base * 1_000_003 + index * 7919 + seed) % (2**63 - 1))
    return g


class PipelineDataset(Dataset):
    """Processed samples of ``reader``.

    Args:
        reader: indexable reader of ``Sample``.
        stages: applied in order (field-of-view filter, trimming, augmentation, ...).
        voxelize: ``Sample -> Voxels``.
        targets: ``Boxes -> Targets``; ``None`` or unlabelled samples give ``targets=None``.
        seed: base seed.
        train: draw fresh randomness every epoch (see module docstring).
    """

    def __init__(
        self,
        reader: Reader,
        stages: Sequence[Stage],
        voxelize: Callable[[Sample], Voxels],
        targets: Callable[[Boxes], Targets] | None,
        seed: int = 0,
        train: bool = False,
    ) -> None:
        self.reader = reader
        self.stages = list(stages)
        self.voxelize = voxelize
        self.targets = targets
        self.seed = seed
        self.train = train

    def __len__(self) -> int:
        return len(self.reader)

    def sample(self, index: int) -> Sample:
        """The sample after every stage, before voxelisation."""
        g = sample_generator(self.seed, index, self.train)
        s = self.reader[index]
        for stage in self.stages:
            s = stage(s, g)
        return s

    def __getitem__(self, index: int) -> ProcessedSample:
        s = self.sample(index)
        t = self.targets(s.boxes) if (self.targets is not None and s.has_labels) else None
        return ProcessedSample(sample=s, voxels=self.voxelize(s), targets=t)
