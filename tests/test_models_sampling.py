"""Bilinear sampling of image features at main pixels (pixel (i, j) covers [i, i+1) x [j, j+1))."""

from __future__ import annotations

import torch

from ragno.models.sampling import rank_in_sample, sample_image_features


def _maps() -> torch.Tensor:
    # [B=2, C=2, H=4, W=5]; channel 0 of sample b holds 100 b + 10 row + col, channel 1 its negative
    rows = torch.arange(4.0)[:, None] * 10
    cols = torch.arange(5.0)[None, :]
    m = torch.stack([torch.stack([100 * b + rows + cols, -(100 * b + rows + cols)]) for b in range(2)])
    return m


def test_exact_values_at_pixel_centres() -> None:
    fmap = _maps()
    rows, cols = torch.meshgrid(torch.arange(4), torch.arange(5), indexing="ij")
    u = cols.flatten().float() + 0.5
    v = rows.flatten().float() + 0.5
    pixels = torch.stack([torch.cat([u, u]), torch.cat([v, v])], dim=1)
    b = torch.cat([torch.zeros(20, dtype=torch.long), torch.ones(20, dtype=torch.long)])
    out = sample_image_features(fmap, pixels, b)
    expected = torch.cat([fmap[0].flatten(1).T, fmap[1].flatten(1).T])
    assert out.shape == (40, 2)
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-5)


def test_bilinear_between_centres_and_border_clamp() -> None:
    fmap = _maps()
    pixels = torch.tensor(
        [
            [1.0, 0.5],  # halfway between columns 0 and 1 of row 0 -> 0.5
            [2.5, 1.0],  # halfway between rows 0 and 1 of column 2 -> 7
            [1.25, 1.75],  # row 1.25 (10 * 1.25) + col 0.75 -> 13.25
            [0.1, 0.2],  # before the first centre: clamped to pixel (0, 0)
            [4.99, 3.99],  # after the last centre: clamped to pixel (3, 4)
        ]
    )
    b = torch.tensor([1, 1, 0, 0, 0])
    out = sample_image_features(fmap, pixels, b)[:, 0]
    torch.testing.assert_close(out, torch.tensor([100.5, 107.0, 13.25, 0.0, 34.0]), rtol=0, atol=1e-4)


def test_unsorted_batch_index_and_uneven_counts() -> None:
    fmap = torch.rand(3, 4, 6, 7)
    pixels = torch.tensor([[0.5, 0.5], [6.5, 5.5], [3.5, 2.5], [1.5, 4.5], [2.5, 0.5]])
    b = torch.tensor([2, 0, 2, 2, 1])
    out = sample_image_features(fmap, pixels, b)
    expected = torch.stack([fmap[bi, :, int(p[1]), int(p[0])] for bi, p in zip(b.tolist(), pixels)])
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-6)
    rank, vmax = rank_in_sample(b, 3)
    assert rank.tolist() == [0, 0, 1, 2, 0] and vmax == 3


def test_empty_and_gradient() -> None:
    fmap = torch.rand(2, 3, 4, 4, requires_grad=True)
    assert sample_image_features(fmap, torch.zeros(0, 2), torch.zeros(0, dtype=torch.long)).shape == (0, 3)
    out = sample_image_features(fmap, torch.tensor([[1.5, 2.5]]), torch.tensor([1]))
    out.sum().backward()
    assert fmap.grad[1, :, 2, 1].tolist() == [1.0, 1.0, 1.0]
    assert fmap.grad.sum().item() == 3.0
