"""Plugins: new encoders, backbones, fusions and merge ops from other installed packages.

A plugin is an ordinary Python package that ships Hydra config files for ragno's groups and
declares one entry point in the group ``ragno.plugins``. Nothing in ragno's ``src/`` or ``conf/``
changes: after ``pip install`` the plugin's choices are listed by ``ragno train --help`` and work
as ``encoder=<name>`` (``backbone=``, ``fusion=``, ``merge=``).

The entry point
    ``[project.entry-points."ragno.plugins"]`` in the plugin's ``pyproject.toml``, for example
    ``pointnet = "ragno_pointnet:CONFIG_DIR"``. The key is the plugin's name (used in messages);
    the value is ``module:attribute``, and the attribute is a string naming the plugin's config
    directory: ``"pkg://ragno_pointnet.conf"`` (an importable package holding the yaml files:
    give it an ``__init__.py`` and ship the yaml as package data) or an absolute directory path
    (``"file:///abs/dir"``, or a plain ``str`` / ``pathlib.Path``).

The config directory
    mirrors ``ragno/conf``: ``encoder/<name>.yaml``, ``backbone/<name>.yaml``,
    ``fusion/<name>.yaml``, ``merge/<name>.yaml``. It is appended to Hydra's search path after
    ragno's own configs, so a built-in choice of the same name wins: use new names. Each component
    file has ``_target_`` (the class, imported by Hydra when instantiated: the plugin's modules need
    no other registration), ``name: <name>`` (the choice, used in messages and combination checks;
    the builder drops it) and its own options, which may interpolate ``${net.width}`` and
    ``${net.layers}``. A file without ``_target_`` means "no such component" (like ``encoder=none``).

What each component receives and must return (B samples, V voxels of all samples, K points kept
per voxel, C channels; ``ragno.structures.Batch`` holds the inputs)
    encoder
        ``__init__(grid: BEVGrid, **options)``; attribute ``out_channels: int``;
        ``forward(batch: Batch) -> Tensor[V, out_channels]``, one float row per voxel in the order
        of ``batch.voxel_coords``. Inputs: ``batch.voxel_features`` Tensor[V, 15] (NDT: mean x, y, z;
        covariance xx, xy, xz, yy, yz, zz; min x, y, z; max x, y, z; m, m^2),
        ``batch.voxel_num_points`` Tensor[V] (long, >= 1), ``batch.voxel_coords`` Tensor[V, 3]
        (long: sample b, ix, iy on ``grid``; ``grid.cell_center(ix, iy)`` gives metres), and, only
        when the user sets ``voxel.max_group=K``, ``batch.grouped_points`` Tensor[V, K, 4]
        (x, y, z in m, intensity; zero padded) with ``batch.grouped_mask`` Tensor[V, K] (bool,
        True for a real point), else both ``None``: an encoder that needs them must raise an error
        naming ``voxel.max_group``.
    backbone
        ``__init__(merge: str | Callable, **options)`` (the heads' merge op); attribute
        ``out_channels: int``; ``forward(images: Tensor[B, 3, H, W], image_sizes: Tensor[B, 2])
        -> Tensor[B, out_channels, H, W]``: RGB in [0, 1] zero-padded to the largest image,
        ``image_sizes`` the real (height, width) of each; the output map has the input's size and
        is sampled at each voxel's main pixel.
    fusion
        ``__init__(image_channels: int, lidar_channels: int, grid: BEVGrid, **options)``
        (0 channels: that component is absent); attributes ``uses_image``, ``uses_lidar`` (bool),
        ``image_channels``, ``lidar_channels`` (int, the widths it expects, 0 when unused) and
        ``out_channels`` (tuple of 3 ints (c_16, c_8, c_4), coarse to fine); ``forward(image_features:
        Tensor[V, image_channels] | None, lidar_features: Tensor[V, lidar_channels] | None,
        coords: Tensor[V, 3], batch_size: int) -> list[Tensor]``: the BEV pyramid
        [Tensor[B, c_16, ~NX/16, ~NY/16], Tensor[B, c_8, ~NX/8, ~NY/8], Tensor[B, c_4, NX/4, NY/4]]
        with (NX, NY) = ``grid``'s input cells; the heads predict on the stride-4 map.
        The composed config is checked to have an image backbone or a LiDAR encoder; the model then
        checks that the fusion's ``uses_*`` components exist with the ``*_channels`` it expects.
    merge
        ``merge/<name>.yaml`` holds ``name: <name>`` and ``op:``, a config that instantiates to a
        callable ``Tensor[S, B, C, H, W] -> Tensor[B, C, H, W]`` (S scales of one size stacked),
        e.g. ``op: {_target_: my_pkg.merge.my_merge, _partial_: true}``.

A broken plugin (the entry point does not load, its value is not a config directory, the
directory does not exist) is skipped with a ``PluginWarning`` naming the plugin, its
distribution and what is wrong; every other command keeps working. ``ragno train
encoder=<its choice>`` then fails as an unknown choice.
"""

