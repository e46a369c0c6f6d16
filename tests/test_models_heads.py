"""Classification and regression heads."""

from __future__ import annotations

import math

import pytest
import torch

from ragno.models.heads import ClassificationHead, RegressionHead, prior_bias


def _pyramid() -> list[torch.Tensor]:
    return [torch.rand(2, 64, 4, 4), torch.rand(2, 32, 8, 8), torch.rand(2, 16, 16, 16)]


def test_prior_bias_value() -> None:
    assert prior_bias(0.01) == pytest.approx(-math.log(99.0))
    assert prior_bias(0.01) == pytest.approx(-4.59512, abs=1e-5)
    with pytest.raises(ValueError):
        prior_bias(1.0)


@pytest.mark.parametrize("merge", ["max", "softmax"])
def test_classification_starts_at_low_prior(merge: str) -> None:
    head = ClassificationHead((64, 32, 16), num_classes=3, hidden=16, merge=merge)
    logits = head(_pyramid())
    assert logits.shape == (2, 3, 16, 16)
    for branch in head.branches:
        assert torch.all(branch[-1].bias == prior_bias(0.01))
    p = torch.sigmoid(logits)
    assert 0.005 < p.min() and p.max() < 0.02


def test_regression_head() -> None:
    head = RegressionHead((64, 32, 16), hidden=16, merge="softmax")
    assert head(_pyramid()).shape == (2, 3, 16, 16)
    assert head.out_channels == 3


def test_regression_head_log_size_code() -> None:
    """net.size=log: the third channel is exp(merged log s): positive, starting at init_side, and
    the same code for (dx, dy) as linear."""
    from ragno.errors import ConfigError

    torch.manual_seed(0)
    lin = RegressionHead((64, 32, 16), hidden=16, merge="softmax")
    log = RegressionHead((64, 32, 16), hidden=16, merge="softmax", size="log", init_side=2.0)
    for branch in log.branches:
        assert branch[-1].bias[2].item() == pytest.approx(math.log(2.0))
    with torch.no_grad():
        for branch in log.branches:
            branch[-1].weight.zero_()
    out = log(_pyramid())
    torch.testing.assert_close(out[:, 2], torch.full_like(out[:, 2], 2.0))
    log.load_state_dict(lin.state_dict())
    pyr = _pyramid()
    a, b = lin(pyr), log(pyr)
    torch.testing.assert_close(b[:, :2], a[:, :2])
    torch.testing.assert_close(b[:, 2], a[:, 2].exp())
    with pytest.raises(ConfigError, match="net.size"):
        RegressionHead((64, 32, 16), size="sqrt")


@pytest.mark.parametrize("size", ["linear", "log"])
def test_regression_starts_at_zero_offset_and_the_initial_side(size: str) -> None:
    """On a pyramid of RMS 3 (the legacy one started at ~12), the merged regression starts near (0, 0, init_side) at every
    cell: a regression head with PyTorch's default weights started s between 0 and ~90 m on the
    legacy pyramid, the regression loss at ~4 and its gradients at ~30."""
    torch.manual_seed(0)
    head = RegressionHead((64, 32, 16), hidden=16, merge="softmax", size=size, init_side=2.0)
    pyramid = [3 * torch.randn(2, 64, 4, 4), 3 * torch.randn(2, 32, 8, 8), 3 * torch.randn(2, 16, 16, 16)]
    out = head(pyramid)
    assert out[:, :2].abs().max() < 0.125  # a quarter of a 0.5 m output cell
    assert (out[:, 2] - 2.0).abs().max() < 0.5
    head.init_output(legacy=True)
    legacy = head(pyramid)
    assert legacy[:, :2].abs().max() > 1.0  # the defect: offsets of metres before any training
