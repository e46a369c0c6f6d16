"""``ragno predict``: the export geometry (ground, 2D boxes, camera frames), then end to end with a checkpoint
trained in the test: a label file and a picture per frame, label files that the KITTI reader reads back as
the same squares, JSON == label files == ``iter_proposals``, unlabelled KITTI ``testing/``, clear errors,
and every real KITTI frame."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import cv2
import pytest
import torch
from conftest import tiny_data_overrides
from hydra import compose, initialize_config_module

from ragno.cli import main
from ragno.compose.inference import iter_proposals, load_model, loader
from ragno.data.build import build_reader, build_voxelizer, eval_stages
from ragno.data.kitti import KittiReader, objects_to_boxes, parse_calib, parse_label_file
from ragno.data.nuscenes import NuScenesCalib
from ragno.data.pipeline import PipelineDataset
from ragno.data.trim import EvenLayers, EvenPoints
from ragno.errors import ConfigError, DataError
from ragno.evaluation.export import (
    GroundEstimate,
    camera_transform,
    class_heights,
    ground_under_squares,
    image_boxes,
    kitti_objects,
    proposal_cuboids,
)
from ragno.geometry import box_corners, project
from ragno.models.decode import Proposals
from ragno.pictures.viz import LEGEND_HEIGHT, PREDICT_PX_PER_M, TITLE_HEIGHT
from ragno.structures import Boxes, FrameInfo
from ragno.tasks.predict import predict_dataset

# ---------------------------------------------------------------- export geometry


def _props(center: list[list[float]], side: list[float], label: list[int], score: list[float] | None = None) -> Proposals:
    n = len(side)
    return Proposals(
        center=torch.tensor(center, dtype=torch.float32).reshape(n, 2),
        side=torch.tensor(side, dtype=torch.float32),
        score=torch.tensor(score if score is not None else [0.5] * n, dtype=torch.float32),
        label=torch.tensor(label, dtype=torch.long),
    )


def test_ground_is_a_low_quantile_of_the_points_in_each_square_else_the_fallback() -> None:
    # Square A (centre 10, 0, side 2) holds 21 points at z = -2.0, -1.9, ..., 0.0; square B (30, 5) holds 2 points.
    za = torch.linspace(-2.0, 0.0, 21)
    pts = torch.cat([
        torch.stack([torch.full((21,), 10.3), torch.full((21,), -0.4), za], 1),
        torch.tensor([[30.0, 5.0, -1.0], [30.2, 5.1, -1.2]]),
        torch.tensor([[11.5, 0.0, -9.0]]),  # just outside A (|dx| = 1.5 > 1): not counted
    ])
    g = ground_under_squares(pts, torch.tensor([[10.0, 0.0], [30.0, 5.0], [0.0, 0.0]]), torch.tensor([2.0, 1.0, 1.0]),
                             GroundEstimate(fallback_z=-1.73, quantile=0.1, min_points=3))
    assert g[0].item() == pytest.approx(-1.8)  # rank floor(0.1 * 20) = 2 of the sorted heights
    assert g[1].item() == pytest.approx(-1.73) and g[2].item() == pytest.approx(-1.73)  # 2 and 0 points: fallback
    g = ground_under_squares(pts, torch.tensor([[30.0, 5.0]]), torch.tensor([1.0]), GroundEstimate(quantile=0.0, min_points=2))
    assert g[0].item() == pytest.approx(-1.2)
    with pytest.raises(ConfigError, match="ground.quantile"):
        GroundEstimate(quantile=1.5)


def test_cuboids_stand_on_the_ground_with_the_class_height_and_square_footprint() -> None:
    heights = class_heights(("Car", "Pedestrian"), {"Car": 1.5, "Pedestrian": 1.8})
    pts = torch.stack([torch.full((5,), 10.0), torch.zeros(5), torch.tensor([-1.6, -1.5, -1.4, 0.0, 0.2])], 1)
    cub = proposal_cuboids(_props([[10.0, 0.0], [20.0, 3.0]], [4.0, 1.0], [0, 1]), pts, heights, GroundEstimate(-1.73, 0.0, 3))
    assert torch.allclose(cub.center, torch.tensor([[10.0, 0.0, -1.6 + 0.75], [20.0, 3.0, -1.73 + 0.9]]))
    assert torch.allclose(cub.size, torch.tensor([[4.0, 4.0, 1.5], [1.0, 1.0, 1.8]]))
    with pytest.raises(ConfigError, match="height has no entry for class\\(es\\) \\['Cyclist'\\]"):
        class_heights(("Car", "Cyclist"), {"Car": 1.5})


def _camera(width: int = 1000, height: int = 400, f: float = 500.0) -> torch.Tensor:
    """LiDAR -> pixels of a camera at the LiDAR origin looking along x (camera x = -y, y = -z, z = x)."""
    axes = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return K @ torch.cat([axes, torch.zeros(3, 1, dtype=torch.float64)], 1)


def test_image_boxes_project_the_corners_cut_at_the_near_plane_and_clip_to_the_image() -> None:
    P = _camera()
    boxes = Boxes.create(
        torch.tensor([[10.0, 0.0, 0.0], [0.5, 0.0, 0.0], [-5.0, 0.0, 0.0], [10.0, 40.0, 0.0]]),
        torch.tensor([[2.0, 2.0, 1.0], [2.0, 2.0, 1.0], [2.0, 2.0, 1.0], [2.0, 2.0, 1.0]]),
        torch.zeros(4), torch.zeros(4, dtype=torch.long),
    )
    b = image_boxes(boxes, P, (400, 1000))
    uv, _ = project(box_corners(boxes.center[:1], boxes.size[:1], boxes.yaw[:1])[0], P)
    assert torch.allclose(b[0], torch.cat([uv.amin(0), uv.amax(0)]), atol=1e-3)  # wholly in view: the corners' hull
    # Straddles the near plane (x from -0.5 to 1.5): reaches the image border on all sides.
    assert torch.allclose(b[1], torch.tensor([0.0, 0.0, 999.0, 399.0]))
    assert torch.equal(b[2], torch.zeros(4))  # wholly behind the camera
    assert b[3, 0] == 0.0 and b[3, 2] == 0.0  # far to the left: a zero-width box on the left border


def test_kitti_fields_from_a_nuscenes_camera_frame_and_unknown_calibrations() -> None:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    calib = NuScenesCalib(intrinsic=torch.eye(3, dtype=torch.float64), f_to_camera=T, f_to_global=T, lidar_to_f=T)
    info = FrameInfo(dataset="nuscenes", frame_id="tok/CAM_FRONT", calib=calib)
    assert torch.equal(camera_transform(info), T)
    cub = proposal_cuboids(_props([[12.0, 2.0]], [4.0], [0], [0.75]), torch.zeros(0, 4), torch.tensor([1.5]), GroundEstimate(-1.8))
    (obj,) = kitti_objects(cub.replace(box2d=torch.tensor([[1.0, 2.0, 3.0, 4.0]])), ("Car",), camera_transform(info))
    assert (obj.type, obj.truncated, obj.occluded, obj.score) == ("Car", -1.0, -1, pytest.approx(0.75))
    assert obj.location == pytest.approx((-2.0, 1.8, 12.0))  # bottom centre: camera y down, ground 1.8 m below
    assert (obj.h, obj.w, obj.l) == pytest.approx((1.5, 4.0, 4.0))
    assert obj.rotation_y == pytest.approx(0.0, abs=1e-6) and obj.alpha == pytest.approx(-math.atan2(-2.0, 12.0))
    with pytest.raises(DataError, match="waymo frame 7: .* calibration is dict"):
        camera_transform(FrameInfo(dataset="waymo", frame_id="7", calib={}))


# ---------------------------------------------------------------- end to end on the tiny synthetic dataset


def _predict(out: Path, *overrides: str) -> int:
    return main(["predict", *overrides, f"hydra.run.dir={out}"])


@pytest.fixture(scope="module")
def predicted(tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path_factory) -> Path:
    """The run directory of ``ragno predict viz=true`` on the tiny dataset's val split."""
    out = tmp_path_factory.mktemp("predict") / "run"
    assert _predict(out, f"ckpt={tiny_checkpoint}", *tiny_data_overrides(tiny_synthetic_root), "viz=true") == 0
    return out


