"""``ragno bench pipeline``: every stage of the configured training pipeline is timed, the figures add
up, the JSON holds what the table prints, and the worker estimate follows from the two rates."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from conftest import tiny_data_overrides
from hydra import compose, initialize_config_module

from ragno.bench.pipeline import flat_stages, table_cells, timed_item
from ragno.cli import main
from ragno.data.build import build_dataset

from factories import all_kitti_frames_split

# A tiny network on a coarse grid: the model's training step takes well under a second.
TINY_NET = ["model=cam_few", "scale=cpu", "net.width=8", "voxel.cell=0.5"]


def compose_bench(overrides):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("bench_pipeline", overrides=list(overrides))


def expected_stages(cfg) -> list[str]:
    """The table's rows from the composed config: read, the field of view (every training pipeline's
    first stage), the trim's class, each augmentation stage's class, voxelise, targets, collate."""
    trim = [cfg.trim._target_.rsplit(".", 1)[1]] if cfg.get("trim") is not None else []
    augment = [s._target_.rsplit(".", 1)[1] for s in cfg.augment.stages] if cfg.get("augment") is not None else []
    return ["read", "FovFilter", *trim, *augment, "voxelise", "targets", "collate"]


def printed_rows(out: str) -> dict[str, list[str]]:
    """The stage table's body rows (stage name -> cells) as printed by rich."""
    rows = {}
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip().strip("│┃").split("│")]
        if len(cells) == 6 and cells[1] and cells[1][0].isdigit():
            rows[cells[0]] = cells
    return rows


@pytest.fixture()
def tiny_run(tiny_synthetic_root: Path, tmp_path):
    """Overrides of a ``ragno bench pipeline`` on the tiny synthetic frames, and its JSON's path."""
    out = tmp_path / "pipeline.json"
    overrides = [*tiny_data_overrides(tiny_synthetic_root), *TINY_NET, "data.loader.batch_size=2",
                 "bench.repeats=2", "bench.model_steps=1", "bench.gpu_samples_per_s=250", f"bench.json={out}"]
    return overrides, out


def test_table_lists_every_stage_and_the_figures_add_up(tiny_run, capsys):
    overrides, path = tiny_run
    threads = torch.get_num_threads()
    assert main(["bench", "pipeline", *overrides]) == 0
    assert torch.get_num_threads() == threads  # bench.threads=1 applies only while it runs
    captured = capsys.readouterr()
    out = captured.out
    assert "warning: objective" not in captured.err
    r = json.loads(path.read_text())
    cfg = compose_bench(overrides)
    names = expected_stages(cfg)
    assert [s["name"] for s in r["stages"]] == names
    assert names[3:6] == ["LabelCrop", "HorizontalFlip", "ColorJitter"]  # augment=default, one row each

    # The whole is the sum of its stages (as computed: in row order), for both clocks.
    assert r["samples"] == r["frames"] * r["repeats"] == 3 * 2 and r["threads"] == 1 and r["clock"] == "cpu"
    for fig in (r, *r["by_clock"].values()):
        assert sum(s["per_sample_s"] for s in fig["stages"]) == fig["total"]["per_sample_s"] > 0
        assert sum(s["total_s"] for s in fig["stages"]) == fig["total"]["total_s"]
        assert math.isclose(sum(s["share"] for s in fig["stages"]), 1.0)
    assert r["stages"] == r["by_clock"]["cpu"]["stages"]
    assert r["pipeline_samples_per_s_per_core"] == 1.0 / r["total"]["per_sample_s"]

    # The table prints the JSON's numbers.
    rows = printed_rows(out)
    assert list(rows) == [*names, "total"]
    for s in [*r["stages"], r["total"]]:
        assert rows[s["name"]] == table_cells(s)
        assert float(rows[s["name"]][1]) == pytest.approx(1e3 * s["per_sample_s"], abs=5e-4)
    printed_sum = sum(float(rows[n][1]) for n in names)
    assert printed_sum == pytest.approx(float(rows["total"][1]), abs=5e-4 * len(names))

    # Workers: ceil(trainer rate / pipeline rate), for the model measured here and for the GPU rate given.
    m = r["model"]
    assert m["preset"] == "Cam_few" and m["batch_size"] == 2 and m["samples_per_s"] > 0
    rate = r["pipeline_samples_per_s_per_core"]
    cpu, gpu = r["workers"]
    assert cpu["samples_per_s"] == m["samples_per_s"] and cpu["workers"] == math.ceil(m["samples_per_s"] / rate)
    assert gpu["samples_per_s"] == 250 and gpu["workers"] == math.ceil(250 / rate)
    for w in (cpu, gpu):
        assert f"needs about ceil({w['samples_per_s']:,.1f} / {rate:,.1f}) = {w['workers']} loader worker" in out


