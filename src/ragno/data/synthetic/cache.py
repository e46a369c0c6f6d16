"""Synthetic datasets on disk, made on demand: resumable generation and the ``data=synthetic`` reader.

A dataset folder holds ``ragno_synth.json`` (format, generator config and their fingerprint) next to
the KITTI or nuScenes layout written by ``write_kitti.KittiWriter`` / ``write_nuscenes.NuScenesWriter``.
``synthesize`` fills it frame by frame; these rules make a killed run safe to continue:

* every file is written under a temporary name (``<name>.<pid>.ragno-tmp``) and renamed into place,
  so a file that exists is complete;
* a frame counts as done only when all its files exist, and its writer writes the frame's marker
  file last (KITTI: the label file; nuScenes: the frame's table fragment);
* on start, temporary files left by a killed run are removed; frames not done are written again,
  all their files; done frames are not touched;
* what is assembled from all frames (ImageSets, nuScenes tables) is written at the end of every run;
* one process at a time: an exclusive lock on ``.ragno_synth/lock``; a second process waits, then
  finds the frames done;
* a folder made with another config (another fingerprint) is refused, as is a non-empty folder
  that is not a synthetic dataset. The number of frames and ``val_fraction`` are not part of the
  fingerprint: asking for more frames extends a dataset, and the splits are rewritten.

``SyntheticKitti`` is the ``data=synthetic`` reader: a ``KittiReader`` over
``ROOT/<fingerprint>``, generated there on first use and reused afterwards.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import logging
import multiprocessing
import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Protocol, Sequence

from omegaconf import DictConfig, OmegaConf
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from ragno.data.kitti import KittiReader
from ragno.data.synthetic.files import STATE_DIR, remove_temporaries, split_frames, write_text_if_changed
from ragno.data.synthetic.frame import simulate_frame
from ragno.data.synthetic.lidar import make_sensor
from ragno.data.synthetic.records import GENERATOR_VERSION, SimConfig, SimFrame
from ragno.data.synthetic.write_kitti import KittiWriter
from ragno.data.synthetic.write_nuscenes import NuScenesWriter
from ragno.errors import ConfigError, DataError
from ragno.structures import CLASSES

log = logging.getLogger(__name__)

#: Bumped whenever the writers' output for a given frame changes (part of the fingerprint).
WRITER_VERSION = 1
MANIFEST = "ragno_synth.json"
FORMATS = ("kitti", "nuscenes")
#: A worker process starts in ~3 s (a fresh interpreter importing torch), the time of ~6 frames: fewer
#: frames than this per worker are simulated in this process.
MIN_FRAMES_PER_WORKER = 8
#: The LiDAR preset of each format when ``sensor`` is not given (the datasets' own sensors).
DEFAULT_SENSOR = {"kitti": "hdl64", "nuscenes": "hdl32"}


class FrameWriter(Protocol):
    """What ``synthesize`` needs of a dataset writer (KittiWriter, NuScenesWriter)."""

    format: str
    root: Path

    def options(self) -> dict[str, Any]:
        """The writer's options that change its output (part of the fingerprint)."""
        ...

    def frame_done(self, index: int) -> bool:
        """All files of frame ``index`` exist."""
        ...

    def write_frame(self, frame: SimFrame) -> None:
        """Write every file of one frame, atomically, its marker file last."""
        ...

    def finish(self, frames: int, val_fraction: float) -> None:
        """Write what is assembled from frames ``0 .. frames - 1`` (splits, tables)."""
        ...


def make_writer(fmt: str, root: str | Path, config: SimConfig, options: Mapping[str, Any] | None = None) -> FrameWriter:
    """The writer of ``fmt`` ("kitti" or "nuscenes") into ``root``; ``options`` go to its constructor."""
    options = dict(options or {})
    try:
        if fmt == "kitti":
            return KittiWriter(Path(root), config, **options)
        if fmt == "nuscenes":
            return NuScenesWriter(Path(root), config, **options)
    except TypeError as e:
        raise ConfigError(f"format={fmt}: bad writer option ({e})") from None
    raise ConfigError(f"format={fmt!r} must be one of {list(FORMATS)}")


