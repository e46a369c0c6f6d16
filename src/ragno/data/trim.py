"""Thinning a scan, as a sparser sensor would see it (PAPER.md: ``_few`` models, test-time layers).

Training (config group ``trim``), random per sample from the stage's generator:

* ``LayerTrim``: keep a random subset of the sensor's laser layers, a fraction f ~ U[min, max].
* ``UniformTrim``: keep a fraction f ~ U[min, max] of the points, chosen uniformly.
* ``NoTrim``: keep everything.

Test time, deterministic so that every model sees the same points:

* ``EvenLayers(num_kept)``: ``num_kept`` evenly spaced layers (``keep_even_layers``).
* ``EvenPoints(num_kept)``: the same share of points, ``num_kept / num_layers``, chosen uniformly
  with a generator seeded from the frame id.

Every stage removes points with ``Sample.keep_points(mask, "trim")``, so the removed points are
counted in ``Sample.dropped["trim"]``.
"""

from __future__ import annotations

import zlib

import torch
from torch import Tensor

from ragno.errors import ConfigError
from ragno.structures import Sample

REASON = "trim"


def _check_fractions(min_fraction: float, max_fraction: float, option: str) -> tuple[float, float]:
    lo, hi = float(min_fraction), float(max_fraction)
    if not 0.0 < lo <= 1.0:
        raise ConfigError(f"{option}.min_fraction must be in (0, 1], got {min_fraction}")
    if not lo <= hi <= 1.0:
        raise ConfigError(f"{option}.max_fraction must be in [min_fraction={lo}, 1], got {max_fraction}")
    return lo, hi


def _draw_fraction(lo: float, hi: float, generator: torch.Generator) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=generator))


def _keep_random_points(sample: Sample, num_kept: int, generator: torch.Generator) -> Sample:
    n = sample.points.shape[0]
    keep = torch.zeros(n, dtype=torch.bool)
    keep[torch.randperm(n, generator=generator)[:num_kept]] = True
    return sample.keep_points(keep.to(sample.points.device), REASON)


def _keep_layers(sample: Sample, layers: Tensor) -> Sample:
    return sample.keep_points(torch.isin(sample.layer, layers.to(sample.layer.device)), REASON)


class LayerTrim:
    """Keep a random subset of ``round(f * num_layers)`` layers (at least 1), f ~ U[min, max].

    Args:
        min_fraction, max_fraction: bounds of the kept fraction of the sensor's layers,
            0 < min <= max <= 1 (paper: 0.2-0.4, i.e. 13-26 of KITTI's 64 layers).
    """

    def __init__(self, min_fraction: float = 0.2, max_fraction: float = 0.4) -> None:
        self.min_fraction, self.max_fraction = _check_fractions(min_fraction, max_fraction, "trim")

    def num_kept(self, num_layers: int, generator: torch.Generator) -> int:
        """How many layers to keep this time."""
        f = _draw_fraction(self.min_fraction, self.max_fraction, generator)
        return min(num_layers, max(1, round(f * num_layers)))

    def __call__(self, sample: Sample, generator: torch.Generator) -> Sample:
        """The sample with the points of the kept layers only."""
        n = self.num_kept(sample.num_layers, generator)
        return _keep_layers(sample, torch.randperm(sample.num_layers, generator=generator)[:n])

    def __repr__(self) -> str:
        return f"LayerTrim(min_fraction={self.min_fraction}, max_fraction={self.max_fraction})"


class UniformTrim:
    """Keep ``round(f * P)`` of the sample's P points, chosen uniformly, f ~ U[min, max].

    Args:
        min_fraction, max_fraction: bounds of the kept fraction of points, 0 < min <= max <= 1.
    """

    def __init__(self, min_fraction: float = 0.2, max_fraction: float = 0.4) -> None:
        self.min_fraction, self.max_fraction = _check_fractions(min_fraction, max_fraction, "trim")

    def __call__(self, sample: Sample, generator: torch.Generator) -> Sample:
        """The sample with a uniform random subset of its points."""
        f = _draw_fraction(self.min_fraction, self.max_fraction, generator)
        return _keep_random_points(sample, round(f * sample.points.shape[0]), generator)

    def __repr__(self) -> str:
        return f"UniformTrim(min_fraction={self.min_fraction}, max_fraction={self.max_fraction})"


class NoTrim:
    """Keep every point."""

    def __call__(self, sample: Sample, generator: torch.Generator | None = None) -> Sample:
        return sample

    def __repr__(self) -> str:
        return "NoTrim()"


def keep_even_layers(num_layers: int, num_kept: int) -> Tensor:
    """Indices ``floor(i * num_layers / num_kept)``, i < num_kept, Tensor[num_kept] long.

    64 -> 32 keeps every other layer (0, 2, ..., 62); 64 -> 8 every 8th (0, 8, ..., 56).

    Raises:
        ConfigError: ``num_kept`` not in [1, num_layers] (named ``eval.layers``).
    """
    if not 1 <= num_kept <= num_layers:
        raise ConfigError(f"eval.layers={num_kept} must be between 1 and the sensor's num_layers={num_layers}")
    return torch.arange(num_kept, dtype=torch.long) * num_layers // num_kept


def frame_seed(frame_id: str) -> int:
    """A seed that depends only on the frame id (stable across processes, unlike ``hash``)."""
    return zlib.crc32(frame_id.encode())


class _EvalTrim:
    def __init__(self, num_kept: int) -> None:
        if int(num_kept) < 1:
            raise ConfigError(f"eval.layers must be at least 1, got {num_kept}")
        self.num_kept = int(num_kept)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_kept={self.num_kept})"


class EvenLayers(_EvalTrim):
    """Test time: keep ``num_kept`` evenly spaced layers of the sensor's ``num_layers``
    (``keep_even_layers``), the same for every model and every frame."""

    def __call__(self, sample: Sample, generator: torch.Generator | None = None) -> Sample:
        """The sample with the kept layers' points; ``generator`` is unused."""
        return _keep_layers(sample, keep_even_layers(sample.num_layers, self.num_kept))


class EvenPoints(_EvalTrim):
    """Test time, ``eval.trim=uniform``: keep ``round(P * num_kept / num_layers)`` of the P points,
    chosen uniformly with a generator seeded from the frame id (same points for every model)."""

    def __call__(self, sample: Sample, generator: torch.Generator | None = None) -> Sample:
        """The sample with the kept points; ``generator`` is unused (the frame id seeds the choice)."""
        keep_even_layers(sample.num_layers, self.num_kept)  # validates num_kept
        g = torch.Generator().manual_seed(frame_seed(sample.info.frame_id))
        return _keep_random_points(sample, round(sample.points.shape[0] * self.num_kept / sample.num_layers), g)


def eval_trim(trim: str, layers: int | None) -> EvenLayers | EvenPoints | None:
    """The test-time stage for ``eval.trim`` ("layers", "uniform" or "none") and ``eval.layers``
    (None: keep everything).

    Raises:
        ConfigError: unknown ``eval.trim``.
    """
    if trim not in ("layers", "uniform", "none"):
        raise ConfigError(f"eval.trim must be 'layers', 'uniform' or 'none', got {trim!r}")
    if layers is None or trim == "none":
        return None
    return EvenLayers(layers) if trim == "layers" else EvenPoints(layers)
