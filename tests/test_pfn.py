"""PointPillars' pillar feature net (``encoder=pfn``): decoration by hand, shapes and gradients,
padding that never matters, the pillar cap (deterministic and counted), and its configs."""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_module

from ragno.data.grid import BEVGrid
from ragno.data.voxelize import voxelize
from ragno.errors import ConfigError
from ragno.models.pfn import NUM_PFN_INPUTS, PFNEncoder, pfn_inputs, pillar_keep, pillar_max
from ragno.structures import Batch, Boxes

GRID = BEVGrid(x_range=(0.0, 4.0), y_range=(-2.0, 2.0), cell=0.5, out_stride=2)  # 8 x 8 pillars


def _batch(points: torch.Tensor, sample: torch.Tensor | None = None, max_group: int = 4) -> Batch:
    """A batch of the pillars of ``points`` (Tensor[P, 4]); ``sample`` splits them into samples."""
    sample = torch.zeros(points.shape[0], dtype=torch.long) if sample is None else sample
    n = int(sample.max()) + 1
    vox = [voxelize(points[sample == i], torch.eye(3, 4), GRID, max_group=max_group) for i in range(n)]
    coords = torch.cat([torch.cat([torch.full((len(v), 1), i), v.coords], 1) for i, v in enumerate(vox)])
    return Batch(
        images=torch.zeros(n, 3, 4, 4), image_sizes=torch.tensor([[4, 4]] * n), lidar_to_image=torch.eye(3, 4).repeat(n, 1, 1),
        voxel_features=torch.cat([v.features for v in vox]), voxel_num_points=torch.cat([v.num_points for v in vox]),
        voxel_coords=coords, main_pixels=torch.cat([v.main_pixel for v in vox]), boxes=[Boxes.empty()] * n,
        dontcare=[torch.zeros(0, 4)] * n, infos=[], grouped_points=torch.cat([v.grouped for v in vox]),
        grouped_mask=torch.cat([v.grouped_mask for v in vox]),
    )


def test_decoration_by_hand() -> None:
    # Pillar (ix, iy) = (2, 5): x in [1, 1.5), y in [0.5, 1): centre (1.25, 0.75, z_offset -1).
    pts = torch.tensor([[1.1, 0.6, -1.5, 0.2], [1.4, 0.9, -0.5, 0.8]])
    mask = torch.tensor([[True, True, False]])
    grouped = torch.zeros(1, 3, 4)
    grouped[0, :2] = pts
    grouped[0, 2] = 99.0  # padding holds anything: it must not enter the mean
    x = pfn_inputs(grouped, mask, torch.tensor([[0, 2, 5]]), GRID, z_offset=-1.0)
    assert x.shape == (1, 3, NUM_PFN_INPUTS)
    # mean of the two real points: (1.25, 0.75, -1.0)
    expected = torch.tensor([
        [1.1, 0.6, -1.5, 0.2, -0.15, -0.15, -0.5, -0.15, -0.15, -0.5],
        [1.4, 0.9, -0.5, 0.8, 0.15, 0.15, 0.5, 0.15, 0.15, 0.5],
    ])
    torch.testing.assert_close(x[0, :2], expected, atol=1e-6, rtol=0)
    # Another mean: only the first point is real -> its mean offsets are 0, its centre offsets stay.
    x1 = pfn_inputs(grouped, torch.tensor([[True, False, False]]), torch.tensor([[0, 2, 5]]), GRID, z_offset=0.0)
    torch.testing.assert_close(x1[0, 0, 4:7], torch.zeros(3))
    torch.testing.assert_close(x1[0, 0, 7:10], torch.tensor([-0.15, -0.15, -1.5]), atol=1e-6, rtol=0)


def test_selected_points_are_the_rows_of_the_padded_decoration() -> None:
    torch.manual_seed(4)
    pts = torch.rand(300, 4) * torch.tensor([4.0, 4.0, 2.0, 1.0]) - torch.tensor([0.0, 2.0, 2.0, 0.0])
    batch = _batch(pts, torch.arange(300) % 3)
    full = pfn_inputs(batch.grouped_points, batch.grouped_mask, batch.voxel_coords, GRID, z_offset=-0.5)
    select = batch.grouped_mask.clone()
    select[::3] = False  # a subset of the real points: pillars the cap drops
    flat = select.flatten().nonzero()[:, 0]
    rows = pfn_inputs(batch.grouped_points, batch.grouped_mask, batch.voxel_coords, GRID, z_offset=-0.5, select=flat)
    assert rows.shape == (int(select.sum()), NUM_PFN_INPUTS)
    torch.testing.assert_close(rows, full[select], atol=0, rtol=0)


