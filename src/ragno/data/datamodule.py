"""The LightningDataModule: readers + stages + voxels + targets -> DataLoaders of ``Batch``."""

from __future__ import annotations

from typing import Callable, Sequence

import lightning as L
from torch.utils.data import DataLoader, Sampler

from ragno.data.collate import collate
from ragno.data.pipeline import PipelineDataset, Reader, Stage
from ragno.data.sampler import EpochSampler
from ragno.errors import ConfigError
from ragno.structures import Boxes, Sample, Targets, Voxels

ReaderFactory = Callable[[], Reader]


class RagnoDataModule(L.LightningDataModule):
    """Train / val / test loaders of ``Batch``.

    Readers are given as factories (Hydra ``_partial_: true``) so that composing a config never
    touches the disk; they are built in ``setup``.

    The training loader draws from an ``EpochSampler`` (an order fixed by (seed, epoch), one share
    per DDP rank); ``state_dict`` (saved in every checkpoint by Lightning) holds the epoch and the
    batches of it already trained, so a resumed run's loader starts at the next batch: the resumed
    run sees the batches the uninterrupted one would (``ragno.data.sampler``).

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
            raise ConfigError(f"data.loader.batch_size and val_batch_size must be >= 1, got {batch_size}, {val_batch_size}")
        if num_workers < 0:
            raise ConfigError(f"data.loader.num_workers must be >= 0, got {num_workers}")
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
        self._resume: dict[str, int] | None = None  # {"epoch", "batches"} from a checkpoint

    def dataset(self, split: str) -> PipelineDataset:
        """The processed dataset of ``split`` ("train", "val" or "test"), built on first use."""
        if split not in self.datasets:
            factory = self._factories.get(split)
            if factory is None:
                raise ConfigError(f"data.{split} is not configured for this dataset")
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

    def _loader(self, split: str, batch_size: int, shuffle: bool = False, sampler: Sampler | None = None) -> DataLoader:
        return DataLoader(
            self.dataset(split),
            batch_size=batch_size,
            shuffle=shuffle,
            sampler=sampler,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers,
            collate_fn=collate,
            drop_last=False,
        )

    def train_dataloader(self) -> DataLoader:
        trainer = self.trainer
        ranks, rank = (trainer.world_size, trainer.global_rank) if trainer is not None else (1, 0)
        sampler = EpochSampler(self.dataset("train"), seed=self.seed, shuffle=True, num_replicas=ranks, rank=rank)
        if self._resume is not None:
            sampler.set_epoch(self._resume["epoch"])
            sampler.skip_next(self._resume["batches"] * self.batch_size)
            self._resume = None
        return self._loader("train", self.batch_size, sampler=sampler)

    def state_dict(self) -> dict[str, int]:
        """Where training is: {"epoch", "batches"} (batches of that epoch already trained; an epoch
        whose batches are all done counts as the next one at 0). Empty outside a fit."""
        trainer = self.trainer
        if trainer is None or not trainer.training:
            return {}
        epoch = trainer.current_epoch
        done = trainer.fit_loop.epoch_loop.batch_progress.current.processed
        if done >= trainer.num_training_batches:
            epoch, done = epoch + 1, 0
        return {"epoch": int(epoch), "batches": int(done)}

    def load_state_dict(self, state: dict[str, int]) -> None:
        """The position a checkpoint was saved at; the next ``train_dataloader`` starts there."""
        self._resume = {"epoch": int(state["epoch"]), "batches": int(state["batches"])} if state else None

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", self.val_batch_size, shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", self.val_batch_size, shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self.test_dataloader()
