"""Trained models from checkpoints, and proposals over a dataset (``ragno eval``, ``ragno predict``).

A checkpoint written by ``ragno train`` carries the run's resolved config (``checkpoint["ragno"]``,
see ``RPNModule.on_save_checkpoint``): the network is rebuilt from it, so a checkpoint needs no
config file beside it. Older checkpoints fall back on the run directory's ``.hydra/config.yaml``.

What comes from the checkpoint and what from the command: the network, its grid (``voxel``), its
classes and its training ``top_k`` come from the checkpoint; the data to run on (``data``) and the
test-time trim come from the command.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from torch.utils.data import DataLoader

from ragno.data.collate import collate
from ragno.data.grid import BEVGrid
from ragno.errors import CheckpointError, ConfigError, RagnoError
from ragno.models.decode import Proposals
from ragno.runtime.speed import CallTimes
from ragno.structures import Batch, ProcessedSample

#: Key of ragno's entry in a Lightning checkpoint.
CKPT_KEY = "ragno"
#: Config groups whose choice tells two models of one preset apart.
CHOICE_GROUPS = ("backbone", "encoder", "fusion", "merge", "trim")
#: Choice names of components whose configs carry no ``name`` (by their ``_target_`` class).
TARGET_NAMES = {"LayerTrim": "layers", "UniformTrim": "uniform", "NoTrim": "none"}


@dataclass
class TrainedModel:
    """A network rebuilt from a checkpoint, in eval mode.

    Attributes:
        module: the ``RPNModule`` (network + grid + classes + top_k).
        cfg: the training run's config.
        path: the checkpoint file.
        name: how tables and figures call it (the preset, e.g. ``Cam_few``; see ``model_names``).
    """

    module: Any
    cfg: DictConfig
    path: Path
    name: str

    @property
    def grid(self) -> BEVGrid:
        return self.module.grid

    @property
    def classes(self) -> tuple[str, ...]:
        return self.module.classes

    def choices(self) -> dict[str, str]:
        """The component choice of each group in ``CHOICE_GROUPS`` (``?`` when unnamed)."""
        out = {}
        for g in CHOICE_GROUPS:
            node = self.cfg.get(g)
            name = node.get("name") if isinstance(node, DictConfig) else None
            if name is None and isinstance(node, DictConfig):
                target = str(node.get("_target_", "?"))
                name = TARGET_NAMES.get(target.rsplit(".", 1)[-1], target.rsplit(".", 1)[-1])
            out[g] = str(name) if name is not None else "none"
        return out


def checkpoint_config(ckpt: dict, path: Path) -> DictConfig:
    """The training config stored in (or next to) a checkpoint.

    Raises:
        CheckpointError: neither the checkpoint nor its run directory has one.
    """
    entry = ckpt.get(CKPT_KEY)
    if isinstance(entry, dict) and "config" in entry:
        return OmegaConf.create(entry["config"])
    for run in (path.parent.parent, path.parent):
        cfg_file = run / ".hydra" / "config.yaml"
        if cfg_file.is_file():
            return OmegaConf.load(cfg_file)
    raise CheckpointError(f"{path}: the checkpoint has no ragno config and no .hydra/config.yaml was found in its run directory")


def read_checkpoint(path: Path, option: str = "ckpt") -> dict:
    """The contents of a Lightning checkpoint file (on the CPU).

    Raises:
        CheckpointError: missing or unreadable file, or not a Lightning checkpoint, naming ``option=path``.
    """
    if not path.is_file():
        raise CheckpointError(f"{option}={path}: no such checkpoint file")
    try:
        # A Lightning checkpoint holds loop and callback states besides tensors: not weights-only.
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unpickling error is a bad file for the user
        raise CheckpointError(f"{option}={path}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{option}={path}: not a Lightning checkpoint (no state_dict)")
    return ckpt


def init_weights(network: torch.nn.Module, spec: Any) -> Path:
    """Load the network weights of another run into ``network`` (``ragno train init=...``): fine-tuning.

    Only the network's tensors are taken (``model.*`` of the checkpoint's state_dict, e.g. the EMA
    average's where the run kept one); the optimiser, schedule, epoch and step start afresh.

    Args:
        network: the network the new config builds (``RPNModule.model``).
        spec: a checkpoint file or a run directory (its ``checkpoints/last.ckpt``).

    Returns:
        The checkpoint file read.

    Raises:
        ConfigError: ``spec`` names several checkpoints.
        CheckpointError: no checkpoint, or tensors that do not match the network: the first
            mismatched ones named with both shapes, and the missing / unexpected names.
    """
    paths = find_checkpoints(spec, "last")
    if len(paths) != 1:
        raise ConfigError(
            f"init={spec}: names {len(paths)} checkpoints ({', '.join(map(str, paths[:2]))}, ...); give one file or one run directory"
        )
    path = paths[0]
    state = read_checkpoint(path, "init")["state_dict"]
    theirs = {k.removeprefix("model."): v for k, v in state.items() if k.startswith("model.")}
    ours = network.state_dict()
    shape = lambda t: "x".join(map(str, t.shape)) or "scalar"  # noqa: E731
    wrong = [f"{k} is {shape(theirs[k])} there, {shape(v)} here" for k, v in ours.items() if k in theirs and theirs[k].shape != v.shape]
    missing = [k for k in ours if k not in theirs]
    extra = [k for k in theirs if k not in ours]
    if wrong or missing or extra:
        def some(items: list[str], n: int = 2) -> str:
            return "; ".join(items[:n]) + (f" (+{len(items) - n} more)" if len(items) > n else "")

        parts = [f"{some(wrong)}" if wrong else "", f"not there: {some(missing, 3)}" if missing else "",
                 f"not here: {some(extra, 3)}" if extra else ""]
        raise CheckpointError(f"init={path}: its network does not match this config's: {'; '.join(p for p in parts if p)}")
    network.load_state_dict(theirs)
    return path


def load_model(path: str | Path, device: str | torch.device = "cpu") -> TrainedModel:
    """Rebuild the network of a ``ragno train`` checkpoint and load its weights.

    Raises:
        CheckpointError: missing or unreadable file, a config the code cannot build, or weights that do not
            fit the network the config builds (a checkpoint from another ragno version or plugin set).
    """
    from ragno.compose.build import build_module

    path = Path(str(path)).expanduser()
    ckpt = read_checkpoint(path)
    cfg = checkpoint_config(ckpt, path)
    try:
        module = build_module(cfg)
    except RagnoError as e:  # a bad option or combination in the checkpoint's config
        raise CheckpointError(f"ckpt={path}: its config does not build with this code: {e}") from e
    except Exception as e:  # noqa: BLE001 - e.g. a plugin's _target_ that is not installed
        raise CheckpointError(f"ckpt={path}: its config does not build with this code ({type(e).__name__}: {e})") from e
    state = {k: v for k, v in ckpt["state_dict"].items() if not k.startswith("val_metric.")}
    try:
        result = module.load_state_dict(state, strict=False)
    except RuntimeError as e:  # tensors of other shapes
        shapes = [line.strip() for line in str(e).splitlines() if "size mismatch" in line]
        detail = "; ".join(shapes[:2]) + (f" (+{len(shapes) - 2} more)" if len(shapes) > 2 else "")
        raise CheckpointError(f"ckpt={path}: its weights do not match the network its config builds ({detail or e})") from e
    missing = [k for k in result.missing_keys if not k.startswith("val_metric.")]
    if missing or result.unexpected_keys:
        def some(keys: Sequence[str]) -> str:
            return ", ".join(keys[:4]) + (f" (+{len(keys) - 4} more)" if len(keys) > 4 else "")

        parts = ([f"missing {some(missing)}"] if missing else []) + (
            [f"unexpected {some(result.unexpected_keys)}"] if result.unexpected_keys else []
        )
        raise CheckpointError(f"ckpt={path}: its weights do not match the network its config builds ({'; '.join(parts)})")
    module.eval().to(device)
    return TrainedModel(module=module, cfg=cfg, path=path, name=str(cfg.get("preset", path.stem)))


def find_checkpoints(spec: Any, which: str = "last") -> list[Path]:
    """Checkpoint files named by ``ckpt=``: a file, a run directory, a sweep directory, or a list of these.

    A directory contributes ``checkpoints/<which>.ckpt`` of every run under it (``which``: "last" or
    "best"), in sorted path order.

    Raises:
        ConfigError: nothing given, or an unknown ``which``.
        CheckpointError: a path that does not exist, or a directory without checkpoints.
    """
    if which not in ("last", "best"):
        raise ConfigError(f"eval.checkpoint must be 'last' or 'best', got {which!r}")
    items = list(spec) if isinstance(spec, (list, tuple, ListConfig)) else [spec]
    if not items or any(i is None for i in items):
        raise ConfigError("ckpt= names no checkpoint (give a file, a run or sweep directory, or a list [a,b])")
    out: list[Path] = []
    for item in items:
        p = Path(str(item)).expanduser()
        if p.is_file():
            out.append(p)
        elif p.is_dir():
            found = sorted(p.glob(f"**/checkpoints/{which}.ckpt"))
            if not found:
                raise CheckpointError(f"ckpt={p}: no checkpoints/{which}.ckpt in this directory or below it")
            out += found
        else:
            raise CheckpointError(f"ckpt={p}: no such file or directory")
    return out


def model_names(models: Sequence[TrainedModel], tags: Sequence[str] | None = None) -> list[str]:
    """Names for tables: the preset, plus the choices that tell models of one preset apart,
    plus, if even those agree, ``tags`` (one per model) or else the run directory as far as those
    models' directories differ (e.g. ``Cam_few fusion=concat merge=max``, ``3D_all (a/seed0)``)."""
    names = [m.name for m in models]
    out = list(names)
    for name in set(names):
        same = [i for i, n in enumerate(names) if n == name]
        if len(same) < 2:
            continue
        choices = [models[i].choices() for i in same]
        differ = [g for g in CHOICE_GROUPS if len({c[g] for c in choices}) > 1]
        for i, c in zip(same, choices):
            out[i] = " ".join([name, *(f"{g}={c[g]}" for g in differ)])
        labels = [out[i] for i in same]
        clash = [i for i in same if labels.count(out[i]) > 1]
        runs = [models[i].path.parent.parent for i in clash]
        common = Path(*os.path.commonprefix([r.parts for r in runs])) if runs else Path()
        for i, r in zip(clash, runs):  # the run directory, as far as the clashing ones differ: a/seed0, b/seed0
            tag = tags[i] if tags is not None else r.relative_to(common).as_posix() if r != common else r.name
            out[i] = f"{out[i]} ({tag})"
    return out


