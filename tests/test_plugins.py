"""Plugins (ragno/compose/plugins.py): entry-point discovery, Hydra's search path, the example PointNet plugin.

The tests of the installed example plugin skip when ``plugins/ragno_pointnet`` is not installed
(``pip install -e plugins/ragno_pointnet``); the broken-plugin tests need nothing installed.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra

from ragno.compose.plugins import ENTRY_POINT_GROUP, PluginWarning, config_dir_entry, discover
from ragno.errors import ConfigError

# A 64 x 64 grid of 0.125 m cells (output 16 x 16): the whole network runs in well under a second.
SMALL = ["voxel.x_range=[0.0,8.0]", "voxel.y_range=[-4.0,4.0]", "voxel.cell=0.125", "scale=cpu", "net.width=8"]
POINTNET = ["model=cam3d_few", "encoder=pointnet", "voxel.max_group=8", *SMALL]


def _fake_dist(root: Path, name: str, entry_points: dict[str, str]) -> None:
    """An installed-looking distribution (a ``.dist-info`` folder) under ``root`` with ``ragno.plugins`` entry points."""
    info = root / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    lines = [f"[{ENTRY_POINT_GROUP}]", *(f"{k} = {v}" for k, v in entry_points.items())]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")


@pytest.fixture
def broken_plugins(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Three broken plugins on sys.path: a missing module, a relative path, a missing directory."""
    (tmp_path / "badplug.py").write_text("NOT_A_DIR = 3\nMISSING = '/does/not/exist/conf'\n")
    entries = {"nomodule": "no_such_module_xyz:CONFIG_DIR", "notdir": "badplug:NOT_A_DIR", "missing": "badplug:MISSING"}
    _fake_dist(tmp_path, "broken_plugin", entries)
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def test_config_dir_entry_forms(tmp_path: Path) -> None:
    assert config_dir_entry("pkg://ragno.conf") == "pkg://ragno.conf"
    assert config_dir_entry(tmp_path) == f"file://{tmp_path}"
    assert config_dir_entry(f"file://{tmp_path}") == f"file://{tmp_path}"
    with pytest.raises(ValueError, match="'no_such_pkg_xyz.conf' of 'pkg://no_such_pkg_xyz.conf' is not importable"):
        config_dir_entry("pkg://no_such_pkg_xyz.conf")
    with pytest.raises(ValueError, match="must be absolute"):
        config_dir_entry("relative/conf")
    with pytest.raises(ValueError, match="must be a config directory"):
        config_dir_entry(None)


def test_broken_plugins_warn_by_name_and_are_skipped(broken_plugins: Path) -> None:
    with pytest.warns(PluginWarning) as record:
        plugins = discover()
    messages = "\n".join(str(w.message) for w in record)
    for name, why in (("nomodule", "No module named 'no_such_module_xyz'"), ("notdir", "got int 3"), ("missing", "does not exist")):
        assert f"ragno plugin {name!r}" in messages and why in messages
    assert "broken_plugin" in messages  # the distribution is named too
    assert not {"nomodule", "notdir", "missing"} & {p.name for p in plugins}


def test_broken_plugin_does_not_stop_the_cli(broken_plugins: Path, capsys: pytest.CaptureFixture) -> None:
    from ragno.cli import main

    with pytest.warns(PluginWarning) as record:
        try:
            rc = main(["train", "--help"])
        except SystemExit as e:  # Hydra's --help may exit
            rc = e.code or 0
    assert rc == 0
    assert "encoder: ndt, none" in capsys.readouterr().out
    messages = "\n".join(str(w.message) for w in record)
    assert all(f"ragno plugin {name!r}" in messages for name in ("nomodule", "notdir", "missing"))


# ---- the example plugin (plugins/ragno_pointnet), when installed ----------------------------


@pytest.fixture
def pointnet():
    return pytest.importorskip("ragno_pointnet.encoder", reason="example plugin not installed: pip install -e plugins/ragno_pointnet")


def test_entry_point_is_discovered(pointnet) -> None:
    plugins = {p.name: p for p in discover()}
    assert "pointnet" in plugins
    assert plugins["pointnet"].config_dir == "pkg://ragno_pointnet.conf"
    assert plugins["pointnet"].value == "ragno_pointnet:CONFIG_DIR"
    assert plugins["pointnet"].dist == "ragno-pointnet"


