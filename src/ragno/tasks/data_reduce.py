"""``ragno data reduce``: one KITTI-layout copy of a split per number of laser layers, for any detector.

For each count L of ``layers`` it writes ``out/layers_L/``: ``training/velodyne/<id>.bin`` of every frame of
the split with only the points of the L evenly spaced layers that ``ragno eval eval.layers=[L]`` keeps
(``ragno.data.trim.keep_even_layers`` of the layers the reader recovers: the same points for every frame
and every tool), in the original point order and float32 x 4 format, so that OpenPCDet's and
mmdetection3d's own data tools read them unchanged. ``trim=uniform`` keeps instead
``round(P x L / num_layers)`` of the P points, chosen with a generator seeded from the frame id (the
share ``eval.trim=uniform`` keeps; ragno eval draws it after the field-of-view filter, this over the whole
scan). ``image_2``, ``image_3``, ``calib``, ``label_2`` and ``ImageSets`` are symbolic links to the source
folders (``copy=true``: copies of the split's files).

nuScenes (``data=nuscenes``): ``out/layers_L/samples/LIDAR_TOP/*.pcd.bin`` of the split's keyframes keep
the rings of the kept layers (layer = 31 - ring, as the reader numbers them; float32 x 5 in the source's
order); the table folder, ``maps`` and the other ``samples/<channel>`` folders are links (or copies).
``sweeps`` are not written: a multi-sweep detector would read the full-resolution sweeps (the manifest
says so).

Each copy has ``ragno_reduce.json``: the source, the options and, per frame, the kept layers, how the
layers were recovered (scan order or elevation), the points read, kept and the non-finite rows dropped.
Files are written under a temporary name and renamed; a rerun skips the frames already written.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ragno.data.build import build_reader
from ragno.data.io import write_text_atomic
from ragno.data.kitti import KittiReader
from ragno.data.layers import layers_from_order, recover_layers, rows_are_plausible
from ragno.data.trim import frame_seed, keep_even_layers
from ragno.errors import ConfigError, DataError
from ragno.runtime.console import wide_console

MANIFEST = "ragno_reduce.json"
LINKED = ("image_2", "image_3", "calib", "label_2")


def layer_counts(value: Any, num_layers: int) -> list[int]:
    """``layers``: a list of layer counts, each in [1, num_layers].

    Raises:
        ConfigError: not a non-empty list of integers in range (naming ``layers``).
    """
    counts = OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value
    if isinstance(counts, int) and not isinstance(counts, bool):
        counts = [counts]
    if not isinstance(counts, list) or not counts or any(isinstance(v, bool) or not isinstance(v, int) for v in counts):
        raise ConfigError(f"layers={value}: a list of layer counts is needed, e.g. layers=[32,16,8]")
    bad = [v for v in counts if not 1 <= v <= num_layers]
    if bad:
        raise ConfigError(f"layers={counts}: {bad} outside 1..{num_layers} (data.num_layers)")
    return [int(v) for v in counts]


def _keep(layer: torch.Tensor, num_layers: int, num_kept: int, trim: str, frame_id: str) -> tuple[np.ndarray, list[int] | None]:
    """(which of the points with these layers the copy keeps, the kept layers or None for trim=uniform)."""
    if trim == "layers":
        kept = keep_even_layers(num_layers, num_kept)
        return torch.isin(layer, kept).numpy(), kept.tolist()
    n = int(layer.shape[0])
    g = torch.Generator().manual_seed(frame_seed(frame_id))
    keep = np.zeros(n, dtype=bool)
    keep[torch.randperm(n, generator=g)[: round(n * num_kept / num_layers)].numpy()] = True
    return keep, None


def reduce_points(raw: np.ndarray, num_layers: int, num_kept: int, trim: str, layer_method: str, frame_id: str
                  ) -> tuple[np.ndarray, dict[str, Any]]:
    """The rows of ``raw`` (float32 [N, 4], a scan as stored) that the reduced copy keeps, in their order,
    and the frame's manifest entry. Non-finite rows are dropped (the readers drop them too)."""
    finite = np.isfinite(raw).all(axis=1)
    rows = np.flatnonzero(finite)
    points = torch.from_numpy(np.ascontiguousarray(raw[finite]))
    layer = recover_layers(points, num_layers, layer_method)
    by_order = layer_method in ("auto", "order") and rows_are_plausible(points, layers_from_order(points), num_layers)
    entry: dict[str, Any] = {"points_read": int(raw.shape[0]), "nonfinite": int((~finite).sum()),
                             "layer_method": "order" if by_order else "elevation"}
    keep, entry["kept_layers"] = _keep(layer, num_layers, num_kept, trim, frame_id)
    out = raw[rows[keep]]
    entry["points_kept"] = int(out.shape[0])
    return out, entry


