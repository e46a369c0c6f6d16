"""A reader plus the per-sample stages, as a torch ``Dataset`` of ``ProcessedSample``.

reader[i] -> stage_1 -> ... -> stage_n -> voxelize -> targets

Each stage is a callable ``(Sample, torch.Generator) -> Sample``. The generator of a sample is
seeded from (seed, index) for evaluation, so every model sees the same points; for training from
(seed, epoch, index): training loaders ask for ``dataset[(epoch, index)]`` (``ragno.data.sampler``),
so augmentation varies by epoch, and a run is the same whatever the number of workers and when
resumed from a checkpoint. A plain index on a training dataset is epoch 0.
"""

from __future__ import annotations

from typing import Callable, Protocol, Sequence, Tuple, Union

import torch
from torch.utils.data import Dataset

from ragno.structures import Boxes, ProcessedSample, Sample, Targets, Voxels

Stage = Callable[[Sample, torch.Generator], Sample]


class Reader(Protocol):
    """What a dataset reader provides (KittiReader, NuScenesReader, ...)."""

    frame_ids: list[str]

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Sample: ...


def sample_generator(seed: int, index: int, epoch: int | None = None) -> torch.Generator:
    """The random generator of sample ``index``: from (seed, index) for evaluation (``epoch=None``),
    from (seed, epoch, index) for training (see module docstring)."""
    g = torch.Generator()
    if epoch is None:
        g.manual_seed((seed * 1_000_003 + index * 7919 + seed) % (2**63 - 1))
    else:
        g.manual_seed(((seed * 1_000_003 + epoch) * 1_000_000_007 + index * 7919 + 1) % (2**63 - 1))
    return g


Key = Union[int, Tuple[int, int]]


def split_key(key: Key, train: bool) -> tuple[int, int | None]:
    """(index, epoch) of a dataset key: an index, or an (epoch, index) pair (training loaders)."""
    if isinstance(key, tuple):
        epoch, index = key
        return int(index), (int(epoch) if train else None)
    return int(key), (0 if train else None)


class PipelineDataset(Dataset):
    """Processed samples of ``reader``.

    Args:
        reader: indexable reader of ``Sample``.
        stages: applied in order (field-of-view filter, trimming, augmentation, ...).
        voxelize: ``Sample -> Voxels``.
        targets: ``Boxes -> Targets``; ``None`` or unlabelled samples give ``targets=None``.
        seed: base seed.
        train: training randomness, new every epoch (see module docstring).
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

    def sample(self, key: Key) -> Sample:
        """The sample ``key`` (an index, or (epoch, index)) after every stage, before voxelisation."""
        index, epoch = split_key(key, self.train)
        g = sample_generator(self.seed, index, epoch)
        s = self.reader[index]
        for stage in self.stages:
            s = stage(s, g)
        return s

    def __getitem__(self, key: Key) -> ProcessedSample:
        s = self.sample(key)
        t = self.targets(s.boxes) if (self.targets is not None and s.has_labels) else None
        return ProcessedSample(sample=s, voxels=self.voxelize(s), targets=t)
