"""The image branch (PAPER.md "Network"): image FPN core + "RGB feature head" + Up4.

``ResNet18FPN`` maps RGB images in [0, 1] to a feature map at the input resolution, so that the
feature of image pixel (i, j) is at map pixel (i, j) (``sampling.py`` reads it at the main pixels).

* ImageNet mean / std normalisation happens inside; the zero padding that ``collate`` adds beyond
  each image's real size is set to 0 after normalisation (the mean colour), which is what the
  first convolution's own zero padding sees at a real image border.
* "Up4" is a bilinear resize (align_corners=False) to exactly the input size: x4 when H and W are
  divisible by 4, and still pixel-aligned when they are not (a full KITTI frame, 375 x 1242).
  ``sample`` gives the Up4 map's bilinear samples at the main pixels without making that map
  (``sampling.sample_upsampled``: the same values, a fraction of the time and memory); the network
  uses it, ``forward`` keeps the whole map for the backbone contract and pictures.
* ImageNet weights come only from a local file the user names, in torchvision's resnet18
  state-dict format (``imagenet_state_dict`` maps its names onto ``FPNCore``); nothing is downloaded.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ragno.errors import CheckpointError, ConfigError, DataError
from ragno.models.fpn import FPNCore, FPNHead
from ragno.models.merge import MergeFn
from ragno.models.sampling import sample_upsampled

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# torchvision resnet18 name -> FPNCore name (the classifier "fc." has no counterpart).
_RENAMES = ((re.compile(r"^conv1\."), "base.0."), (re.compile(r"^bn1\."), "base.1."), (re.compile(r"^layer([1-4])\."), r"res\1."))


def imagenet_state_dict(state: Mapping[str, Tensor], source: str = "state dict") -> dict[str, Tensor]:
    """Rename torchvision resnet18 keys to ``FPNCore`` keys: conv1 -> base.0, bn1 -> base.1, layerN -> resN.

    Args:
        state: torchvision ``resnet18().state_dict()`` entries (``fc.*`` is dropped: no classifier here).
        source: the file name, for error messages.

    Returns:
        The renamed entries (Base and Res1..Res4 of ``FPNCore``; its top-down convolutions are not in it).

    Raises:
        CheckpointError: a key that is neither a resnet18 backbone key nor ``fc.*``.
    """
    out: dict[str, Tensor] = {}
    unknown = []
    for key, value in state.items():
        if key.startswith("fc."):
            continue
        for pattern, repl in _RENAMES:
            new, n = pattern.subn(repl, key)
            if n:
                out[new] = value
                break
        else:
            unknown.append(key)
    if unknown:
        raise CheckpointError(f"{source}: not a torchvision resnet18 state dict, unknown keys {unknown[:5]}")
    return out


def load_imagenet_weights(core: FPNCore, path: str | Path) -> None:
    """Load a torchvision resnet18 state-dict file into ``core``'s Base and Res1..Res4 (in place).

    Raises:
        CheckpointError: the file is missing or unreadable, is not resnet18's format, lacks a backbone
            entry, or has shapes that do not fit (``core`` must have c_in = 3 and width = 64).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"backbone option weights: no file {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # any unpickling failure means a bad file
        raise CheckpointError(f"{path}: cannot read as a PyTorch state dict ({e})") from e
    if isinstance(state, Mapping) and "state_dict" in state and isinstance(state["state_dict"], Mapping):
        state = state["state_dict"]
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{path}: expected a state dict (mapping of names to tensors), got {type(state).__name__}")
    mapped = imagenet_state_dict(state, str(path))
    own = {k: v for k, v in core.state_dict().items() if k.startswith(("base.", "res"))}
    missing = sorted(set(own) - set(mapped))
    if missing:
        raise CheckpointError(f"{path}: resnet18 entries missing for {missing[:5]} ({len(missing)} in all)")
    bad = [(k, tuple(mapped[k].shape), tuple(v.shape)) for k, v in own.items() if mapped[k].shape != v.shape]
    if bad:
        raise CheckpointError(
            f"{path}: shapes do not fit (ImageNet weights need width=64 and 3 input channels), "
            f"first mismatches (key, file, model): {bad[:3]}"
        )
    core.load_state_dict({k: mapped[k] for k in own}, strict=False)