def _totals(frames: dict[str, Any]) -> dict[str, int]:
    """A copy's frame count and point counts summed over its manifest's frames."""
    e = list(frames.values())
    return {"frames": len(e), "points_read": sum(x["points_read"] for x in e), "points_kept": sum(x["points_kept"] for x in e),
            "nonfinite": sum(x["nonfinite"] for x in e), "by_elevation": sum(x["layer_method"] == "elevation" for x in e)}


def _read_raw(src: Path, fields: int, what: str) -> np.ndarray:
    """A float32 point file as stored, [N, fields], every row (non-finite ones too).

    Raises:
        DataError: a missing file or a size that is not a whole number of points (naming ``what``).
    """
    if not src.is_file():
        raise DataError(f"{src}: point file not found ({what})")
    if src.stat().st_size % (4 * fields):
        raise DataError(f"{src}: size {src.stat().st_size} bytes is not a multiple of {4 * fields} ({fields} float32 per point)")
    return np.fromfile(src, dtype=np.float32).reshape(-1, fields)


def _write_bytes_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def _link_or_copy(src: Path, dst: Path, copy: bool, frame_ids: Sequence[str] | None = None) -> None:
    """``dst`` as a symbolic link to ``src``, or with ``copy`` a folder of copies: of the files of
    ``frame_ids`` (any suffix) when given, else of every file.

    Raises:
        DataError: ``dst`` is a folder where a link is wanted, or a link where copies are (another run's).
    """
    if not copy:
        if dst.is_symlink():
            if dst.resolve() == src.resolve():
                return
            dst.unlink()
        elif dst.exists():
            raise DataError(f"{dst}: a folder, not a link to {src} (written with copy=true? use the same copy= or another out=)")
        dst.symlink_to(src.resolve(), target_is_directory=True)
        return
    if dst.is_symlink():
        raise DataError(f"{dst}: a link to {dst.resolve()} (written with copy=false? use the same copy= or another out=)")
    dst.mkdir(parents=True, exist_ok=True)
    wanted = set(frame_ids) if frame_ids is not None else None
    for f in sorted(src.iterdir()):
        if f.is_file() and (wanted is None or f.name.split(".")[0] in wanted) and not (dst / f.name).exists():
            tmp = dst / f".{f.name}.{os.getpid()}.tmp"
            shutil.copy2(f, tmp)
            tmp.replace(dst / f.name)


