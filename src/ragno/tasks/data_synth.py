"""``ragno data synth``: write simulated street scenes as a KITTI or nuScenes dataset (resumable)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from ragno.data.synthetic.cache import FORMATS, SynthReport, make_sim_config, make_writer, synthesize
from ragno.errors import ConfigError
from ragno.runtime.console import wide_console


def run(cfg: DictConfig) -> SynthReport:
    """Entry point of ``ragno data synth``: ``out``, ``format``, ``frames``, ``sensor``, ``seed``,
    ``val_fraction``, ``workers``, ``sim`` (other simulator fields) and the format's own options
    (``nuscenes.version``, ``nuscenes.frames_per_scene``)."""
    fmt = str(cfg.format)
    if fmt not in FORMATS:
        raise ConfigError(f"format={fmt!r} must be one of {list(FORMATS)}")
    frames = int(cfg.frames)
    if frames < 1:
        raise ConfigError(f"frames={frames} must be >= 1")
    sim = OmegaConf.to_container(cfg.sim, resolve=True) if cfg.get("sim") else {}
    config = make_sim_config(fmt, cfg.get("sensor"), int(cfg.seed), sim)
    options = OmegaConf.to_container(cfg[fmt], resolve=True) if cfg.get(fmt) else {}
    writer = make_writer(fmt, Path(str(cfg.out)).expanduser(), config, options)
    report = synthesize(writer, config, frames, float(cfg.val_fraction), int(cfg.workers), progress=True)
    console = wide_console()
    rate = f" ({report.frames_per_second:.2f} frames/s with {report.workers} worker(s))" if report.written else ""
    console.print(
        f"{fmt} dataset {report.root.resolve()}: {report.frames} frames, {report.written} written, "
        f"{report.reused} already there{rate}; sensor {config.sensor}, seed {config.seed}, fingerprint {report.fingerprint}"
    )
    return report
