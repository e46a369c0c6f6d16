"""The training sampler: an order that depends on (seed, epoch) only, and a place to resume from.

``EpochSampler`` yields ``(epoch, index)`` pairs. ``PipelineDataset`` seeds each training sample's
generator from (seed, epoch, index), so what a batch holds is fixed by the run's seed, the epoch and
the batch's position: not by the global RNG, the DataLoader's worker seeds or the number of workers.
That is what makes resume exact (``RagnoDataModule.state_dict``): the checkpoint stores the epoch and
the batches already trained in it, and the resumed loader starts at the next one.

It is a ``DistributedSampler`` (so Lightning keeps it under DDP instead of wrapping it): with N
ranks each rank takes every N-th index of the epoch's permutation (padded to a multiple of N by
repeating its start, as DistributedSampler does), so the ranks' shares are disjoint and the same
after a resume.
"""

from __future__ import annotations

from typing import Iterator, Sized

import torch
from torch.utils.data import DistributedSampler


class EpochSampler(DistributedSampler):
    """``(epoch, index)`` pairs of one rank's share of a (seed, epoch) permutation.

    Args:
        dataset: anything with a length.
        seed: the permutation's seed (the run's ``seed``).
        shuffle: False: indices in order.
        num_replicas, rank: the DDP world size and this process's rank (1 and 0 without DDP).
    """

    def __init__(self, dataset: Sized, seed: int = 0, shuffle: bool = True, num_replicas: int = 1, rank: int = 0) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self._skip = 0

    def skip_next(self, samples: int) -> None:
        """The next iteration (only) leaves out the first ``samples`` of this rank's share."""
        if samples < 0:
            raise ValueError(f"EpochSampler.skip_next: samples must be >= 0, got {samples}")
        self._skip = int(samples)

    def indices(self, epoch: int) -> list[int]:
        """This rank's share of epoch ``epoch``'s order, before any skip."""
        n = len(self.dataset)  # type: ignore[arg-type]
        if self.shuffle:
            g = torch.Generator()
            g.manual_seed(self.seed + epoch)
            order = torch.randperm(n, generator=g).tolist()
        else:
            order = list(range(n))
        if n and len(order) < self.total_size:
            order += (order * (self.total_size // n + 1))[: self.total_size - len(order)]
        return order[self.rank : self.total_size : self.num_replicas]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch, skip = self.epoch, self._skip
        self._skip = 0
        return iter([(epoch, i) for i in self.indices(epoch)[skip:]])

    def __len__(self) -> int:
        return self.num_samples
