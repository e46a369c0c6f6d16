"""VoxelMLP's fused Linear -> BatchNorm -> ReLU against the three modules run one after the other."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from ragno.models.mlp import VoxelMLP, linear_bn_relu


def reference(mlp: VoxelMLP, x: torch.Tensor) -> torch.Tensor:
    """The unfused path: nn.Sequential's own forward (Linear, VoxelBatchNorm, ReLU modules in turn)."""
    return nn.Sequential.forward(mlp, x)


def inputs(n: int, c: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    # Columns of very different scales and offsets, as decorated points are: metres up to 50 m beside
    # centimetre offsets, and one column almost a copy of another (x and x - centre).
    x = torch.randn(n, c, generator=g) * torch.logspace(-2, 1, c)[None] + torch.linspace(-20, 40, c)[None]
    x[:, 1] = x[:, 0] + 0.01 * torch.randn(n, generator=g)
    return x


@pytest.mark.parametrize("layers", [1, 2])
def test_training_forward_backward_and_running_stats_match_the_unfused_modules(layers):
    """Against the unfused modules in float64: on these inputs (means far larger than the spreads)
    PyTorch's own float32 BatchNorm1d backward on one thread is off by 3 % of the largest gradient,
    the fused layer by 1e-6 of it, so float32 modules are no reference here."""
    torch.manual_seed(0)
    fused = VoxelMLP(10, 32, layers).train()
    for m in fused.modules():  # non-trivial affine parameters
        if isinstance(m, nn.BatchNorm1d):
            m.weight.data.uniform_(0.5, 2.0)
            m.bias.data.uniform_(-1.0, 1.0)
    ref = copy.deepcopy(fused).double()
    x = inputs(3000, 10).requires_grad_()
    x_ref = x.detach().double().requires_grad_()
    grad_out = torch.randn(3000, 32)
    for _ in range(3):  # three steps: the running statistics are tracked the same way each time
        y, y_ref = fused(x), reference(ref, x_ref)
        assert torch.allclose(y.double(), y_ref, rtol=1e-4, atol=1e-5 * y_ref.abs().max().item())
        (y * grad_out).sum().backward()
        (y_ref * grad_out.double()).sum().backward()
    assert torch.allclose(x.grad.double(), x_ref.grad, rtol=1e-4, atol=1e-5 * x_ref.grad.abs().max().item())
    for (name, p), (_, p_ref) in zip(fused.named_parameters(), ref.named_parameters()):
        assert torch.allclose(p.grad.double(), p_ref.grad, rtol=1e-4, atol=1e-5 * p_ref.grad.abs().max().item()), name
    for (name, b), (_, b_ref) in zip(fused.named_buffers(), ref.named_buffers()):
        if b.dtype.is_floating_point:
            assert torch.allclose(b.double(), b_ref, rtol=1e-5, atol=1e-6 * b_ref.abs().max().item()), name
        else:
            assert torch.equal(b, b_ref), name  # num_batches_tracked


def test_eval_mode_and_one_row_in_training_use_the_running_statistics():
    torch.manual_seed(1)
    fused = VoxelMLP(6, 8, 2)
    fused.train()
    fused(inputs(500, 6))  # some running statistics
    ref = copy.deepcopy(fused)
    x = inputs(40, 6, seed=2)
    fused.eval(), ref.eval()
    assert torch.allclose(fused(x), reference(ref, x), rtol=1e-5, atol=1e-5)
    fused.train(), ref.train()
    one = x[:1]
    before = [b.clone() for b in fused.buffers()]
    assert torch.allclose(fused(one), reference(ref, one), rtol=1e-5, atol=1e-5)
    assert all(torch.equal(a, b) for a, b in zip(before, fused.buffers()))  # not updated by one row
    empty = fused(x[:0])
    assert empty.shape == (0, 8)


def test_bf16_autocast_keeps_the_statistics_in_float32():
    torch.manual_seed(2)
    fused = VoxelMLP(10, 16, 1).train()
    ref, ref32 = copy.deepcopy(fused), copy.deepcopy(fused)
    x = inputs(2000, 10)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y, y_ref = fused(x), reference(ref, x)
    y32 = reference(ref32, x)  # float32 throughout
    assert y.dtype == torch.bfloat16
    # bf16 rounds the matmul either way (8 bits of mantissa on inputs 40 m from 0): the fused layer is
    # no further from the float32 result than the unfused modules under the same autocast.
    err, err_ref = (y.float() - y32).abs().max(), (y_ref.float() - y32).abs().max()
    assert err <= 2 * err_ref + 1e-3, (err, err_ref)
    # Its statistics come from float32 inputs: as close to float32's as float rounding allows.
    assert torch.allclose(fused[1].running_var, ref32[1].running_var, rtol=1e-4)
    assert torch.allclose(fused[1].running_mean, ref32[1].running_mean, rtol=1e-4, atol=1e-5)


def test_a_linear_with_bias_or_a_norm_without_running_statistics_takes_the_plain_path():
    torch.manual_seed(3)
    lin, bn = nn.Linear(4, 5, bias=True), nn.BatchNorm1d(5, track_running_stats=False)
    x = torch.randn(64, 4)
    assert torch.allclose(linear_bn_relu(x, lin, bn), torch.relu(bn(lin(x))))
