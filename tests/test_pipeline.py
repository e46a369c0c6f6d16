"""PipelineDataset, collate and the DataModule on hand-made samples."""

from __future__ import annotations

import torch

from ragno.data.collate import collate
from ragno.data.fov import FovFilter
from ragno.data.grid import BEVGrid
from ragno.data.pipeline import PipelineDataset
from ragno.data.targets import TargetBuilder
from ragno.data.voxelize import Voxelizer
from ragno.geometry import in_image, project
from ragno.structures import Batch

from factories import FakeReader, fake_datamodule, make_sample

GRID = BEVGrid(cell=0.25, out_stride=2)


def _dataset(reader, train=False, stages=None):
    return PipelineDataset(
        reader,
        [FovFilter()] if stages is None else stages,
        Voxelizer(x_range=GRID.x_range, y_range=GRID.y_range, cell=GRID.cell, out_stride=GRID.out_stride),
        TargetBuilder(GRID, num_classes=3),
        seed=3,
        train=train,
    )


def test_processed_sample_keeps_only_visible_points_and_counts_the_rest():
    ds = _dataset(FakeReader(2))
    item = ds[0]
    raw = make_sample(seed=0)
    uv, d = project(item.sample.points, item.sample.lidar_to_image)
    assert bool(in_image(uv, d, item.sample.image_hw).all())
    dropped = item.sample.dropped["outside_image"]
    assert dropped > 0 and item.sample.points.shape[0] + dropped == raw.points.shape[0]
    assert int(item.voxels.num_points.sum()) + item.voxels.num_outside == item.sample.points.shape[0]
    assert item.targets is not None and item.targets.heatmap.shape == (3, *GRID.out_shape)
    assert int(item.targets.positive.sum()) == 2


class _RandomDrop:
    """A random stage: keeps each point with probability 1/2."""

    def __call__(self, sample, generator):
        keep = torch.rand(sample.points.shape[0], generator=generator) < 0.5
        return sample.keep_points(keep, "test")


def test_eval_randomness_is_fixed_per_index_and_train_randomness_varies_by_epoch():
    ev = _dataset(FakeReader(2), stages=[_RandomDrop()])
    assert torch.equal(ev[1].sample.points, ev[1].sample.points)
    assert not torch.equal(ev[0].sample.points[:100], ev[1].sample.points[:100])
    assert torch.equal(ev[(5, 1)].sample.points, ev[1].sample.points)  # evaluation ignores the epoch
    tr = _dataset(FakeReader(2), train=True, stages=[_RandomDrop()])
    a = tr[(0, 1)].sample.points
    torch.manual_seed(123)  # the global RNG plays no part
    assert torch.equal(tr[(0, 1)].sample.points, a)
    assert torch.equal(tr[1].sample.points, a)  # a plain index is epoch 0
    assert not torch.equal(tr[(1, 1)].sample.points, a)  # another epoch, other draws
    assert not torch.equal(tr[(0, 1)].sample.points, ev[1].sample.points)


def test_collate_pads_images_concatenates_voxels_and_stacks_targets():
    ds = _dataset(FakeReader(2))
    items = [ds[0], ds[1]]
    batch = collate(items)
    assert isinstance(batch, Batch) and batch.size == 2
    assert batch.images.shape == (2, 3, 375, 1242)
    assert batch.image_sizes.tolist() == [[375, 1242], [370, 1224]]
    assert float(batch.images[1, :, 370:, :].abs().sum()) == 0.0  # padding
    expected = items[1].sample.image.permute(2, 0, 1).float() / 255
    assert torch.allclose(batch.images[1, :, :370, :1224], expected)
    nv = [len(it.voxels) for it in items]
    assert batch.voxel_features.shape == (sum(nv), 15)
    assert batch.voxel_coords[:, 0].tolist() == [0] * nv[0] + [1] * nv[1]
    assert torch.equal(batch.voxel_coords[nv[0]:, 1:], items[1].voxels.coords)
    assert batch.heatmap.shape == (2, 3, *GRID.out_shape)
    assert batch.grouped_points is None


def test_collate_without_labels_has_no_targets():
    ds = _dataset(FakeReader(2, labelled=False))
    batch = collate([ds[0], ds[1]])
    assert batch.heatmap is None and batch.regression is None and batch.positive is None
    assert [len(b) for b in batch.boxes] == [0, 0]


def test_datamodule_loaders_yield_batches_with_workers():
    dm = fake_datamodule(GRID, n=5, batch_size=2, num_workers=2)
    dm.setup("fit")
    sizes = [b.size for b in dm.train_dataloader()]
    assert sorted(sizes) == [1, 2, 2]
    vb = next(iter(dm.val_dataloader()))
    assert vb.size == 1 and vb.infos[0].frame_id == "000000"
    moved = vb.to("cpu")
    assert torch.equal(moved.voxel_features, vb.voxel_features)