def test_pillar_max_matches_scatter_reduce_values_and_gradients_ties_included() -> None:
    torch.manual_seed(5)
    pillar = torch.sort(torch.randint(0, 40, (400,))).values
    feats = torch.rand(400, 6).round(decimals=1)  # coarse values: many ties at the max, some zeros
    feats[::7] = 0.0
    grad = torch.randn(50, 6)
    a = feats.clone().requires_grad_()
    out = pillar_max(a, pillar, 50)
    (out * grad).sum().backward()
    b = feats.clone().requires_grad_()
    ref = b.new_zeros(50, 6).scatter_reduce(0, pillar[:, None].expand(-1, 6), b, reduce="amax", include_self=True)
    (ref * grad).sum().backward()
    torch.testing.assert_close(out, ref, atol=0, rtol=0)
    positive = ref.index_select(0, pillar) > 0  # where the max is 0, scatter_reduce also gives the zero "self" a share
    assert int(positive.sum()) > 300
    torch.testing.assert_close(a.grad[positive], b.grad[positive])
    assert bool((out[41:] == 0).all())  # pillars with no point


def test_shapes_gradients_and_padding_never_matters() -> None:
    torch.manual_seed(0)
    pts = torch.rand(200, 4) * torch.tensor([4.0, 4.0, 2.0, 1.0]) - torch.tensor([0.0, 2.0, 2.0, 0.0])
    batch = _batch(pts, torch.arange(200) % 2)
    enc = PFNEncoder(GRID, width=16)
    out = enc(batch)
    assert out.shape == (batch.voxel_coords.shape[0], 16) and enc.out_channels == 16
    assert bool((out >= 0).all())
    out.sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()) and float(p.grad.abs().sum()) > 0, name
    # Garbage in the padded slots changes nothing (neither the batch statistics nor the max).
    garbage = batch.grouped_points.clone()
    garbage[~batch.grouped_mask] = 1e3
    other = Batch(**{**batch.__dict__, "grouped_points": garbage})
    torch.testing.assert_close(enc(other), enc(batch))
    # The max over a pillar's points: each output is one of its points' feature rows' maxima.
    enc.eval()
    v = 0
    kept = batch.grouped_mask[v]
    x = pfn_inputs(batch.grouped_points, batch.grouped_mask, batch.voxel_coords, GRID)[v][kept]
    torch.testing.assert_close(enc(batch)[v], enc.net(x).amax(dim=0))


def test_cap_keeps_the_fullest_pillars_ties_to_the_lower_index() -> None:
    counts = torch.tensor([3, 1, 3, 2, 5, 3, 7, 1])
    sample = torch.tensor([0, 0, 0, 0, 0, 0, 1, 1])
    keep = pillar_keep(counts, sample, 3)
    # sample 0: 5 (idx 4), then the 3s at idx 0, 2 (idx 5 loses the tie); sample 1 is under the cap.
    assert keep.tolist() == [True, False, True, False, True, False, True, True]
    assert pillar_keep(counts, sample, None).all() and pillar_keep(counts, sample, 6).all()
    # Samples need not be contiguous: the rule holds within each sample.
    mixed = pillar_keep(torch.tensor([4, 9, 4, 9, 1]), torch.tensor([0, 1, 0, 1, 0]), 1)
    assert mixed.tolist() == [True, True, False, False, False]


def test_cap_in_the_encoder_is_counted_and_zeroes_dropped_pillars() -> None:
    torch.manual_seed(1)
    pts = torch.rand(300, 4) * torch.tensor([4.0, 4.0, 2.0, 1.0]) - torch.tensor([0.0, 2.0, 2.0, 0.0])
    batch = _batch(pts, max_group=8)
    v = batch.voxel_coords.shape[0]
    enc = PFNEncoder(GRID, width=8, max_pillars=[10, 20])
    enc.train()
    out = enc(batch)
    keep = pillar_keep(batch.voxel_num_points, batch.voxel_coords[:, 0], 10)
    assert enc.num_dropped == v - 10 == int((~keep).sum())
    assert bool((out[~keep] == 0).all()) and bool((out[keep].abs().sum(dim=1) > 0).all())
    out2 = enc(batch)
    torch.testing.assert_close(out, out2)  # same pillars again
    assert enc.total_dropped == 2 * (v - 10)
    enc.eval()
    enc(batch)
    assert enc.num_dropped == v - 20  # the test cap
    with pytest.raises(ConfigError, match="max_pillars"):
        PFNEncoder(GRID, max_pillars=[0, 5])


def test_without_grouped_points_is_a_clear_error() -> None:
    batch = _batch(torch.tensor([[1.0, 0.0, -1.0, 0.5]]))
    batch.grouped_points = batch.grouped_mask = None
    with pytest.raises(ConfigError, match="voxel.max_group"):
        PFNEncoder(GRID)(batch)


def test_pfn_in_r_agno_rpn_and_its_config() -> None:
    from ragno.compose.build import build_network

    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("train", overrides=["model=3d_few", "encoder=pfn", "net.width=8"])
        bad = compose("train", overrides=["model=3d_few", "encoder=pfn", "voxel.max_group=null"])
    assert cfg.voxel.max_group == 32 and cfg.encoder.name == "pfn" and cfg.arch.name == "rpn"
    net = build_network(cfg)
    assert isinstance(net.encoder, PFNEncoder) and net.encoder.out_channels == 8
    with pytest.raises(ConfigError, match="encoder=pfn needs each voxel's raw points"):
        build_network(bad)
