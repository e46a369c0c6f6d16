"""The summary of a ``ragno train -m ...`` sweep: each job's overrides and final metrics in one file.

A Hydra ``Callback`` (registered in ``conf/train.yaml`` under ``hydra.callbacks``) that, when the
multirun ends, reads ``<job dir>/metrics.json`` and ``<job dir>/.hydra/overrides.yaml`` of every job
under the sweep directory and writes ``summary.json`` and ``summary.csv`` there (atomically), then
prints a Rich table. A job that failed (``failed.json``, written by ``ragno.cli``: its error) is listed
with status "failed" and the error, one without either file (killed, or still queued) as "missing":
never dropped. Either makes the sweep's ``ragno`` command exit with status 1 (``FAILED_JOBS``).

With an Optuna sweeper (``search=recipe``) the summary also holds the best trial: its overrides, value
and job directory (from the sweeper's ``optimization_results.yaml``), printed after the table.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf
from rich.table import Table

from ragno.data.io import write_text_atomic

SUMMARY_METRICS = ("val/mAP", "val/loss", "train/loss", "global_step")

FAILED_JOBS: list[str] = []  # the last summary's jobs that failed or are missing (the CLI's exit status)


def _finite(v: Any) -> Any:
    """JSON-safe value: NaN and infinities become ``None``."""
    return None if isinstance(v, float) and not math.isfinite(v) else v


def job_dirs(sweep_dir: Path) -> list[Path]:
    """Job directories of a sweep: those holding ``.hydra/overrides.yaml``, sorted by job number."""
    dirs = [p.parent.parent for p in sweep_dir.glob("**/.hydra/overrides.yaml")]

    def key(p: Path) -> tuple[int, str]:
        name = p.relative_to(sweep_dir).as_posix()
        return (int(name) if name.isdigit() else 1 << 30, name)

    return sorted(dirs, key=key)


def collect(sweep_dir: Path) -> list[dict[str, Any]]:
    """One row per job: ``{"job", "dir", "overrides", "status", "preset", "metrics"}``.

    ``overrides`` is the job's own override list (``["merge=max", ...]``), ``status`` "ok" when its
    metrics.json exists, else "missing" (``metrics`` empty then).
    """
    rows = []
    for d in job_dirs(sweep_dir):
        overrides = [str(o) for o in OmegaConf.load(d / ".hydra" / "overrides.yaml")]
        row: dict[str, Any] = {
            "job": d.relative_to(sweep_dir).as_posix(),
            "dir": str(d),
            "overrides": overrides,
            "status": "missing",
            "preset": None,
            "metrics": {},
        }
        mfile, ffile = d / "metrics.json", d / "failed.json"
        if ffile.is_file():
            row.update(status="failed", error=str(json.loads(ffile.read_text()).get("error", "")))
        elif mfile.is_file():
            data = json.loads(mfile.read_text())
            row.update(status="ok", preset=data.get("preset"), metrics={k: _finite(float(v)) for k, v in data.get("metrics", {}).items()})
        rows.append(row)
    return rows


def best_trial(sweep_dir: Path, rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The Optuna sweeper's best trial (``optimization_results.yaml``): {"overrides", "value", "job"}; None
    without that file (another sweeper) or for a multi-objective search (no single best)."""
    f = sweep_dir / "optimization_results.yaml"
    if not f.is_file():
        return None
    res = OmegaConf.to_container(OmegaConf.load(f), resolve=True)
    if "best_params" not in res:
        return None
    overrides = [f"{k}={v}" for k, v in res["best_params"].items()]
    job = next((r["job"] for r in rows if r["status"] == "ok" and set(overrides) <= set(r["overrides"])), None)
    return {"overrides": overrides, "value": _finite(float(res["best_value"])), "job": job}


def write_summary(sweep_dir: Path, rows: list[dict[str, Any]], best: dict[str, Any] | None = None) -> tuple[Path, Path]:
    """Write ``summary.json`` (the rows, and ``best``: an Optuna search's best trial) and ``summary.csv``
    (job, overrides, status, every metric)."""
    jpath, cpath = sweep_dir / "summary.json", sweep_dir / "summary.csv"
    summary: dict[str, Any] = {"sweep_dir": str(sweep_dir), "runs": rows}
    if best is not None:
        summary["best"] = best
    write_text_atomic(jpath, json.dumps(summary, indent=2, sort_keys=True) + "\n")
    names = sorted({k for r in rows for k in r["metrics"]})
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["job", "overrides", "status", "preset", *names])
    for r in rows:
        w.writerow(
            [
                r["job"],
                " ".join(r["overrides"]),
                r["status"],
                r["preset"] or "",
                *("" if r["metrics"].get(n) is None else r["metrics"][n] for n in names),
            ]
        )
    write_text_atomic(cpath, buf.getvalue())
    return jpath, cpath


def varying(rows: list[dict[str, Any]]) -> list[list[str]]:
    """Each row's overrides less those every job shares (what the sweep varies), in order."""
    common = set.intersection(*(set(r["overrides"]) for r in rows)) if len(rows) > 1 else set()
    return [[o for o in r["overrides"] if o not in common] for r in rows]


def short_override(override: str) -> str:
    """``key=value`` with a long float value (a sampled one: ``optim.lr=0.0020554062603827007``) shown to 4
    significant digits (``optim.lr=0.002055``); anything else unchanged. For the table only: the files keep
    every digit."""
    key, sep, value = override.partition("=")
    if not sep or len(value) <= 8:
        return override
    try:
        return f"{key}={float(value):.4g}"
    except ValueError:
        return override


def summary_table(rows: list[dict[str, Any]], title: str) -> Table:
    """A Rich table: job, the swept overrides, status and ``SUMMARY_METRICS`` (mAP in %)."""
    table = Table(title=title)
    for c in ("job", "overrides", "status", *SUMMARY_METRICS):
        table.add_column(c, justify="left" if c in ("job", "overrides", "status") else "right")
    for r, swept in zip(rows, varying(rows)):
        cells = []
        for m in SUMMARY_METRICS:
            v = r["metrics"].get(m)
            cells.append("-" if v is None else f"{100 * v:.2f}" if m == "val/mAP" else f"{v:.4g}")
        table.add_row(r["job"], " ".join(map(short_override, swept)), r["status"], *cells)
    return table


class SweepSummary(Callback):
    """Hydra callback: on multirun end, summarise every job of the sweep directory."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        if not sweep_dir.is_dir():
            return
        rows = collect(sweep_dir)
        best = best_trial(sweep_dir, rows)
        jpath, _ = write_summary(sweep_dir, rows, best)
        from ragno.runtime.console import wide_console

        console = wide_console()
        console.print(summary_table(rows, f"sweep: {len(rows)} runs"))
        bad = [r for r in rows if r["status"] != "ok"]
        FAILED_JOBS[:] = [r["job"] for r in bad]
        for r in bad:
            console.print(f"job {r['job']} {r['status']}: {r.get('error') or 'no metrics.json (killed or not run)'} ({r['dir']})",
                          soft_wrap=True)
        if best is not None:
            console.print(f"best trial: {' '.join(map(short_override, best['overrides']))}  {config.get('objective', 'objective')} = "
                          f"{best['value']:.4f}  (job {best['job']})", soft_wrap=True)
        console.print(f"summary: {jpath} (and summary.csv)")
