"""``ragno data synth`` end to end, and ``data=synthetic`` (a generated KITTI cache) through the pipeline."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
from hydra import compose, initialize_config_module

from ragno.cli import main
from ragno.data.build import build_reader
from ragno.data.kitti import KittiReader
from ragno.data.synthetic.cache import MANIFEST, SyntheticKitti
from ragno.errors import ConfigError

# Small frames: a 310x94 KITTI camera, 160x90 surround cameras, a coarser azimuth step.
SIM = ["sim.image_width=310", "sim.image_height=94", "sim.surround_width=160", "sim.surround_height=90", "sim.azimuth_res_deg=0.6"]


def ragno(*args: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ragno.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300,
        env={**os.environ, **(env or {})},
    )


@pytest.mark.slow
def test_synth_kitti_end_to_end_then_resume_then_refuse(tmp_path: Path):
    out = tmp_path / "ds"
    r = ragno("data", "synth", f"out={out}", "format=kitti", "frames=2", "seed=7", *SIM, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "2 frames, 2 written, 0 already there" in r.stdout and "sensor hdl64, seed 7" in r.stdout
    for sub, ext in (("velodyne", "bin"), ("image_2", "png"), ("calib", "txt"), ("label_2", "txt")):
        assert sorted(p.name for p in (out / "training" / sub).iterdir()) == [f"00000{i}.{ext}" for i in range(2)]
    img = cv2.imread(str(out / "training/image_2/000000.png"))
    assert img.shape == (94, 310, 3)
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["format"] == "kitti" and manifest["sim"]["seed"] == 7 and manifest["complete"]
    assert len(KittiReader(out, split="trainval")) == 2
    assert not list(tmp_path.glob("*.log")) and not (tmp_path / "outputs").exists()

    r = ragno("data", "synth", f"out={out}", "format=kitti", "frames=2", "seed=7", *SIM, cwd=tmp_path)
    assert r.returncode == 0 and "0 written, 2 already there" in r.stdout, r.stderr

    r = ragno("data", "synth", f"out={out}", "format=kitti", "frames=2", "seed=8", *SIM, cwd=tmp_path)
    assert r.returncode == 2 and "different config" in r.stderr and "sim.seed 7 != 8" in r.stderr
    assert "Traceback" not in r.stderr


def test_synth_nuscenes_end_to_end(tmp_path: Path):
    out = tmp_path / "nu"
    r = ragno("data", "synth", f"out={out}", "format=nuscenes", "frames=1", *SIM, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "sensor hdl32" in r.stdout
    assert len(list((out / "samples").glob("CAM_*/*.jpg"))) == 6
    assert (out / "v1.0-mini/sample_annotation.json").is_file()


def test_synth_bad_options_are_one_line_errors(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["data", "synth", "format=kitti"]) == 2
    assert "required option(s) not set: out" in capsys.readouterr().err
    assert main(["data", "synth", f"out={tmp_path / 'a'}", "format=nuscenes", "sensor=hdl64"]) == 2
    assert "64 lasers" in capsys.readouterr().err
    assert main(["data", "synth", f"out={tmp_path / 'b'}", "+sim.colour=3"]) == 2
    assert "sim: unknown simulator option(s) ['colour']" in capsys.readouterr().err
    assert main(["data", "synth", f"out={tmp_path / 'c'}", "format=waymo"]) == 2
    assert "format='waymo' must be one of ['kitti', 'nuscenes']" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.slow
def test_inspect_synthetic_generates_then_reuses_the_cache(tmp_path: Path):
    env = {"RAGNO_CACHE": str(tmp_path / "cache")}
    args = ("data", "inspect", "data=synthetic", "data.frames=2", "data.val_fraction=0.5", "data.workers=1", *(f"data.{o}" for o in SIM))
    r = ragno(*args, f"out={tmp_path / 'pics'}", cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    row = next(line for line in r.stdout.splitlines() if "000000" in line)
    assert " 64/64 " in row  # all layers found on the generated scan
    assert cv2.imread(str(tmp_path / "pics/000000.png")) is not None
    (dataset,) = (tmp_path / "cache/synthetic").iterdir()
    assert len(dataset.name) == 16 and (dataset / MANIFEST).is_file()
    stamp = (dataset / "training/velodyne/000000.bin").stat().st_mtime_ns
    r = ragno(*args, "split=val", cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    assert "000001" in r.stdout and "000000" not in r.stdout
    assert (dataset / "training/velodyne/000000.bin").stat().st_mtime_ns == stamp  # reused, not regenerated


def test_synthetic_config_resolves_its_cache_root(monkeypatch, tmp_path: Path):
    monkeypatch.setenv("RAGNO_CACHE", str(tmp_path))
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose("inspect", overrides=["data=synthetic", *(f"data.{o}" for o in SIM), "data.frames=1", "data.val_fraction=0",
                                            "data.workers=1"])
    assert cfg.data.root == f"{tmp_path}/synthetic"
    reader = build_reader(cfg, "train")
    assert isinstance(reader, KittiReader) and len(reader) == 1
    assert reader.root.parent == tmp_path / "synthetic" and reader.root.name == reader.fingerprint
    assert reader[0].info.dataset == "kitti" and reader[0].num_layers == 64


def test_synthetic_kitti_options(tmp_path: Path):
    small = {"image_width": 64, "image_height": 24, "azimuth_res_deg": 2.0}
    a = SyntheticKitti(tmp_path, frames=1, val_fraction=0, sim=small, progress=False)
    b = SyntheticKitti(tmp_path, frames=1, val_fraction=0, sim={**small, "image_width": 80}, progress=False)
    assert a.fingerprint != b.fingerprint and a.root != b.root  # another generator config, another folder
    assert SyntheticKitti(tmp_path, frames=1, val_fraction=0, sim=small, progress=False).report.written == 0
    with pytest.raises(ConfigError, match="data.num_layers=64 but sensor 'vlp16' has 16 lasers"):
        SyntheticKitti(tmp_path, sensor="vlp16", num_layers=64, sim=small, frames=1)
    with pytest.raises(ConfigError, match="only the image_2 camera"):
        SyntheticKitti(tmp_path, camera="image_3", sim=small, frames=1)


@pytest.mark.parametrize("primary,node", [("synth", "sim"), ("inspect", "data.sim")])
def test_configs_list_every_simulator_option(primary: str, node: str):
    import dataclasses

    from omegaconf import OmegaConf

    from ragno.data.synthetic import SimConfig

    overrides = ["data=synthetic"] if primary == "inspect" else []
    with initialize_config_module("ragno.conf", version_base="1.3"):
        cfg = compose(primary, overrides=overrides)
    sim = OmegaConf.select(cfg, node)
    fields = {f.name for f in dataclasses.fields(SimConfig)} - {"seed", "sensor", "cameras"}
    assert set(sim) == fields and all(v is None for v in sim.values())  # defaults stay the simulator's own
