"""``ragno bench preprocess``: voxelisation time per real KITTI scan on CPU threads.

Every scan under ``ROOT/training/velodyne`` (the full 360-degree cloud cropped to the search space,
not only the camera's field of view) goes through, in turn within each repeat so that machine load
hits all alike:

* ``ours``: ``ragno.data.voxelize.voxelize`` (NDT features, main points and their pixels);
* ``ours_group``: the same with ``max_group=32`` raw points per voxel (PointPillars' input);
* ``spconv_tight`` / ``spconv_bound``: spconv's CPU ``PointToVoxel.generate_voxel_with_id`` with
  32 points per voxel, ``max_num_voxels`` = the scan's exact voxel count (the most favourable
  setting, which needs that count in advance) or = its number of points (the bound a user must
  set to be sure to lose no voxel). Both are checked to lose no voxel and no point.

Times are the median over repeats per scan, then the median over scans.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any, Callable

import torch
from torch import Tensor

from ragno.data.grid import BEVGrid
from ragno.data.io import read_point_file
from ragno.data.voxelize import voxelize
from ragno.errors import ConfigError, DataError

GROUP = 32
#: z range given to spconv (m); it must enclose every point, which the benchmark checks.
SPCONV_Z = (-10.0, 10.0)
#: Projection used when a scan has no calib file: a pinhole camera at the LiDAR looking along x
#: (the time does not depend on the values).
NOMINAL_LIDAR_TO_IMAGE = torch.tensor(
    [[621.0, -720.0, 0.0, 0.0], [187.5, 0.0, -720.0, 0.0], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64
)


def _lidar_to_image(root: Path, frame: str) -> Tensor:
    calib = root / "training" / "calib" / f"{frame}.txt"
    if not calib.is_file():
        return NOMINAL_LIDAR_TO_IMAGE
    from ragno.data.kitti import parse_calib

    return parse_calib(calib).lidar_to_image("image_2")


def _median_ms(times: list[float]) -> float:
    return 1e3 * statistics.median(times)


def _spconv_generators(grid: BEVGrid, num_voxels: int, num_points: int) -> dict[str, Any]:
    from spconv.pytorch.utils import PointToVoxel

    z0, z1 = SPCONV_Z
    x1 = grid.x_range[0] + grid.nx * grid.cell
    y1 = grid.y_range[0] + grid.ny * grid.cell
    common = dict(
        vsize_xyz=[grid.cell, grid.cell, z1 - z0],
        coors_range_xyz=[grid.x_range[0], grid.y_range[0], z0, x1, y1, z1],
        num_point_features=4,
        max_num_points_per_voxel=GROUP,
    )
    return {
        "spconv_tight": PointToVoxel(max_num_voxels=num_voxels, **common),
        "spconv_bound": PointToVoxel(max_num_voxels=num_points, **common),
    }


def _check_spconv(name: str, gen: Any, points: Tensor, num_voxels: int, path: Path) -> None:
    voxels, _, _, point_voxel = gen.generate_voxel_with_id(points)
    if voxels.shape[0] != num_voxels or bool((point_voxel < 0).any()):
        raise RuntimeError(
            f"{path}: {name} kept {voxels.shape[0]} of {num_voxels} voxels and "
            f"{int((point_voxel >= 0).sum())} of {len(points)} points: its settings lose data"
        )


def run(root: str, threads: int = 1, repeats: int = 20, spconv: bool = True) -> dict:
    """Time the voxelisers on every KITTI scan under ``root``.

    Args:
        root: a KITTI root holding ``training/velodyne/*.bin`` (and ``training/calib``, optional).
        threads: ``torch.set_num_threads`` during the run (restored afterwards).
        repeats: timed calls per scan and method (after one warm-up call each).
        spconv: also time spconv's ``PointToVoxel`` (skipped, with the reason, if it cannot be
            imported).

    Returns:
        ``{"scans": [per-scan dict], "median_ms": {method: ms}, "ratio": {spconv method: ours / it},
        "spconv_error": str | None, "threads", "repeats", "torch", "spconv"}``; each scan dict has
        ``frame, points, in_space, voxels, dropped_group`` and ``<method>_ms``.

    Raises:
        DataError: no scans under ``root/training/velodyne``, or an unreadable scan.
    """
    if repeats < 1 or threads < 1:
        raise ConfigError(f"repeats and threads must be >= 1, got repeats={repeats} threads={threads}")
    root_path = Path(root)
    scans = sorted((root_path / "training" / "velodyne").glob("*.bin"))
    if not scans:
        raise DataError(f"{root_path / 'training' / 'velodyne'}: no KITTI scans (*.bin) found")
    spconv_error = spconv_version = None
    if spconv:
        try:
            import spconv as spconv_module  # noqa: F401
            from spconv.pytorch.utils import PointToVoxel  # noqa: F401

            spconv_version = getattr(spconv_module, "__version__", "?")
        except Exception as e:  # ImportError, or a broken binary build
            spconv_error = f"{type(e).__name__}: {e}"
    use_spconv = spconv and spconv_error is None

    grid = BEVGrid()
    saved_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    rows = []
    try:
        for path in scans:
            points, _ = read_point_file(path, 4)
            in_space = points[grid.inside(points)].contiguous()
            l2i = _lidar_to_image(root_path, path.stem)
            ref = voxelize(in_space, l2i, grid, GROUP)
            methods: dict[str, Callable[[], Any]] = {
                "ours": lambda: voxelize(in_space, l2i, grid),
                "ours_group": lambda: voxelize(in_space, l2i, grid, GROUP),
            }
            if use_spconv:
                for name, gen in _spconv_generators(grid, len(ref), len(in_space)).items():
                    _check_spconv(name, gen, in_space, len(ref), path)
                    methods[name] = lambda gen=gen: gen.generate_voxel_with_id(in_space)
            times: dict[str, list[float]] = {name: [] for name in methods}
            for fn in methods.values():
                fn()  # warm-up
            for _ in range(repeats):
                for name, fn in methods.items():
                    t0 = time.perf_counter()
                    fn()
                    times[name].append(time.perf_counter() - t0)
            row = dict(
                frame=path.stem,
                points=len(points),
                in_space=len(in_space),
                voxels=len(ref),
                outside=ref.num_outside,
                dropped_group=ref.num_dropped_group,
            )
            row.update({f"{name}_ms": _median_ms(t) for name, t in times.items()})
            rows.append(row)
    finally:
        torch.set_num_threads(saved_threads)

    names = ["ours", "ours_group"] + (["spconv_tight", "spconv_bound"] if use_spconv else [])
    median = {name: statistics.median(r[f"{name}_ms"] for r in rows) for name in names}
    ratio = {name: median["ours"] / median[name] for name in names if name.startswith("spconv")}
    ratio.update({f"{name}_group": median["ours_group"] / median[name] for name in names if name.startswith("spconv")})
    return dict(
        scans=rows,
        median_ms=median,
        ratio=ratio,
        spconv_error=spconv_error if spconv else "not requested",
        threads=threads,
        repeats=repeats,
        torch=torch.__version__,
        spconv=spconv_version,
    )


def print_report(result: dict, console: Any = None) -> None:
    """Print ``run``'s result as a rich table."""
    from rich.table import Table

    from ragno.runtime.console import wide_console

    console = console or wide_console()
    med = result["median_ms"]
    has_sp = "spconv_tight" in med
    table = Table(title=f"voxelisation, median ms per scan ({result['threads']} CPU thread(s), {result['repeats']} repeats)")
    for col in ("frame", "points", "in space", "voxels", "ours", f"ours g{GROUP}"):
        table.add_column(col, justify="right")
    if has_sp:
        for col in ("spconv V", "spconv P", "ours/V", "ours/P"):
            table.add_column(col, justify="right")
    for r in result["scans"]:
        cells = [r["frame"], str(r["points"]), str(r["in_space"]), str(r["voxels"]), f"{r['ours_ms']:.2f}", f"{r['ours_group_ms']:.2f}"]
        if has_sp:
            cells += [f"{r['spconv_tight_ms']:.2f}", f"{r['spconv_bound_ms']:.2f}",
                      f"{r['ours_ms'] / r['spconv_tight_ms']:.2f}", f"{r['ours_ms'] / r['spconv_bound_ms']:.2f}"]
        table.add_row(*cells)
    summary = ["median", "", "", "", f"{med['ours']:.2f}", f"{med['ours_group']:.2f}"]
    if has_sp:
        summary += [f"{med['spconv_tight']:.2f}", f"{med['spconv_bound']:.2f}",
                    f"{result['ratio']['spconv_tight']:.2f}", f"{result['ratio']['spconv_bound']:.2f}"]
    table.add_row(*summary, style="bold")
    console.print(table)
    if has_sp:
        console.print(
            f"ours: NDT features + main points + pixels (g{GROUP}: also {GROUP} raw points per voxel). "
            f"spconv {result['spconv']} PointToVoxel ({GROUP} points per voxel) with max_num_voxels = the "
            "scan's voxel count (V) or its point count (P); neither lost a voxel or a point. "
            f"ours g{GROUP} / spconv: {result['ratio']['spconv_tight_group']:.2f} (V), "
            f"{result['ratio']['spconv_bound_group']:.2f} (P). Target: ours / spconv <= 0.5."
        )
    else:
        console.print(f"spconv not timed: {result['spconv_error']}")


def run_from_config(cfg: Any) -> dict:
    """The ``ragno bench preprocess`` task: ``cfg`` has ``root``, ``threads``, ``repeats``, ``spconv``."""
    result = run(str(cfg.root), int(cfg.threads), int(cfg.repeats), bool(cfg.spconv))
    print_report(result)
    return result


def main(argv: list[str] | None = None) -> None:
    """``python -m ragno.bench.preprocess ROOT [--threads N] [--repeats N] [--no-spconv]``."""
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--no-spconv", action="store_true")
    a = p.parse_args(argv)
    print_report(run(a.root, a.threads, a.repeats, not a.no_spconv))


if __name__ == "__main__":
    main()