def test_search_path_holds_the_plugin_configs_after_ragnos(pointnet) -> None:
    with initialize_config_module("ragno.conf", version_base="1.3"):
        # Hydra's sources name the path without its scheme
        sources = [(s.provider, s.scheme(), s.path) for s in GlobalHydra.instance().config_loader().get_sources()]
        assert ("ragno-plugin-pointnet", "pkg", "ragno_pointnet.conf") in sources
        paths = [p for _, _, p in sources]
        assert paths.index("ragno.conf") < paths.index("ragno_pointnet.conf")
        cfg = compose("train", overrides=["encoder=pointnet"])
    assert cfg.encoder._target_ == "ragno_pointnet.encoder.PointNetEncoder"
    assert cfg.encoder.name == "pointnet" and cfg.encoder.width == cfg.net.width


def test_other_hydra_apps_are_left_alone(pointnet, tmp_path: Path) -> None:
    (tmp_path / "app.yaml").write_text("a: 1\n")
    from hydra import initialize_config_dir

    with initialize_config_dir(str(tmp_path), version_base="1.3"):
        providers = [s.provider for s in GlobalHydra.instance().config_loader().get_sources()]
    assert not any(p.startswith("ragno-plugin-") for p in providers)


def _batch(cfg, grid, seed: int = 0):
    """A one-sample Batch of random points in the small grid, voxelised with the config's max_group."""
    from ragno.data.voxelize import voxelize
    from ragno.structures import Batch

    g = torch.Generator().manual_seed(seed)
    n = 400
    pts = torch.cat([torch.rand(n, 1, generator=g) * 7.5 + 0.2, torch.rand(n, 1, generator=g) * 7.5 - 3.8,
                     torch.rand(n, 1, generator=g) * 2 - 1.5, torch.rand(n, 1, generator=g)], 1)
    # a pinhole looking along x: u = 64 (1 - y / x), v = 64 (1 - z / x) (main pixels are clamped into the image)
    l2i = torch.tensor([[64.0, -64.0, 0.0, 0.0], [64.0, 0.0, -64.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    vox = voxelize(pts, l2i, grid, max_group=cfg.voxel.max_group)
    v = len(vox)
    return Batch(
        images=torch.rand(1, 3, 128, 128, generator=g),
        image_sizes=torch.tensor([[128, 128]]),
        lidar_to_image=l2i[None],
        voxel_features=vox.features,
        voxel_num_points=vox.num_points,
        voxel_coords=torch.cat([torch.zeros(v, 1, dtype=torch.long), vox.coords], 1),
        main_pixels=vox.main_pixel.clamp(0, 127),
        boxes=[], dontcare=[], infos=[],
        grouped_points=vox.grouped, grouped_mask=vox.grouped_mask,
    )


def test_build_network_uses_the_plugin_encoder_with_shapes_and_gradients(pointnet) -> None:
    from ragno.compose.build import build_network
    from ragno.data.build import grid_from_config

    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("train", overrides=POINTNET)
    net = build_network(cfg)
    assert isinstance(net.encoder, pointnet.PointNetEncoder) and net.encoder.out_channels == 8
    grid = grid_from_config(cfg)
    batch = _batch(cfg, grid)
    assert batch.grouped_points.shape == (batch.voxel_coords.shape[0], 8, 4)
    feats = net.encoder(batch)
    assert feats.shape == (batch.voxel_coords.shape[0], 8) and torch.isfinite(feats).all()
    out = net(batch)
    assert out.heatmap.shape == (1, 3, 16, 16) and out.regression.shape == (1, 3, 16, 16)
    (out.heatmap.sum() + out.regression.sum()).backward()
    grads = [p.grad for p in net.encoder.parameters()]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_plugin_encoder_without_max_group_names_the_option(pointnet) -> None:
    from ragno.compose.build import build_network
    from ragno.data.build import grid_from_config

    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("train", overrides=["model=cam3d_few", "encoder=pointnet", *SMALL])
    assert cfg.voxel.max_group is None
    # The composed config is refused when the network is built, before any data is read ...
    with pytest.raises(ConfigError, match=r"encoder=pointnet needs .*voxel\.max_group"):
        build_network(cfg)
    # ... and the encoder itself refuses a batch without grouped points.
    with initialize_config_module("ragno.conf", version_base="1.3"):
        grouped = compose("train", overrides=["model=cam3d_few", "encoder=pointnet", "voxel.max_group=8", *SMALL])
    net = build_network(grouped)
    batch = _batch(cfg, grid_from_config(cfg))
    assert batch.grouped_points is None
    with pytest.raises(ConfigError, match=r"voxel\.max_group"):
        net(batch)
