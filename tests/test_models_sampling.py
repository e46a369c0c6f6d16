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


def test_sample_upsampled_equals_upsample_then_sample() -> None:
    """Reading the coarse map 4 times per position gives what F.interpolate + bilinear sampling give,
    values and gradients, for sizes divisible by 4 or not, at borders and outside them."""
    import torch.nn.functional as F

    from ragno.models.sampling import sample_upsampled

    torch.manual_seed(0)
    for (H, W), (h, w) in (((16, 20), (4, 5)), ((375, 1242), (94, 311)), ((7, 9), (2, 3))):
        coarse = torch.randn(2, 3, h, w, dtype=torch.float64, requires_grad=True)
        pixels = torch.rand(300, 2, dtype=torch.float64) * torch.tensor([W + 2.0, H + 2.0], dtype=torch.float64) - 1
        pixels[:4] = torch.tensor([[0.0, 0.0], [W, H], [0.5, 0.5], [W - 0.5, H - 0.5]], dtype=torch.float64)
        b = torch.randint(0, 2, (300,))
        full = F.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=False)
        expected = sample_image_features(full, pixels, b)
        got = sample_upsampled(coarse, (H, W), pixels, b)
        # Both read positions in float32: at W = 1242 a position is exact to ~1e-4 px, values to ~1e-4.
        torch.testing.assert_close(got, expected, rtol=0, atol=2e-4 if W > 100 else 1e-6)
        up = torch.randn_like(expected)  # an arbitrary upstream gradient, each sample and channel its own
        g1 = torch.autograd.grad((expected * up).sum(), coarse)[0]
        g2 = torch.autograd.grad((got * up).sum(), coarse)[0]
        torch.testing.assert_close(g2, g1, rtol=0, atol=1e-4)
    assert sample_upsampled(torch.rand(1, 2, 3, 3), (12, 12), torch.zeros(0, 2), torch.zeros(0, dtype=torch.long)).shape == (0, 2)


def test_backbone_sample_is_its_map_sampled() -> None:
    """ResNet18FPN.sample (no full-resolution map) equals sampling its forward output (at input_scale 1);
    at input_scale 0.5 the network sees half-size images and the same pixels scaled."""
    from ragno.models.backbones import ResNet18FPN

    torch.manual_seed(1)
    images = torch.rand(2, 3, 94, 310)
    sizes = torch.tensor([[94, 310], [80, 290]])
    images[1, :, 80:], images[1, :, :, 290:] = 0.0, 0.0  # collate's zero padding
    pixels = torch.rand(500, 2) * torch.tensor([310.0, 94.0])
    b = torch.randint(0, 2, (500,))
    net = ResNet18FPN(8).eval()
    with torch.no_grad():
        torch.testing.assert_close(net.sample(images, sizes, pixels, b), sample_image_features(net(images, sizes), pixels, b),
                                   rtol=0, atol=1e-4)
        half = ResNet18FPN(8, input_scale=0.5).eval()
        half.load_state_dict(net.state_dict())
        assert half.features(images, sizes).shape[-2:] == (12, 39)  # ceil(47 / 4), ceil(155 / 4)
        out = half.sample(images, sizes, pixels, b)
        assert out.shape == (500, 8) and torch.isfinite(out).all()
        # The same as: downscale the (normalised) images, Up4 the map to that size, sample at the scaled pixels.
        import torch.nn.functional as F

        small = F.interpolate(half.normalize(images, sizes), size=(47, 155), mode="bilinear", align_corners=False, antialias=True)
        up = F.interpolate(half.head(half.core(small)), size=(47, 155), mode="bilinear", align_corners=False)
        torch.testing.assert_close(out, sample_image_features(up, pixels * torch.tensor([155 / 310, 47 / 94]), b), rtol=0, atol=1e-4)
