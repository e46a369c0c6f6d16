"""Merge ops of the FPN heads on hand-made maps."""

from __future__ import annotations

import math

import pytest
import torch

from ragno.errors import ConfigError
from ragno.models.merge import MERGE_OPS, Merge, merge_max, merge_softmax


def _scales() -> list[torch.Tensor]:
    # three scales, one sample, one channel, a 1 x 2 map: element 0 differs across scales, element 1 does not
    return [torch.tensor([[[[0.0, 1.0]]]]), torch.tensor([[[[1.0, 1.0]]]]), torch.tensor([[[[2.0, 1.0]]]])]


def test_max_by_hand() -> None:
    out = Merge("max")(_scales())
    assert out.shape == (1, 1, 1, 2)
    assert out.flatten().tolist() == [2.0, 1.0]


def test_softmax_by_hand() -> None:
    e = math.e
    expected0 = (0 * 1 + 1 * e + 2 * e**2) / (1 + e + e**2)  # weights e^v / sum e^v, times v
    out = Merge("softmax")(_scales()).flatten()
    assert out[0].item() == pytest.approx(expected0, abs=1e-6)
    assert out[0].item() == pytest.approx(1.5752103, abs=1e-6)
    assert out[1].item() == pytest.approx(1.0, abs=1e-7)  # equal scales: unchanged


def test_softmax_gradient_reaches_every_scale_max_only_the_winner() -> None:
    for op, grads_nonzero in (("softmax", [True, True, True]), ("max", [False, False, True])):
        maps = [t.clone().requires_grad_(True) for t in _scales()]
        Merge(op)(maps)[..., 0].sum().backward()
        assert [bool(m.grad[..., 0].abs().item() > 0) for m in maps] == grads_nonzero


def test_functions_on_stack_and_registry() -> None:
    stack = torch.randn(3, 2, 4, 5, 6)
    assert torch.equal(merge_max(stack), stack.max(dim=0).values)
    w = stack.exp() / stack.exp().sum(0, keepdim=True)
    torch.testing.assert_close(merge_softmax(stack), (w * stack).sum(0))
    assert set(MERGE_OPS) == {"max", "softmax"}


def test_softmax_keeps_bf16_dtype() -> None:
    stack = torch.randn(3, 1, 2, 3, 3).to(torch.bfloat16)
    assert merge_softmax(stack).dtype == torch.bfloat16


def test_callable_and_unknown_name() -> None:
    mean = Merge(lambda s: s.mean(0))
    assert mean(_scales()).flatten().tolist() == [1.0, 1.0]
    with pytest.raises(ConfigError, match="merge option must be one of"):
        Merge("mean")
