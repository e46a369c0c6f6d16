"""The LightningDataModule: readers + stages + voxels + targets -> DataLoaders of ``Batch``."""

from __future__ import annotations

from typing import Callable, Sequence

import lightning as L
from torch.utils.data import DataLoader

from ragno.data.collate import collate
from ragno.data.errors import DataError
from ragno.data.pipeline import PipelineDataset, Reader, Stage
from ragno.structures import Boxes, Sample, Targets, Voxels

ReaderFactory = Callable[[], Reader]


class RagnoDataModule(L.LightningDataModule):
    """Train / val / test loaders of ``Batch``.

    Readers are given as factories (Hydra ``_partial_: true``) so that composing a config never
    touches the disk; they are built in ``setup``.

    Args:
        train_reader, val_reader, test_reader: reader factories (any may be ``None``).
        train_stages: per-sample stages for training (field of view, trimming, augmentation).
        eval_stages: per-sample stages for validation and test (field of view, test-time trimming).
        voxelize: ``Sample -> Voxels``. targets: ``Boxes -> Targets``.
        batch_size, val_batch_size, num_workers, pin_memory, persistent_workers: DataLoader options.
        seed: base seed of the per-sample generators.
    """

    def __init__(
        self,
        train_reader: ReaderFactory | None,
        val_reader: ReaderFactory | None,
        train_stages: Sequence[Stage],
        eval_stages: Sequence[Stage],
        voxelize: Callable[[Sample], Voxels],
        targets: Callable[[Boxes], Targets] | None,
        test_reader: ReaderFactory | None = None,
        batch_size: int = 4,
        val_batch_size: int = 1,
        num_workers: int = 0,
        pin_memory: bool = False,
        persistent_workers: bool = False,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if batch_size < 1 or val_batch_size < 1:
            raise DataError(f"data.loader.batch_size and val_batch_size must be >= 1, got {batch_size}, {val_batch_size}")
        if num_workers < 0:
            raise DataError(f"data.loader.num_workers must be >= 0, got {num_workers}")
        self._factories = {"train": train_reader, "val": val_reader, "test": test_reader}
        self.train_stages = list(train_stages)
        self.eval_stages = list(eval_stages)
        self.voxelize = voxelize
        self.targets = targets
        self.batch_size = batch_size
        self.val_batch_size = val_batch_size
        self.num_workers = num_workers
        self.pin_memory = pin_memory
        self.persistent_workers = persistent_workers and num_workers > 0
        self.seed = seed
        self.datasets: dict[str, PipelineDataset] = {}

    def dataset(self, split: str) -> PipelineDataset:
        """The processed dataset of ``split`` ("train", "val" or "test"), built on first use."""
        if split not in self.datasets:
            factory = self._factories.get(split)
            if factory is None:
                raise DataError(f"data.{split} is not configured for this dataset")
            train = split == "train"
            self.datasets[split] = PipelineDataset(
                factory(),
                self.train_stages if train else self.eval_stages,
                self.voxelize,
                self.targets,
                seed=self.seed,
                train=train,
            )
        return self.datasets[split]

    def setup(self, stage: str | None = None) -> None:
        wanted = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("test",)}
        for split in wanted.get(stage or "fit", ("train", "val")):
            if self._factories.get(split) is not None:
                self.dataset(split)

    def _loader(self, split: str, batch_size: int, shuffle: bool) -> DataLoader:
        return DataLoader(
            self.dataset(split),
            batch_size=batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers,
            collate_fn=collate,
            drop_last=False,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", self.batch_size, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", self.val_batch_size, shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", self.val_batch_size, shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self.test_dataloader()
