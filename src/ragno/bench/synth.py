"""``ragno bench synth``: speed of the scene simulator, frames per second per CPU core.

Each frame is simulated in full (scene, LiDAR scan, every camera image, labels) as the dataset
writers do. Time is CPU time of this process (``time.process_time``), so the rate is per core
whatever else the machine runs; NumPy's element-wise code is single-threaded. The target for an
HDL-64 frame with KITTI's camera is >= 2 frames per second per core (<= 0.5 s).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

from ragno.data.synthetic import SimConfig, simulate_frame
from ragno.errors import ConfigError

STAGES = ("scene", "lidar", "cameras", "labels")


def run(frames: int = 10, sensor: str = "hdl64", cameras: str = "kitti", seed: int = 0, **config: Any) -> dict:
    """Simulate ``frames`` frames and time them.

    Args:
        frames: frames to simulate (indices 0 .. frames-1), after one untimed warm-up frame.
        sensor: LiDAR preset. cameras: "kitti" (one 1242 x 375 camera) or "nuscenes" (six 1600 x 900).
        seed: scene seed. config: more ``SimConfig`` fields (image sizes, object counts ...).

    Returns:
        dict with ``frames``, ``sensor``, ``cameras``, ``points`` / ``pixels`` per frame (mean),
        ``cpu_s`` (per-frame CPU seconds: median, mean, max), ``stage_s`` (mean CPU seconds per
        stage), ``wall_s`` (mean), and ``fps_per_core`` = frames / total CPU seconds.
    """
    if frames < 1:
        raise ConfigError(f"frames must be >= 1, got {frames}")
    cfg = SimConfig(seed=seed, sensor=sensor, cameras=cameras, **config)
    simulate_frame(cfg, frames)  # warm-up: imports, cached pixel rays
    cpu, wall, points, pixels = [], [], [], []
    stages = {s: 0.0 for s in STAGES}
    for index in range(frames):
        t0, w0 = time.process_time(), time.perf_counter()
        frame = simulate_frame(cfg, index, stages)
        cpu.append(time.process_time() - t0)
        wall.append(time.perf_counter() - w0)
        points.append(len(frame.points))
        pixels.append(sum(v.image.shape[0] * v.image.shape[1] for v in frame.views))
    return {
        "frames": frames,
        "sensor": sensor,
        "cameras": cameras,
        "views": len(frame.views),
        "points": statistics.fmean(points),
        "pixels": statistics.fmean(pixels),
        "cpu_s": {"median": statistics.median(cpu), "mean": statistics.fmean(cpu), "max": max(cpu)},
        "stage_s": {s: v / frames for s, v in stages.items()},
        "wall_s": statistics.fmean(wall),
        "fps_per_core": frames / sum(cpu),
    }


def print_report(result: dict, console: Any = None) -> None:
    """Print ``run``'s result as a rich table."""
    from rich.table import Table

    from ragno.runtime.console import wide_console

    console = console or wide_console()
    table = Table(title=f"scene simulator: {result['sensor']} + {result['views']} {result['cameras']} camera(s), "
                        f"{result['frames']} frames, CPU seconds per frame")
    for col in ("points", "pixels", *STAGES, "total (median)", "max", "wall", "frames/s/core"):
        table.add_column(col, justify="right")
    st = result["stage_s"]
    table.add_row(f"{result['points']:.0f}", f"{result['pixels']:.0f}", *(f"{st[s]:.3f}" for s in STAGES),
                  f"{result['cpu_s']['median']:.3f}", f"{result['cpu_s']['max']:.3f}", f"{result['wall_s']:.3f}",
                  f"{result['fps_per_core']:.2f}", style="bold")
    console.print(table)
    target = "met" if result["fps_per_core"] >= 2 else "NOT met"
    if result["sensor"] == "hdl64" and result["cameras"] == "kitti":
        console.print(f"target >= 2 frames/s/core for hdl64 + KITTI camera: {target}")


def run_from_config(cfg: Any) -> dict:
    """The ``ragno bench synth`` task: ``cfg`` has ``frames``, ``sensor``, ``cameras``, ``seed``."""
    result = run(int(cfg.frames), str(cfg.sensor), str(cfg.cameras), int(cfg.seed))
    print_report(result)
    return result


def main(argv: list[str] | None = None) -> None:
    """``python -m ragno.bench.synth [--frames N] [--sensor hdl64] [--cameras kitti|nuscenes] [--seed S]``."""
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--sensor", default="hdl64")
    p.add_argument("--cameras", default="kitti", choices=("kitti", "nuscenes"))
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    print_report(run(a.frames, a.sensor, a.cameras, a.seed))


if __name__ == "__main__":
    main()