def test_stages_follow_the_config_and_gpu_line_is_optional(tiny_synthetic_root, tmp_path, capsys):
    """Another trim and no augmentation: the rows follow; no model, no GPU rate: no worker line."""
    path = tmp_path / "p.json"
    overrides = [*tiny_data_overrides(tiny_synthetic_root), *TINY_NET, "trim=uniform", "augment=none",
                 "bench.model=false", "bench.repeats=1", "bench.frames=2", "bench.clock=wall", f"bench.json={path}"]
    assert main(["bench", "pipeline", *overrides]) == 0
    out = capsys.readouterr().out
    r = json.loads(path.read_text())
    names = expected_stages(compose_bench(overrides))
    assert names == ["read", "FovFilter", "UniformTrim", "voxelise", "targets", "collate"]
    assert [s["name"] for s in r["stages"]] == names and list(printed_rows(out)) == [*names, "total"]
    assert r["frames"] == 2 and r["samples"] == 2 and r["model"] is None and r["workers"] == []
    assert r["stages"] == r["by_clock"]["wall"]["stages"]
    assert "loader worker" not in out


def test_timed_item_is_the_training_sample(tiny_synthetic_root):
    """The stage-by-stage run gives what the training loader's ``dataset[(epoch, index)]`` gives."""
    cfg = compose_bench([*tiny_data_overrides(tiny_synthetic_root), *TINY_NET, "label_crop=true"])
    ds = build_dataset(cfg, "train", train=True)
    for key in ((0, 1), (3, 2)):
        item, times = timed_item(ds, key, flat_stages(ds.stages))
        ref = ds[key]
        assert torch.equal(item.voxels.features, ref.voxels.features) and torch.equal(item.sample.image, ref.sample.image)
        assert torch.equal(item.targets.heatmap, ref.targets.heatmap)
        assert len(times) == len(flat_stages(ds.stages)) + 3


def test_bad_options_stop_with_one_line(tiny_synthetic_root, capsys):
    base = [*tiny_data_overrides(tiny_synthetic_root), *TINY_NET, "bench.model=false"]
    for bad, named in (("bench.clock=sundial", "bench.clock must be one of cpu, wall"),
                       ("bench.frames=0", "bench.frames must be a positive integer"),
                       ("bench.gpu_samples_per_s=-3", "bench.gpu_samples_per_s must be a positive number")):
        assert main(["bench", "pipeline", *base, bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and named in err and "\n" not in err


def test_bench_pipeline_counts_every_real_kitti_frame(kitti_root, tmp_path, capsys):
    """On the real KITTI frames (RAGNO_REAL_DATA): every frame found under training/velodyne is timed."""
    split = all_kitti_frames_split(kitti_root, tmp_path)
    found = len(list((kitti_root / "training" / "velodyne").glob("*.bin")))
    path = tmp_path / "kitti.json"
    assert main(["bench", "pipeline", "data=kitti", f"data.root={kitti_root}", f"split={split}", "model=cam_few",
                 "scale=cpu", "bench.repeats=1", "bench.max_frames=1000", "bench.model=false", f"bench.json={path}"]) == 0
    out = capsys.readouterr().out
    r = json.loads(path.read_text())
    assert r["data"] == "kitti" and r["split_frames"] == r["frames"] == r["samples"] == found
    assert r["reader"] == "KittiReader" and r["total"]["per_sample_s"] > 0
    assert f"{found} of {found} frames" in out