def _config(tiny_synthetic_root: Path, tiny_checkpoint: Path, *overrides: str):
    with initialize_config_module("ragno.conf", version_base="1.3"):
        return compose("predict", overrides=[f"ckpt={tiny_checkpoint}", *tiny_data_overrides(tiny_synthetic_root), *overrides])


def _val_reader(tiny_synthetic_root: Path, tiny_checkpoint: Path) -> KittiReader:
    return build_reader(_config(tiny_synthetic_root, tiny_checkpoint), "val")


def _frames(out: Path, split: str = "val") -> dict:
    data = json.loads((out / "predictions" / f"{split}.json").read_text())
    return data, {f["frame_id"]: f for f in data["frames"]}


def test_files_for_every_frame_and_pictures_of_the_right_size(predicted: Path, tiny_synthetic_root: Path, tiny_checkpoint: Path) -> None:
    reader = _val_reader(tiny_synthetic_root, tiny_checkpoint)
    data, frames = _frames(predicted)
    assert reader.frame_ids and sorted(frames) == sorted(reader.frame_ids)
    assert (data["model"], data["split"], data["layers"], data["top_k"]) == ("Cam_few", "val", None, 20)
    assert Path(data["checkpoint"]) == tiny_checkpoint.resolve()
    for i, fid in enumerate(reader.frame_ids):
        assert (predicted / "predictions" / "val" / f"{fid}.txt").is_file()
        png = cv2.imread(str(predicted / "viz" / f"{fid}.png"))
        h, w = reader[i].image_hw
        width = round(50 * PREDICT_PX_PER_M)  # the grid's 50 m of y
        assert png.shape == (TITLE_HEIGHT + round(h * width / w) + width + LEGEND_HEIGHT, width, 3)
        assert png.std() > 10  # not a blank picture
        assert frames[fid]["has_labels"] is True and len(frames[fid]["proposals"]) == 20