def reduce_split(reader: KittiReader, out: Path, counts: Sequence[int], trim: str, copy: bool, source: dict[str, Any]
                 ) -> dict[int, dict[str, Any]]:
    """Write one reduced copy per layer count (module docstring); returns each copy's manifest."""
    from rich.progress import Progress

    manifests: dict[int, dict[str, Any]] = {}
    subset = reader.subset_dir.name
    with Progress(console=wide_console(), transient=False) as progress:
        for count in counts:
            root = out / f"layers_{count}"
            velo = root / subset / "velodyne"
            velo.mkdir(parents=True, exist_ok=True)
            mfile = root / MANIFEST
            old = json.loads(mfile.read_text()) if mfile.is_file() else {}
            options = {"trim": trim, "layers": count, "num_layers": reader.num_layers, "split": str(reader.split_path),
                       "layer_method": reader.layer_method}
            if old and old.get("options") != options:
                raise DataError(f"{root}: written with other options {old.get('options')} (now {options}): use another out=")
            frames: dict[str, Any] = dict(old.get("frames", {}))
            manifest = {"source": source, "options": options, "frames": frames}
            task = progress.add_task(f"layers_{count}", total=len(reader.frame_ids))
            for i, fid in enumerate(reader.frame_ids):
                target = velo / f"{fid}.bin"
                if fid in frames and target.is_file():
                    progress.advance(task)
                    continue
                src = Path(reader.files(fid)["velodyne"])
                raw = _read_raw(src, 4, f"frame {fid} of {reader.split_path}")
                try:
                    kept, entry = reduce_points(raw, reader.num_layers, count, trim, reader.layer_method, fid)
                except DataError as e:
                    raise DataError(f"{src}: {e}") from None
                _write_bytes_atomic(target, np.ascontiguousarray(kept, dtype=np.float32).tobytes())
                frames[fid] = entry
                if i % 50 == 49:
                    write_text_atomic(mfile, json.dumps(manifest, indent=1) + "\n")
                progress.advance(task)
            for name in LINKED:
                src_dir = reader.subset_dir / name
                if src_dir.is_dir():
                    _link_or_copy(src_dir, root / subset / name, copy, reader.frame_ids)
            sets = reader.root / "ImageSets"
            if sets.is_dir():
                _link_or_copy(sets, root / "ImageSets", copy)
            manifest["totals"] = _totals(frames)
            write_text_atomic(mfile, json.dumps(manifest, indent=1) + "\n")
            manifests[count] = manifest
    return manifests


def reduce_ring_points(raw: np.ndarray, num_layers: int, num_kept: int, trim: str, frame_id: str
                       ) -> tuple[np.ndarray, dict[str, Any]]:
    """nuScenes: the rows of ``raw`` (float32 [N, 5], the 5th field the ring, 0 = lowest laser) that the
    reduced copy keeps, in their order, and the frame's manifest entry (layer = num_layers - 1 - ring)."""
    finite = np.isfinite(raw).all(axis=1)
    rows = np.flatnonzero(finite)
    ring = raw[finite, 4]
    if ((ring < 0) | (ring > num_layers - 1) | (ring != np.round(ring))).any():
        raise DataError(f"ring index (5th field) must be an integer in 0-{num_layers - 1}")
    layer = torch.from_numpy((num_layers - 1 - ring).astype(np.int64))
    entry: dict[str, Any] = {"points_read": int(raw.shape[0]), "nonfinite": int((~finite).sum()), "layer_method": "ring"}
    keep, entry["kept_layers"] = _keep(layer, num_layers, num_kept, trim, frame_id)
    out = raw[rows[keep]]
    entry["points_kept"] = int(out.shape[0])
    return out, entry