from __future__ import annotations

import importlib.util
import warnings
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

#: The entry-point group a plugin package declares.
ENTRY_POINT_GROUP = "ragno.plugins"
#: ragno's own config directory, as Hydra names it on the search path.
RAGNO_CONFIG = "pkg://ragno.conf"


class PluginWarning(UserWarning):
    """A plugin could not be loaded; the message names the plugin and what is wrong."""


@dataclass(frozen=True)
class Plugin:
    """One installed plugin.

    Attributes:
        name: the entry point's name (``pointnet``).
        dist: the distribution that declares it (``ragno-pointnet``), or "?".
        value: the entry point's value (``ragno_pointnet:CONFIG_DIR``).
        config_dir: its config directory as a Hydra search-path entry (``pkg://...`` or ``file://...``).
    """

    name: str
    dist: str
    value: str
    config_dir: str


def _dist_name(ep: EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    return getattr(dist, "name", None) or "?"


def config_dir_entry(obj: object) -> str:
    """A Hydra search-path entry for an entry point's loaded value.

    Args:
        obj: ``"pkg://package.sub"``, ``"file:///abs/dir"``, or an absolute directory (str | Path).

    Returns:
        ``pkg://...`` or ``file://<absolute dir>``.

    Raises:
        ValueError: not a string or path, a ``pkg://`` package that cannot be imported, or a
            directory that does not exist (the message says which).
    """
    if isinstance(obj, Path):
        obj = str(obj)
    if not isinstance(obj, str) or not obj:
        raise ValueError(
            f"its value must be a config directory (a 'pkg://package' or a directory path string), got {type(obj).__name__} {obj!r}"
        )
    if obj.startswith("pkg://"):
        module = obj[len("pkg://"):].strip("/").replace("/", ".")
        try:
            spec = importlib.util.find_spec(module)
        except (ImportError, ValueError) as e:
            raise ValueError(f"config package {module!r} of {obj!r} is not importable: {type(e).__name__}: {e}") from e
        if spec is None:
            raise ValueError(f"config package {module!r} of {obj!r} is not importable: not installed")
        return f"pkg://{module}"
    path = Path(obj[len("file://"):] if obj.startswith("file://") else obj)
    if not path.is_absolute():
        raise ValueError(f"config directory {obj!r} must be absolute (or a 'pkg://package')")
    if not path.is_dir():
        raise ValueError(f"config directory {str(path)!r} does not exist")
    return f"file://{path}"


def discover(group: str = ENTRY_POINT_GROUP) -> list[Plugin]:
    """The installed plugins whose entry point loads and names a config directory, by name.

    A broken plugin is skipped with a ``PluginWarning`` naming it (never an exception), so that
    one bad package cannot stop every ragno command.

    Args:
        group: the entry-point group (tests use another).
    """
    found: dict[str, Plugin] = {}
    for ep in sorted(entry_points(group=group), key=lambda e: e.name):
        dist = _dist_name(ep)
        where = f"ragno plugin {ep.name!r} (entry point {ep.value!r} of distribution {dist!r}, group {group!r})"
        try:
            entry = config_dir_entry(ep.load())
        except Exception as e:  # any failure of third-party code is reported, not raised
            warnings.warn(f"{where} is skipped: {type(e).__name__}: {e}", PluginWarning, stacklevel=2)
            continue
        if ep.name in found:
            first = found[ep.name].dist
            warnings.warn(f"{where} is skipped: a plugin named {ep.name!r} is already loaded from {first!r}", PluginWarning, stacklevel=2)
            continue
        found[ep.name] = Plugin(name=ep.name, dist=dist, value=ep.value, config_dir=entry)
    return list(found.values())