def make_sim_config(fmt: str, sensor: str | None, seed: int, sim: Mapping[str, Any] | None = None) -> SimConfig:
    """The simulator config of a dataset: ``format`` picks the cameras (one KITTI camera or six
    nuScenes ones) and the default sensor; ``sim`` sets any other ``SimConfig`` field (``None``
    values leave the simulator's default).

    Raises:
        ConfigError: unknown format or ``sim`` key, or a value ``SimConfig`` refuses (its message names the field).
    """
    if fmt not in FORMATS:
        raise ConfigError(f"format={fmt!r} must be one of {list(FORMATS)}")
    fields = {f.name for f in dataclasses.fields(SimConfig)}
    if isinstance(sim, DictConfig):
        sim = OmegaConf.to_container(sim, resolve=True)
    extra = {k: v for k, v in dict(sim or {}).items() if v is not None}  # None: the simulator's default
    for key in ("seed", "sensor", "cameras"):
        if key in extra:
            raise ConfigError(f"sim.{key}: set it with the '{'format' if key == 'cameras' else key}' option instead")
    unknown = sorted(set(extra) - fields)
    if unknown:
        raise ConfigError(f"sim: unknown simulator option(s) {unknown}; known: {sorted(fields - {'seed', 'sensor', 'cameras'})}")
    extra = {k: tuple(v) if isinstance(v, list) else v for k, v in extra.items()}  # SimConfig's fields are tuples
    return SimConfig(seed=int(seed), sensor=sensor or DEFAULT_SENSOR[fmt], cameras="kitti" if fmt == "kitti" else "nuscenes", **extra)