class ResNet18FPN(nn.Module):
    """Image FPN core (c_in = 3) + RGB feature head (c_task = width) + Up4.

    Args:
        width: w; the paper's 64 (Res1..Res4: w..8w channels; output: w channels).
        merge: the RGB feature head's merge op ("max", "softmax" or a callable).
        weights: optional path of a torchvision resnet18 ImageNet state-dict file (needs width 64).
        input_scale: the images are resized by this factor (antialiased) before the FPN core, and the
            main pixels with them: the paper's 1; the CPU scale halves them as it halves the grid.

    Attributes:
        out_channels: channels of the output map (= width).
    """

    def __init__(
        self, width: int = 64, merge: str | MergeFn = "softmax", weights: str | Path | None = None, input_scale: float = 1.0
    ) -> None:
        super().__init__()
        if not 0.0 < float(input_scale) <= 1.0:
            raise ConfigError(f"backbone option input_scale must be in (0, 1], got {input_scale}")
        self.input_scale = float(input_scale)
        self.core = FPNCore(3, width)
        self.head = FPNHead(self.core.out_channels, width, hidden=width, merge=merge)
        self.out_channels = width
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if weights:
            load_imagenet_weights(self.core, weights)

    def normalize(self, images: Tensor, image_sizes: Tensor | None = None) -> Tensor:
        """ImageNet-normalised images, 0 beyond each real image: Tensor[B, 3, H, W] -> same shape."""
        x = (images - self.mean) / self.std
        if image_sizes is not None:
            rows, cols = self._real(images, image_sizes)
            x = x * (rows[:, None, :, None] * cols[:, None, None, :])
        return x

    def forward(self, images: Tensor, image_sizes: Tensor | None = None) -> Tensor:
        """RGB in [0, 1] (Tensor[B, 3, H, W], 0 beyond each image's real size Tensor[B, 2] (h, w), as
        ``collate`` pads) -> Tensor[B, width, H, W]."""
        return F.interpolate(self.features(images, image_sizes), size=images.shape[-2:], mode="bilinear", align_corners=False)

    def scaled_size(self, images: Tensor) -> tuple[int, int]:
        """(H', W'): the size the network sees the images at (``input_scale`` of theirs, at least 1 pixel)."""
        H, W = images.shape[-2:]
        if self.input_scale == 1.0:
            return int(H), int(W)
        return max(1, round(H * self.input_scale)), max(1, round(W * self.input_scale))

    def features(self, images: Tensor, image_sizes: Tensor | None = None) -> Tensor:
        """The RGB feature head's map before Up4: Tensor[B, width, ~H'/4, ~W'/4] (``scaled_size``)."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise DataError(f"ResNet18FPN: images must be [B, 3, H, W], got {tuple(images.shape)}")
        return self.head(self.core(self.network_input(images, image_sizes)))

    def network_input(self, images: Tensor, image_sizes: Tensor | None = None) -> Tensor:
        """What the FPN core sees: ``normalize`` and then the antialiased ``input_scale`` resize,
        computed the cheaper way round: the raw images are resized first and normalised at the
        smaller size (at the CPU scale's 0.5, a quarter of the pixels), in one fused multiply-add.

        The same values to float rounding: the resize is linear with weights that sum to 1, so for
        images that are 0 beyond their real size (``collate``'s padding)
        resize(M (x - m) / s) = resize(x) / s - resize(M) m / s, and the mask M = rows x cols
        resizes one axis at a time (the antialiased resize is separable): Tensor[B, 3, H', W'].
        """
        B, _, H, W = images.shape
        size = self.scaled_size(images)
        inv = 1.0 / self.std
        shift = -self.mean * inv
        if size == (H, W):
            x = torch.addcmul(shift, images, inv)
            if image_sizes is None:
                return x
            rows, cols = self._real(images, image_sizes)
            return x * (rows[:, None, :, None] * cols[:, None, None, :])
        x = F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)
        if image_sizes is None:
            return torch.addcmul(shift, x, inv)
        rows, cols = self._real(images, image_sizes)
        # Two copies across the other axis: torch 2.13's antialiased resize of a map one pixel wide leaves it unchanged.
        rows = F.interpolate(rows.view(B, 1, H, 1).expand(B, 1, H, 2), size=(size[0], 2), mode="bilinear", align_corners=False,
                             antialias=True)[..., :1]  # [B, 1, H', 1]
        cols = F.interpolate(cols.view(B, 1, 1, W).expand(B, 1, 2, W), size=(2, size[1]), mode="bilinear", align_corners=False,
                             antialias=True)[:, :, :1]  # [B, 1, 1, W']
        return torch.addcmul(x * inv, rows * cols, shift)

    @staticmethod
    def _real(images: Tensor, image_sizes: Tensor) -> tuple[Tensor, Tensor]:
        """Which rows and columns of each padded image are real: Tensor[B, H], Tensor[B, W] (0 / 1, images' dtype)."""
        H, W = images.shape[-2:]
        rows = torch.arange(H, device=images.device)[None, :] < image_sizes[:, :1]
        cols = torch.arange(W, device=images.device)[None, :] < image_sizes[:, 1:]
        return rows.to(images.dtype), cols.to(images.dtype)

    def sample(self, images: Tensor, image_sizes: Tensor | None, pixels: Tensor, batch_index: Tensor) -> Tensor:
        """Bilinear samples of the Up4 map at the main ``pixels`` (of the original images), without
        making that map (``sampling.sample_upsampled``): Tensor[V, width]. At ``input_scale`` 1 these
        are exactly ``sample_image_features(self(images, image_sizes), pixels, batch_index)``;
        otherwise the pixels are scaled into the smaller image the network saw."""
        size = self.scaled_size(images)
        if size != tuple(images.shape[-2:]):
            H, W = images.shape[-2:]
            pixels = pixels.to(torch.float32) * pixels.new_tensor([size[1] / W, size[0] / H], dtype=torch.float32)
        return sample_upsampled(self.features(images, image_sizes), size, pixels, batch_index)