def _kitti_view(src, root: Path, subset: str, split: str) -> Path:
    """A KITTI layout at ``root`` whose ``subset`` (training / testing) links to ``src``'s frames
    (velodyne, image_2, calib; no labels) with split file ``split``."""
    (root / "ImageSets").mkdir(parents=True)
    (root / "ImageSets" / f"{split}.txt").write_text("\n".join(src.frame_ids) + "\n")
    (root / subset).mkdir()
    for d in ("velodyne", "image_2", "calib"):
        os.symlink(src.subset_dir / d, root / subset / d)
    return root


def test_label_files_round_trip_through_the_kitti_reader(
    predicted: Path, tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path: Path
) -> None:
    """A KITTI folder whose label_2 are the predictions reads back as the same squares, scores and classes."""
    src = _val_reader(tiny_synthetic_root, tiny_checkpoint)
    root = _kitti_view(src, tmp_path / "kitti", "training", "val")
    os.symlink(predicted / "predictions" / "val", root / "training" / "label_2")
    back = KittiReader(root, split="val")
    _, frames = _frames(predicted)
    classes = ("Car", "Pedestrian", "Cyclist")
    for i, fid in enumerate(back.frame_ids):
        boxes = back[i].boxes
        props = frames[fid]["proposals"]
        assert len(boxes) == len(props) > 0
        want = torch.tensor([[*p["center"], p["z"], p["side"], p["height"], p["score"]] for p in props])
        got = torch.cat([boxes.center, boxes.size[:, [0, 2]], boxes.score[:, None]], 1)
        # Result files hold 4 decimals (location in the camera frame, dimensions); scores 9 digits.
        assert torch.allclose(got[:, :5], want[:, :5], atol=2e-4), (got - want).abs().amax(0)
        assert torch.allclose(boxes.size[:, 0], boxes.size[:, 1])  # l = w: a square
        assert torch.allclose(got[:, 5], want[:, 5], atol=1e-6)
        assert torch.allclose(boxes.yaw, torch.full_like(boxes.yaw, -math.pi / 2), atol=1e-6)  # rotation_y 0
        assert [classes[k] for k in boxes.label.tolist()] == [p["class"] for p in props]
        assert torch.isfinite(boxes.box2d).all()


def test_json_matches_the_label_files(predicted: Path) -> None:
    _, frames = _frames(predicted)
    for fid, frame in frames.items():
        objects = parse_label_file(predicted / "predictions" / "val" / f"{fid}.txt")
        assert len(objects) == len(frame["proposals"])
        for obj, p in zip(objects, frame["proposals"]):
            k = p["kitti"]
            assert (obj.type, obj.truncated, obj.occluded, obj.alpha, obj.rotation_y, obj.score) == (
                k["type"], k["truncated"], k["occluded"], k["alpha"], k["rotation_y"], k["score"]
            )
            assert list(obj.bbox) == k["bbox"] and [obj.h, obj.w, obj.l] == k["dimensions"] and list(obj.location) == k["location"]
            assert (obj.truncated, obj.occluded, obj.rotation_y) == (-1.0, -1, 0.0)
            assert obj.score == pytest.approx(p["score"], abs=5e-5)