def _collate_with_items(items: Sequence[ProcessedSample]) -> tuple[list[ProcessedSample], Batch]:
    return list(items), collate(items)


def loader(dataset: Any, batch_size: int = 1, num_workers: int = 0) -> DataLoader:
    """A loader over a ``PipelineDataset`` giving ``(processed samples, Batch)`` pairs, in order."""
    return DataLoader(
        dataset,
        batch_size=int(batch_size),
        shuffle=False,
        num_workers=int(num_workers),
        collate_fn=_collate_with_items,
        drop_last=False,
    )


def resolve_device(name: str, option: str = "device") -> torch.device:
    """The device an ``option`` names: auto (CUDA when available), cpu, cuda, cuda:N.

    Raises:
        ConfigError: not a device, or CUDA asked for where there is none.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise ConfigError(f"{option}={name!r} is not a device (auto, cpu, cuda, cuda:1, ...)") from e
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{option}={name}: CUDA is not available on this machine")
    return device


def autocast(device: torch.device, precision: str):
    """A context for ``precision`` ("32", "bf16" or "16"); errors name ``eval.precision``."""
    import contextlib

    p = str(precision).replace("-mixed", "").replace("-true", "")
    if p == "32":
        return contextlib.nullcontext()
    if p not in ("bf16", "16"):
        raise ConfigError(f"eval.precision must be 32, bf16 or 16, got {precision!r}")
    return torch.autocast(device.type, dtype=torch.bfloat16 if p == "bf16" else torch.float16)


@torch.inference_mode()
def iter_proposals(
    model: TrainedModel,
    batches: Any,
    top_k: int | None = None,
    precision: str = "32",
    times: CallTimes | None = None,
    stage: str = "final",
) -> Iterator[tuple[list[ProcessedSample], Batch, list[Proposals]]]:
    """Run the network over ``(items, Batch)`` pairs and decode each sample's proposals (on the CPU).

    Under ``torch.inference_mode`` (no autograd bookkeeping at all; the outputs are only decoded).

    Args:
        top_k: proposals per sample (None: the checkpoint's training ``top_k``).
        times: each batch's network seconds are added to it (the compile-time report of ``compile=true``).
        stage: "final" (the network's output) or "rpn" (a two-stage network's first-stage proposals).
    """
    module = model.module
    device = next(module.parameters()).device
    k = int(top_k) if top_k is not None else module.top_k
    for items, batch in batches:
        batch_dev = batch.to(device)
        start = time.perf_counter()
        with autocast(device, precision):
            out = module.model(batch_dev)
        if times is not None:
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            times.add(time.perf_counter() - start)
        props = module.propose(out, top_k=k, stage=stage)
        props = [p.to("cpu") for p in props]
        yield items, batch, props
