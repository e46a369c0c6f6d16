"""The ``ragno`` console script: each subcommand is a Hydra app over the packaged configs.

    ragno data inspect data=kitti data.root=PATH [index=3] [out=DIR]
    ragno bench preprocess root=PATH

Everything after the subcommand goes to Hydra unchanged (overrides, ``--help``, ``--cfg job``,
``-m``, ``hydra.run.dir=...``).
"""

from __future__ import annotations

import importlib
import re
import sys
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from ragno.errors import RagnoError

CONFIG_MODULE = "ragno.conf"
CONFIG_PATH = f"pkg://{CONFIG_MODULE}"


@dataclass(frozen=True)
class Command:
    """A subcommand: its words, its primary config and the task function (``module:function``)."""

    words: tuple[str, ...]
    config: str
    task: str
    help: str


COMMANDS: tuple[Command, ...] = (
    Command(("train",), "train", "ragno.tasks.train:run",
            "train a preset (model=cam_few, 3d_all, ...); the default: synthetic data at CPU scale"),
    Command(("eval",), "eval", "ragno.tasks.evaluate:run",
            "BEV AP of checkpoints or result folders by number of test layers: table, JSON/CSV, figure"),
    Command(("predict",), "predict", "ragno.tasks.predict:run",
            "proposals per frame in KITTI label format and JSON; pictures with viz=true"),
    Command(("diagnose",), "diagnose", "ragno.tasks.diagnose:run",
            "a trained network against every object of a split: peaks, wrong classes, recall, (dx, dy, s) errors"),
    Command(("study",), "study", "ragno.tasks.study:run",
            "the paper's experiments end to end (datasets, trainings, evaluations, report); resumable"),
    Command(("data", "inspect"), "inspect", "ragno.tasks.data_inspect:run",
            "per-frame points, layers, voxels and objects of a split; PNG pictures with out=DIR"),
    Command(("data", "reduce"), "reduce", "ragno.tasks.data_reduce:run",
            "one KITTI-layout copy of a split per number of laser layers (for other detectors' own tools)"),
    Command(("data", "synth"), "synth", "ragno.tasks.data_synth:run",
            "simulated LiDAR + camera street scenes written as a KITTI or nuScenes dataset (resumable)"),
    Command(("bench", "preprocess"), "bench_preprocess", "ragno.bench.preprocess:run_from_config",
            "voxelisation speed on real KITTI scans, against spconv's PointToVoxel"),
    Command(("bench", "metric"), "bench_metric", "ragno.bench.metric:run_from_config",
            "seconds to evaluate KITTI-val-sized detections with the BEV AP metric"),
    Command(("bench", "model"), "bench_model", "ragno.bench.model:run_from_config",
            "parameters and time per sample of a preset (paper scale by default)"),
    Command(("bench", "synth"), "bench_synth", "ragno.bench.synth:run_from_config",
            "simulator speed: frames per second per core"),
    Command(("bench", "pipeline"), "bench_pipeline", "ragno.bench.pipeline:run_from_config",
            "training input pipeline: ms per sample by stage, samples/s per core, loader workers a trainer needs"),
)


def usage() -> str:
    lines = [
        "usage: ragno <command> [overrides ...] [--help] [--cfg job] [-m]",
        "",
        "R-AGNO-RPN LiDAR-camera region proposals. Commands:",
    ]
    width = max(len(" ".join(c.words)) for c in COMMANDS)
    for c in COMMANDS:
        lines.append(f"  {' '.join(c.words):<{width}}  {c.help}")
    lines += [
        "",
        "Each command takes Hydra overrides (key=value, group=choice); `ragno <command> --help`",
        "lists its config groups and options.",
    ]
    return "\n".join(lines)


def _load(task: str) -> Callable:
    module, _, fn = task.partition(":")
    return getattr(importlib.import_module(module), fn)


def missing_options(cfg, prefix: str = "") -> list[str]:
    """Dotted keys whose value is the mandatory marker ``???`` (interpolations are not resolved)."""
    from omegaconf import DictConfig, ListConfig, OmegaConf

    out = []
    keys = range(len(cfg)) if isinstance(cfg, ListConfig) else cfg.keys()
    for key in keys:
        name = f"{prefix}{key}"
        if OmegaConf.is_missing(cfg, key):
            out.append(name)
            continue
        child = cfg._get_node(key)
        if isinstance(child, (DictConfig, ListConfig)) and not OmegaConf.is_interpolation(cfg, key):
            out += missing_options(child, name + ".")
    return out


def composition_error(e: Exception) -> str:
    """Hydra's multi-line composition error as one line: its first line, then the choices it lists
    (a config group's options) or its other lines."""
    head, _, rest = str(e).partition("\n")
    options = re.findall(r"^\t(\S+)$", rest.split("Config search path")[0], flags=re.M)
    if options:
        return f"{head.strip()} (available: {', '.join(options)})"
    extra = [line.strip() for line in rest.splitlines() if line.strip() and not line.startswith("See https")]
    return head.strip() + (f" ({'; '.join(extra)})" if extra else "")


def check_overrides(config: str, args: Sequence[str]) -> str | None:
    """Compose ``config`` with the command line's overrides once, before Hydra runs the command: a bad
    override (an unknown key, a group choice that does not exist, a value that does not parse) is
    returned as a one-line message instead of Hydra's multi-line report. Command lines with flags
    (``-m`` sweeps, ``--cfg job``, ``--help``) are left to Hydra."""
    if any(a.startswith("-") for a in args):
        return None
    from hydra import compose, initialize_config_module
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        with initialize_config_module(CONFIG_MODULE, version_base="1.3"):
            cfg = compose(config, overrides=list(args), return_hydra_config=True)
            return wrong_types(cfg, args, lambda groups: compose(config, overrides=groups))
    except (HydraException, OmegaConfBaseException) as e:
        return composition_error(e)