def reduce_nuscenes(reader: Any, out: Path, counts: Sequence[int], trim: str, copy: bool, source: dict[str, Any]
                    ) -> dict[int, dict[str, Any]]:
    """The nuScenes copies (module docstring); returns each copy's manifest."""
    from ragno.data.nuscenes import LIDAR_CHANNEL, NUM_LAYERS

    root = Path(reader.root)
    files = reader.lidar_files()
    manifests: dict[int, dict[str, Any]] = {}
    for count in counts:
        dst = out / f"layers_{count}"
        mfile = dst / MANIFEST
        old = json.loads(mfile.read_text()) if mfile.is_file() else {}
        options = {"trim": trim, "layers": count, "num_layers": NUM_LAYERS, "version": reader.version,
                   "keyframes": len(files)}
        if old and old.get("options") != options:
            raise DataError(f"{dst}: written with other options {old.get('options')} (now {options}): use another out=")
        frames: dict[str, Any] = dict(old.get("frames", {}))
        manifest = {"source": source, "options": options, "frames": frames,
                    "not_written": ["sweeps (multi-sweep detectors would read full-resolution sweeps)"]}
        for tok, src in files:
            rel = src.resolve().relative_to(root.resolve())
            target = dst / rel
            if tok in frames and target.is_file():
                continue
            raw = _read_raw(src, 5, f"keyframe {tok}")
            try:
                kept, entry = reduce_ring_points(raw, NUM_LAYERS, count, trim, tok)
            except DataError as e:
                raise DataError(f"{src}: {e}") from None
            target.parent.mkdir(parents=True, exist_ok=True)
            _write_bytes_atomic(target, np.ascontiguousarray(kept, dtype=np.float32).tobytes())
            entry["file"] = str(rel)
            frames[tok] = entry
        _link_or_copy(root / reader.version, dst / reader.version, copy)
        for extra in ("maps",):
            if (root / extra).is_dir():
                _link_or_copy(root / extra, dst / extra, copy)
        for channel in sorted(p for p in (root / "samples").iterdir() if p.is_dir() and p.name != LIDAR_CHANNEL):
            _link_or_copy(channel, dst / "samples" / channel.name, copy)
        manifest["totals"] = _totals(frames)
        write_text_atomic(mfile, json.dumps(manifest, indent=1) + "\n")
        manifests[count] = manifest
    return manifests


def run(cfg: DictConfig) -> dict[int, dict[str, Any]]:
    """Entry point of ``ragno data reduce`` (module docstring)."""
    from hydra.core.hydra_config import HydraConfig
    from rich.table import Table

    # trim is the training-trim config group (its choice names the variant; its options are unused here)
    trim = str(HydraConfig.get().runtime.choices.get("trim"))
    if trim not in ("layers", "uniform"):
        raise ConfigError(f"trim={trim}: ragno data reduce writes trim=layers or trim=uniform copies")
    from ragno.data.nuscenes import NuScenesReader

    reader = build_reader(cfg, str(cfg.split))
    nuscenes = isinstance(reader, NuScenesReader)
    if not nuscenes and not isinstance(reader, KittiReader):
        raise ConfigError(f"data={cfg.data.name}: ragno data reduce reads KITTI-layout or nuScenes data, got {type(reader).__name__}")
    num_layers = int(cfg.data.get("num_layers", 32)) if nuscenes else reader.num_layers
    counts = layer_counts(cfg.layers, num_layers)
    out = Path(str(cfg.out)).expanduser()
    src_root = Path(reader.root).resolve()
    if out.resolve() == src_root or src_root in out.resolve().parents:
        raise ConfigError(f"out={out}: inside the source dataset {reader.root}; choose a folder outside it")
    copy = bool(cfg["copy"])  # cfg.copy would be DictConfig.copy
    if nuscenes:
        manifests = reduce_nuscenes(reader, out, counts, trim, copy, {"root": str(src_root), "version": reader.version})
        what = f"{len(reader.lidar_files())} keyframes of split {cfg.split}"
    else:
        manifests = reduce_split(reader, out, counts, trim, copy, {"root": str(src_root), "subset": reader.subset_dir.name})
        what = f"{len(reader.frame_ids)} frames of {reader.split_path.name}"
    table = Table(title=f"ragno data reduce: {what}, trim={trim}")
    for c in ("copy", "frames", "points kept", "share", "non-finite dropped", "layers by elevation"):
        table.add_column(c, justify="left" if c == "copy" else "right")
    for count, m in manifests.items():
        t = m["totals"]
        share = t["points_kept"] / max(t["points_read"], 1)
        table.add_row(str(out / f"layers_{count}"), str(t["frames"]), f"{t['points_kept']:,}", f"{100 * share:.1f} %",
                      str(t["nonfinite"]), str(t["by_elevation"]))
    wide_console().print(table)
    return manifests
