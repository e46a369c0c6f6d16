"""Field-of-view filter: keep the points that the camera sees (PAPER.md "Frames and grid").

"Only points whose image projection falls inside the (possibly cropped) image are kept." Applied
to every sample, training and evaluation alike, before any trimming or augmentation.
"""

from __future__ import annotations

import torch

from ragno.geometry import in_image, project
from ragno.structures import Sample


class FovFilter:
    """Keep the points in front of the camera whose projection falls inside ``[0, W) x [0, H)``.

    Args:
        min_depth: smallest camera depth (m) a kept point may have.

    The rest are counted in ``Sample.dropped["outside_image"]``.
    """

    def __init__(self, min_depth: float = 0.1) -> None:
        self.min_depth = float(min_depth)

    def __call__(self, sample: Sample, generator: torch.Generator | None = None) -> Sample:
        """The sample with only its visible points; ``generator`` is unused (deterministic stage)."""
        uv, depth = project(sample.points, sample.lidar_to_image)
        return sample.keep_points(in_image(uv, depth, sample.image_hw, self.min_depth), "outside_image")

    def __repr__(self) -> str:
        return f"FovFilter(min_depth={self.min_depth})"