def dataset_fingerprint(config: SimConfig, fmt: str, options: Mapping[str, Any]) -> str:
    """16 hex digits that change with the simulator config, the format, its options and the writer version."""
    text = json.dumps(
        {"sim": config.fingerprint(), "format": fmt, "options": dict(options), "writer": WRITER_VERSION},
        sort_keys=True,
        default=list,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _manifest(writer: FrameWriter, config: SimConfig, frames: int, val_fraction: float, complete: bool) -> dict[str, Any]:
    sim = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    return {
        "ragno_synth": WRITER_VERSION,
        "generator_version": GENERATOR_VERSION,
        "fingerprint": dataset_fingerprint(config, writer.format, writer.options()),
        "format": writer.format,
        "options": writer.options(),
        "sim": json.loads(json.dumps(sim, default=list)),
        "frames": frames,
        "val_fraction": val_fraction,
        "complete": complete,
    }


def _read_json(path: Path) -> Any:
    """The JSON value in ``path``, or None when the file is missing or not valid JSON."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _check_folder(root: Path, expected: dict[str, Any]) -> None:
    """Refuse a folder that holds another config's dataset, or anything that is not a synthetic dataset."""
    path = root / MANIFEST
    if not path.is_file():
        foreign = [p.name for p in root.iterdir() if p.name != STATE_DIR]
        if foreign:
            raise DataError(
                f"{root}: folder is not empty and has no {MANIFEST} (not a ragno synthetic dataset): "
                f"found {sorted(foreign)[:5]}; choose an empty or new out= folder"
            )
        return
    try:
        found = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not valid JSON ({e}); delete the folder to start again") from None
    if found.get("fingerprint") == expected["fingerprint"]:
        return
    diffs = []
    for key in ("format", "options", "ragno_synth", "generator_version"):
        if found.get(key) != expected[key]:
            diffs.append(f"{key} {found.get(key)!r} != {expected[key]!r}")
    sim_found = found.get("sim", {})
    for key, value in expected["sim"].items():
        if sim_found.get(key) != value:
            diffs.append(f"sim.{key} {sim_found.get(key)!r} != {value!r}")
    raise DataError(
        f"{path}: the folder holds a synthetic dataset made with a different config "
        f"({'; '.join(diffs) or 'fingerprint differs'}); use another out= folder or delete this one"
    )


@contextlib.contextmanager
def dataset_lock(root: Path) -> Iterator[None]:
    """Hold the exclusive lock of the dataset folder ``root`` (created if needed); waits for another holder."""
    state = root / STATE_DIR
    state.mkdir(parents=True, exist_ok=True)
    with open(state / "lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@dataclass(frozen=True)
class SynthReport:
    """What one ``synthesize`` run did.

    Attributes:
        root: the dataset folder. fingerprint: its config fingerprint.
        frames: frames in the dataset's splits. written: frames simulated and written by this run.
        reused: frames found done. seconds: wall time of the simulation and writing (s).
        workers: processes that simulated frames.
    """

    root: Path
    fingerprint: str
    frames: int
    written: int
    reused: int
    seconds: float
    workers: int

    @property
    def frames_per_second(self) -> float:
        """Written frames per second of wall time (all workers together)."""
        return self.written / self.seconds if self.seconds > 0 else float("nan")


def _simulate_and_write(writer: FrameWriter, config: SimConfig, index: int) -> int:
    writer.write_frame(simulate_frame(config, index))
    return index


def _progress(enabled: bool) -> Progress:
    return Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        disable=not enabled,
    )


def _run_frames(writer: FrameWriter, config: SimConfig, todo: Sequence[int], frames: int, workers: int, progress: bool) -> None:
    """Simulate and write the frames ``todo`` in this process (workers <= 1) or in a process pool."""
    with _progress(progress) as bar:
        task = bar.add_task(f"synthetic {writer.format} frames", total=frames, completed=frames - len(todo))
        if workers <= 1 or len(todo) <= 1:
            for i in todo:
                _simulate_and_write(writer, config, i)
                bar.advance(task)
            return
        # spawn: a clean interpreter per worker (fork after torch / Hydra threads is unsafe)
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
        try:
            pending = {pool.submit(_simulate_and_write, writer, config, i) for i in todo}
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    fut.result()  # re-raise a worker's error here
                    bar.advance(task)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _synthesize_locked(
    writer: FrameWriter, config: SimConfig, frames: int, val_fraction: float, workers: int, progress: bool
) -> SynthReport:
    root = writer.root
    if frames < 0:
        raise ConfigError(f"frames={frames} must be >= 0")
    split_frames(frames, val_fraction)  # checks val_fraction before any work
    expected = _manifest(writer, config, frames, val_fraction, complete=False)
    _check_folder(root, expected)
    n_tmp = remove_temporaries(root)
    if n_tmp:
        log.info("%s: removed %d temporary file(s) of an interrupted run", root, n_tmp)
    done = _manifest(writer, config, frames, val_fraction, complete=True)
    todo = [i for i in range(frames) if not writer.frame_done(i)]
    if todo or _read_json(root / MANIFEST) != done:
        # marked incomplete until the frames, splits and tables of this request are all written
        write_text_if_changed(root / MANIFEST, json.dumps(expected, indent=2) + "\n")
    wanted = workers if workers > 0 else len(os.sched_getaffinity(0))
    n_workers = max(1, min(wanted, len(todo) // MIN_FRAMES_PER_WORKER))
    t0 = time.perf_counter()
    _run_frames(writer, config, todo, frames, n_workers, progress)
    seconds = time.perf_counter() - t0
    writer.finish(frames, val_fraction)
    write_text_if_changed(root / MANIFEST, json.dumps(done, indent=2) + "\n")
    return SynthReport(root, expected["fingerprint"], frames, len(todo), frames - len(todo), seconds, n_workers)


def synthesize(
    writer: FrameWriter,
    config: SimConfig,
    frames: int,
    val_fraction: float = 0.2,
    workers: int = 1,
    progress: bool = True,
) -> SynthReport:
    """Make ``writer.root`` hold frames ``0 .. frames - 1`` of ``config`` and their splits (module docstring).

    Args:
        writer: where and in which layout (``make_writer``).
        config: the simulator config (``make_sim_config``); frame i is ``simulate_frame(config, i)``.
        frames: number of frames. val_fraction: share of them in the val split.
        workers: processes that simulate frames; 0 = one per CPU core, 1 = this process (also used
            when there are fewer than ``MIN_FRAMES_PER_WORKER`` frames to write per worker).
        progress: show a progress bar.

    Raises:
        DataError: the folder holds another config's dataset or foreign files.
        ConfigError: a bad option.
    """
    if writer.root.is_dir():  # before the lock, which would leave its folder in a foreign directory
        _check_folder(writer.root, _manifest(writer, config, frames, val_fraction, complete=False))
    with dataset_lock(writer.root):
        return _synthesize_locked(writer, config, frames, val_fraction, workers, progress)


@contextlib.contextmanager
def cached_dataset(fmt: str, root: str | Path, config: SimConfig, frames: int, val_fraction: float, workers: int,
                   progress: bool, options: Mapping[str, Any] | None = None) -> Iterator[tuple[FrameWriter, SynthReport]]:
    """The dataset of ``config`` in ``root/<fingerprint>``, made or completed there (``synthesize``), and its
    writer, while holding the folder's lock: the caller reads the splits inside the block, as another process
    may rewrite them for its own size (the readers of ``data=synthetic`` and ``data=synthetic_nuscenes``)."""
    base = Path(root).expanduser()
    fingerprint = dataset_fingerprint(config, fmt, make_writer(fmt, base, config, options).options())
    writer = make_writer(fmt, base / fingerprint, config, options)
    with dataset_lock(writer.root):
        yield writer, _synthesize_locked(writer, config, int(frames), float(val_fraction), int(workers), progress)


class SyntheticKitti(KittiReader):
    """The ``data=synthetic`` reader: a ``KittiReader`` over a synthetic KITTI dataset in a cache folder.

    The dataset lives in ``ROOT/<fingerprint>`` (``dataset_fingerprint`` of the generator config), is
    generated there on first use (progress bar, resumable) and reused afterwards; another generator
    config gets another folder. ``frames`` and ``val_fraction`` are not part of the fingerprint: a
    larger ``frames`` extends the cached dataset.

    Args:
        root: cache folder (``~`` is expanded), e.g. ``$RAGNO_CACHE/synthetic``.
        split: "train", "val" or "trainval" (ImageSets of the generated dataset).
        frames: frames in train + val. val_fraction: share of the frames in val (the last ones).
        sensor: LiDAR preset ("hdl64", "hdl32", "vlp16"). seed: base seed of the scenes.
        sim: other ``SimConfig`` fields (image size, object counts, elevation table, ...).
        workers: generation processes (0 = one per core). progress: show a progress bar while generating.
        classes, class_map, layer_method: as ``KittiReader``.
        camera: must be "image_2" (the only camera written).
        num_layers: the sensor's lasers; ``None`` takes them from the preset, a value must agree with it.

    Raises:
        ConfigError: a bad option.
        DataError: a cache folder holding something else (see ``synthesize``).
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        frames: int = 250,
        val_fraction: float = 0.2,
        sensor: str = "hdl64",
        seed: int = 0,
        sim: Mapping[str, Any] | None = None,
        workers: int = 1,
        classes: Sequence[str] = CLASSES,
        class_map: Mapping[str, str] | None = None,
        camera: str = "image_2",
        layer_method: str = "auto",
        num_layers: int | None = None,
        progress: bool = True,
    ) -> None:

        if camera != "image_2":
            raise ConfigError(f"data.camera={camera!r}: the synthetic KITTI dataset has only the image_2 camera")
        config = make_sim_config("kitti", sensor, seed, sim)
        lasers = make_sensor(config).num_layers
        if num_layers is not None and int(num_layers) != lasers:
            raise ConfigError(
                f"data.num_layers={num_layers} but sensor {config.sensor!r} has {lasers} lasers: set data.num_layers={lasers}"
            )
        self.config = config
        with cached_dataset("kitti", root, config, frames, val_fraction, workers, progress) as (writer, self.report):
            self.fingerprint = self.report.fingerprint
            super().__init__(
                writer.root,
                split=split,
                classes=classes,
                class_map=class_map,
                camera=camera,
                layer_method=layer_method,
                num_layers=lasers,
            )
        if self.report.written:
            log.info(
                "synthetic cache %s: wrote %d frames in %.1f s (%.2f frames/s, %d worker(s))",
                writer.root,
                self.report.written,
                self.report.seconds,
                self.report.frames_per_second,
                self.report.workers,
            )