# Keys whose default is a number but that also take words (Lightning's devices="auto" or "0,1").
NUMBER_OR_WORD = frozenset({"trainer.devices"})


def wrong_types(cfg, args: Sequence[str], compose_groups: Callable[[list[str]], Any]) -> str | None:
    """The first value override whose type the option cannot take, as a message, else None: a word
    for an option whose default is a number (``optim.lr=abc``), or a non-boolean for a boolean one.
    The defaults are those of the same group choices (``compose_groups(group_overrides)``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    overrides = OverridesParser.create().parse_overrides(list(args))
    groups = set(OmegaConf.to_container(cfg.hydra.runtime.choices).keys())
    group_args = [o.input_line for o in overrides if o.key_or_group in groups]
    checked = [o for o in overrides if o.key_or_group not in groups and not o.is_delete() and not o.key_or_group.startswith("hydra.")]
    if not checked:
        return None
    base = compose_groups(group_args)
    for o in checked:
        key = o.key_or_group
        default = OmegaConf.select(base, key, default=None, throw_on_missing=False)
        value = OmegaConf.select(cfg, key, default=None, throw_on_missing=False)
        if value is None or default is None or key in NUMBER_OR_WORD:
            continue
        if isinstance(default, bool) and not isinstance(value, bool):
            return f"{o.input_line}: {key} takes true or false (default {str(default).lower()})"
        if isinstance(default, (int, float)) and not isinstance(default, bool) and not isinstance(value, (int, float)):
            return f"{o.input_line}: {key} takes a number (default {default})"
    return None


def in_multirun() -> bool:
    """Whether this process runs a job of a Hydra multirun (``-m``)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def record_failure(message: str) -> None:
    """In a multirun job, ``failed.json`` in the job's directory: the sweep summary's "failed" and its reason."""
    import json
    from pathlib import Path

    from hydra.core.hydra_config import HydraConfig

    from ragno.data.io import write_text_atomic

    if not in_multirun():
        return
    out = HydraConfig.get().runtime.output_dir
    if out:
        write_text_atomic(Path(out) / "failed.json", json.dumps({"error": message}, indent=2) + "\n")


def objective(cfg: Any, result: Any) -> float | None:
    """What the task returns to Hydra: ``cfg.objective`` (e.g. ``val/mAP``) of a task that returns metrics, the
    value a sweeper such as Optuna optimises; None for the other tasks, or when the run has no such metric
    (no validation ran): then a warning names the metrics it has, and an Optuna trial counts as failed."""
    key = cfg.get("objective")
    if key is None or not isinstance(result, dict):
        return None
    if key not in result:
        print(f"warning: objective={key}: the run's final metrics have no such value (they have: {', '.join(sorted(result))})",
              file=sys.stderr)
        return None
    return float(result[key])


def run_hydra(config: str, task: Callable, args: Sequence[str], prog: str) -> int:
    """Run ``task(cfg)`` as a Hydra app with ``args`` as its command line."""
    import hydra
    from omegaconf import DictConfig

    status = {"rc": 0}

    @hydra.main(config_path=CONFIG_PATH, config_name=config, version_base="1.3")
    def app(cfg: DictConfig) -> float | None:
        missing = missing_options(cfg)
        if missing:
            given = " ".join(f"{k}=..." for k in missing)
            print(f"error: {prog}: required option(s) not set: {', '.join(missing)} (add {given})", file=sys.stderr)
            status["rc"] = 2
            return None
        try:
            return objective(cfg, task(cfg))
        except RagnoError as e:
            # A bad option, bad data or a bad checkpoint stops at the boundary with its own message, not a stack trace.
            print(f"{e.prefix}: {e}", file=sys.stderr)
            status["rc"] = e.exit_status
            record_failure(str(e))
            return None
        except Exception as e:
            if not in_multirun():
                raise
            # One job of a sweep: its traceback in its log and failed.json, and the sweep goes on (Hydra's
            # sweepers stop at a failed job before the summary; an Optuna trial returning None is a FAIL).
            import traceback

            traceback.print_exc()
            status["rc"] = 1
            record_failure(f"{type(e).__name__}: {e}")
            return None

    problem = check_overrides(config, args)
    if problem:
        print(f"error: {prog}: {problem}", file=sys.stderr)
        return 2
    saved = sys.argv
    sys.argv = [prog, *args]
    import logging

    from ragno.tasks import sweep

    logging.getLogger("alembic").setLevel(logging.WARNING)  # Optuna's storage imports it: "setup plugin ..." lines
    sweep.FAILED_JOBS.clear()
    try:
        app()
    finally:
        sys.argv = saved
    return status["rc"] or (1 if sweep.FAILED_JOBS else 0)


def main(argv: Sequence[str] | None = None) -> int:
    from ragno.runtime.malloc import tune_malloc

    tune_malloc()
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    for cmd in COMMANDS:
        n = len(cmd.words)
        if tuple(args[:n]) == cmd.words:
            return run_hydra(cmd.config, _load(cmd.task), args[n:], "ragno " + " ".join(cmd.words))
    print(f"ragno: unknown command {' '.join(args[:2])!r}\n", file=sys.stderr)
    print(usage(), file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
