"""Layer / point trimming: fractions, determinism, test-time even layers, configs."""

from __future__ import annotations

from importlib.resources import files

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from ragno.data.trim import (
    EvenLayers,
    EvenPoints,
    LayerTrim,
    NoTrim,
    UniformTrim,
    eval_trim,
    frame_seed,
    keep_even_layers,
)
from ragno.errors import ConfigError

from factories import make_sample


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_layer_trim_keeps_whole_layers_in_the_fraction():
    s = make_sample(num_points=5000)
    assert len(s.layer.unique()) == 64
    counts = []
    for seed in range(50):
        t = LayerTrim()(s, gen(seed))
        kept = t.layer.unique()
        assert 13 <= len(kept) <= 26  # round(0.2 * 64) .. round(0.4 * 64)
        assert t.points.shape[0] == int(torch.isin(s.layer, kept).sum())  # every point of a kept layer
        assert t.dropped["trim"] == s.points.shape[0] - t.points.shape[0]
        counts.append(len(kept))
    assert 17 <= sum(counts) / len(counts) <= 21  # mean of U[0.2, 0.4] * 64 = 19.2
    assert len(set(counts)) > 5


def test_layer_trim_is_deterministic_per_generator():
    s = make_sample()
    a, b, c = (LayerTrim()(s, gen(k)) for k in (7, 7, 8))
    assert torch.equal(a.points, b.points) and torch.equal(a.layer, b.layer)
    assert not torch.equal(a.layer.unique(), c.layer.unique())


def test_layer_trim_exact_fractions_and_at_least_one_layer():
    s = make_sample(num_points=5000)
    assert len(LayerTrim(0.5, 0.5)(s, gen(0)).layer.unique()) == 32
    assert torch.equal(LayerTrim(1.0, 1.0)(s, gen(0)).points, s.points)
    two = make_sample(num_points=200, num_layers=2)
    assert len(LayerTrim(0.2, 0.2)(two, gen(0)).layer.unique()) == 1  # round(0.4) = 0 -> 1


def test_uniform_trim_keeps_a_fraction_of_points():
    s = make_sample(num_points=2000)
    t = UniformTrim(0.25, 0.25)(s, gen(0))
    assert t.points.shape[0] == 500 and t.dropped["trim"] == 1500
    # Kept rows are rows of the original, with their layers.
    idx = (t.points[:, None, :] == s.points[None]).all(-1).float().argmax(1)
    assert torch.equal(s.points[idx], t.points) and torch.equal(s.layer[idx], t.layer)
    for seed in range(20):
        n = UniformTrim()(s, gen(seed)).points.shape[0]
        assert 400 <= n <= 800
    assert torch.equal(UniformTrim()(s, gen(3)).points, UniformTrim()(s, gen(3)).points)


def test_no_trim():
    s = make_sample()
    assert NoTrim()(s, gen(0)) is s


@pytest.mark.parametrize(
    "lo,hi,option",
    [
        (0.0, 0.4, "trim.min_fraction"),
        (-0.1, 0.4, "trim.min_fraction"),
        (0.5, 0.4, "trim.max_fraction"),
        (0.2, 1.5, "trim.max_fraction"),
    ],
)
def test_fractions_are_validated(lo, hi, option):
    for cls in (LayerTrim, UniformTrim):
        with pytest.raises(ConfigError, match=option):
            cls(lo, hi)


def test_keep_even_layers():
    assert keep_even_layers(64, 32).tolist() == list(range(0, 64, 2))
    assert keep_even_layers(64, 8).tolist() == [0, 8, 16, 24, 32, 40, 48, 56]
    assert keep_even_layers(64, 16).tolist() == list(range(0, 64, 4))
    assert keep_even_layers(64, 64).tolist() == list(range(64))
    assert keep_even_layers(64, 3).tolist() == [0, 21, 42]
    assert keep_even_layers(32, 8).tolist() == [0, 4, 8, 12, 16, 20, 24, 28]
    with pytest.raises(ConfigError, match="eval.layers=65"):
        keep_even_layers(64, 65)
    with pytest.raises(ConfigError, match="eval.layers"):
        EvenLayers(0)


def test_even_layers_same_for_every_frame():
    for seed in range(3):
        s = make_sample(num_points=5000, seed=seed, frame_id=f"{seed:06d}")
        t = EvenLayers(8)(s, gen(seed))
        assert t.layer.unique().tolist() == [0, 8, 16, 24, 32, 40, 48, 56]
        assert t.points.shape[0] == int((s.layer % 8 == 0).sum()) == s.points.shape[0] - t.dropped["trim"]
    with pytest.raises(ConfigError, match="eval.layers=40"):
        EvenLayers(40)(make_sample(num_layers=32), gen(0))


def test_even_points_deterministic_per_frame():
    s = make_sample(num_points=2000, frame_id="000123")
    a = EvenPoints(8)(s, gen(0))
    assert a.points.shape[0] == 250 and a.dropped["trim"] == 1750  # 2000 * 8 / 64
    assert torch.equal(EvenPoints(8)(s, gen(99)).points, a.points)  # the generator plays no part
    other = make_sample(num_points=2000, frame_id="000124")
    assert not torch.equal(EvenPoints(8)(other, gen(0)).points, a.points)  # same cloud, other id
    assert frame_seed("000123") == frame_seed("000123") != frame_seed("000124")
    with pytest.raises(ConfigError, match="eval.layers=65"):
        EvenPoints(65)(s, gen(0))


def test_eval_trim_factory():
    assert isinstance(eval_trim("layers", 8), EvenLayers) and eval_trim("layers", 8).num_kept == 8
    assert isinstance(eval_trim("uniform", 16), EvenPoints)
    assert eval_trim("layers", None) is None and eval_trim("none", 8) is None
    with pytest.raises(ConfigError, match="eval.trim"):
        eval_trim("random", 8)


@pytest.mark.parametrize("name,cls", [("layers", LayerTrim), ("uniform", UniformTrim), ("none", NoTrim)])
def test_trim_configs_instantiate(name, cls):
    cfg = OmegaConf.create(files("ragno.conf").joinpath("trim", f"{name}.yaml").read_text())
    stage = instantiate(cfg)
    assert isinstance(stage, cls)
    if name != "none":
        assert (stage.min_fraction, stage.max_fraction) == (0.2, 0.4)
    s = make_sample()
    assert stage(s, gen(0)).points.shape[0] <= s.points.shape[0]