def test_proposals_equal_iter_proposals_on_the_same_data(predicted: Path, tiny_synthetic_root: Path, tiny_checkpoint: Path) -> None:
    cfg = _config(tiny_synthetic_root, tiny_checkpoint)
    model = load_model(tiny_checkpoint)
    ds = PipelineDataset(build_reader(cfg, "val"), eval_stages(cfg, None), build_voxelizer(model.cfg), None, seed=0, train=False)
    _, frames = _frames(predicted)
    n = 0
    for items, _, props in iter_proposals(model, loader(ds)):
        for item, p in zip(items, props):
            rec = frames[item.sample.info.frame_id]["proposals"]
            want = torch.tensor([[*r["center"], r["side"], r["score"]] for r in rec])
            assert torch.allclose(torch.cat([p.center, p.side[:, None], p.score[:, None]], 1), want, atol=1e-4)
            assert [model.classes[k] for k in p.label.tolist()] == [r["class"] for r in rec]
            n += 1
    assert n == len(frames)


def test_unlabelled_kitti_testing_split(predicted: Path, tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path: Path) -> None:
    """The synthetic val frames as a KITTI testing/ set (no label_2): the same predictions, pictures without ground truth."""
    src = _val_reader(tiny_synthetic_root, tiny_checkpoint)
    root = _kitti_view(src, tmp_path / "kitti", "testing", "test")
    out = tmp_path / "run"
    assert _predict(out, f"ckpt={tiny_checkpoint}", "data=kitti", f"data.root={root}", "split=test",
                    "data.loader.num_workers=0", "viz=true") == 0
    data, frames = _frames(out, "test")
    _, labelled = _frames(predicted)
    assert data["split"] == "test" and sorted(frames) == sorted(src.frame_ids)
    for fid in src.frame_ids:
        assert frames[fid]["has_labels"] is False
        assert frames[fid]["proposals"] == labelled[fid]["proposals"]  # same frames, same network: same proposals
        assert len(parse_label_file(out / "predictions" / "test" / f"{fid}.txt")) == 20
        assert (out / "viz" / f"{fid}.png").is_file()
        # The pictures differ from the labelled run's only by the ground truth they draw.
        a = cv2.imread(str(out / "viz" / f"{fid}.png"))
        b = cv2.imread(str(predicted / "viz" / f"{fid}.png"))
        assert a.shape == b.shape and not (a == b).all()


def test_layers_top_k_and_min_score(tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path: Path) -> None:
    """layers=8 top_k=5 min_score=t: the 5 best of the 8-layer clouds (``EvenLayers``), those scoring t or more."""
    cfg = _config(tiny_synthetic_root, tiny_checkpoint)
    model = load_model(tiny_checkpoint)
    ds = PipelineDataset(build_reader(cfg, "val"), eval_stages(cfg, EvenLayers(8)), build_voxelizer(model.cfg), None, seed=0, train=False)
    direct = {it.sample.info.frame_id: p for items, _, props in iter_proposals(model, loader(ds), top_k=5) for it, p in zip(items, props)}
    scores = sorted({round(s, 6) for p in direct.values() for s in p.score.tolist()})
    m = len(scores) // 2
    cut = (scores[m - 1] + scores[m]) / 2  # between two written scores: rounding cannot move one across
    out = tmp_path / "run"
    assert _predict(out, f"ckpt={tiny_checkpoint}", *tiny_data_overrides(tiny_synthetic_root), "layers=8", "top_k=5",
                    f"min_score={cut}") == 0
    data, frames = _frames(out)
    assert (data["layers"], data["top_k"], data["min_score"]) == (8, 5, cut)
    kept = 0
    for fid, p in direct.items():
        assert len(p) == 5
        keep = p.score >= cut
        rec = frames[fid]["proposals"]
        want = torch.cat([p.center[keep], p.side[keep, None], p.score[keep, None]], 1)
        assert len(rec) == int(keep.sum())
        if rec:
            assert torch.allclose(torch.tensor([[*r["center"], r["side"], r["score"]] for r in rec]), want, atol=1e-4)
        kept += len(rec)
    assert 0 < kept < 5 * len(direct)


def test_bad_input_is_an_error_with_exit_code_2(tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    data = tiny_data_overrides(tiny_synthetic_root)
    assert _predict(tmp_path / "a", f"ckpt={tmp_path / 'nope.ckpt'}", *data) == 2
    assert f"error: ckpt={tmp_path / 'nope.ckpt'}: no such file or directory" in capsys.readouterr().err
    assert _predict(tmp_path / "b", *data) == 2
    assert "required option(s) not set: ckpt" in capsys.readouterr().err
    assert _predict(tmp_path / "c", f"ckpt={tiny_checkpoint}", *data, "layers=65") == 2
    assert "error: layers=65 must be null or a number of layers in [1, 64]" in capsys.readouterr().err
    assert _predict(tmp_path / "d", f"ckpt={tiny_checkpoint}", *data, "split=nope") == 2
    err = capsys.readouterr().err  # KITTI-format data takes any ImageSets name: a missing one is its file, named
    assert "KITTI split file not found" in err and "split='nope'" in err and "nope.txt" in err
    assert _predict(tmp_path / "e", f"ckpt={tiny_checkpoint}", *data, "test_trim=bogus") == 2
    assert "error: test_trim must be layers, uniform or none, got 'bogus'" in capsys.readouterr().err
    assert not (tmp_path / "a" / "predictions").exists()


def test_test_trim_picks_the_test_time_stage(tiny_synthetic_root: Path, tiny_checkpoint: Path) -> None:
    model = load_model(tiny_checkpoint)
    for overrides, stage in ((["layers=8"], EvenLayers), (["layers=8", "test_trim=uniform"], EvenPoints)):
        ds = predict_dataset(_config(tiny_synthetic_root, tiny_checkpoint, *overrides), model)
        assert isinstance(ds.stages[-1], stage) and ds.stages[-1].num_kept == 8
        assert ds.targets is None
    assert len(predict_dataset(_config(tiny_synthetic_root, tiny_checkpoint, "test_trim=none", "layers=8"), model).stages) == 1


# ---------------------------------------------------------------- real KITTI


@pytest.mark.real_data
def test_every_real_kitti_frame(kitti_root: Path, tiny_checkpoint: Path, tmp_path: Path) -> None:
    """The tiny synthetic network on every frame under $RAGNO_REAL_DATA/kitti: a label file that reads back and a picture each."""
    from factories import all_kitti_frames_split

    split = all_kitti_frames_split(kitti_root, tmp_path)  # skips on a folder without training scans
    frames = sorted(Path(split).read_text().split())
    out = tmp_path / "run"
    rc = _predict(out, f"ckpt={tiny_checkpoint}", "data=kitti", f"data.root={kitti_root}", f"data.splits.val={split}",
                  "data.loader.num_workers=0", "viz=true")
    assert rc == 0
    _, recs = _frames(out)
    assert sorted(recs) == frames
    for fid in frames:
        objects = parse_label_file(out / "predictions" / "val" / f"{fid}.txt")
        assert len(objects) == len(recs[fid]["proposals"]) > 0
        img = cv2.imread(str(kitti_root / "training" / "image_2" / f"{fid}.png"))
        for o in objects:  # 2D boxes inside the image
            assert 0 <= o.bbox[0] <= o.bbox[2] <= img.shape[1] - 1 and 0 <= o.bbox[1] <= o.bbox[3] <= img.shape[0] - 1
        boxes, _ = objects_to_boxes(objects, parse_calib(kitti_root / "training" / "calib" / f"{fid}.txt"))
        want = torch.tensor([[*p["center"], p["side"]] for p in recs[fid]["proposals"]])
        assert torch.allclose(torch.cat([boxes.center[:, :2], boxes.size[:, :1]], 1), want, atol=0.015)
        assert cv2.imread(str(out / "viz" / f"{fid}.png")) is not None


def test_compile_without_channels_last_gives_the_eager_channels_last_proposals_and_reports_the_compile_time(
    predicted: Path, tiny_synthetic_root: Path, tiny_checkpoint: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "compiled"
    capsys.readouterr()
    assert _predict(out, f"ckpt={tiny_checkpoint}", *tiny_data_overrides(tiny_synthetic_root), "compile=true", "channels_last=false") == 0
    printed = capsys.readouterr().out
    assert "torch.compile: the first batch took" in printed and "of compiling" in printed
    _, eager = _frames(predicted)
    _, compiled = _frames(out)
    assert compiled.keys() == eager.keys()
    for frame, record in eager.items():
        rec, got = record["proposals"], compiled[frame]["proposals"]
        # The same scores (fused kernels round differently): sorted, as near-equal scores of this
        # one-epoch model may swap places in the top k.
        want = torch.tensor(sorted(r["score"] for r in rec))
        have = torch.tensor(sorted(r["score"] for r in got))
        assert have.shape == want.shape and torch.allclose(have, want, atol=1e-4), frame
