"""``ragno study``: the paper's experiments end to end at one scale, resumable, then the report.

Steps (``conf/study/<name>.yaml`` defines the runs and evaluations):

1. the nuScenes-format transfer set (``ragno data synth format=nuscenes``); the KITTI-format
   train / val set is the ``data=synthetic`` cache under ``<out>/data``, made by the first training;
2. one ``ragno train`` per run into ``<out>/runs/<name>`` (``ckpt_path=last``: a killed run goes on
   from its last checkpoint); done when its ``metrics.json`` exists;
3. one ``ragno eval`` per group of evaluations with the same data and options (``presets+merge+...``:
   each model scored once) into ``<out>/evals/<group>``; done when its ``eval.json`` is newer than
   every checkpoint it compares;
4. the real-KITTI fit (``study.real``, when its folder exists): one training on those frames alone,
   its evaluation on the same frames and ``ragno predict viz=true`` pictures of them, under ``<out>/real``;
5. the report: ``<report>/README.md`` with every evaluation's table, its figure beside it, the
   commands, versions, seeds, run times, and the paper's findings checked against the numbers.

Each step is its own ``python -m ragno.cli`` process (a clean Hydra state, a log file beside its
output); a rerun skips what is done (``force=true`` redoes everything).
"""

from __future__ import annotations

import json
import math
import platform
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable, Sequence

from omegaconf import DictConfig, OmegaConf

from ragno.console import wide_console
from ragno.data.errors import DataError
from ragno.data.io import write_text_atomic
from ragno.tasks.train import write_json

TIMES = "times.json"


@dataclass
class Step:
    """One ``ragno`` command of the study."""

    name: str
    kind: str  # "synth" | "train" | "eval" | "predict"
    args: list[str]
    out: Path
    done: Callable[[], bool]
    log: Path = field(default=Path())

    @property
    def command(self) -> str:
        return "ragno " + " ".join(shlex.quote(a) for a in self.args)


def _list(node: Any) -> list[str]:
    return [str(v) for v in (OmegaConf.to_container(node, resolve=True) if node is not None else [])]


def _hydra_list(paths: Sequence[Path]) -> str:
    return "[" + ",".join(f'"{p}"' for p in paths) + "]"


def _mtime(p: Path) -> float:
    return p.stat().st_mtime if p.exists() else math.inf


def _last_ckpt(out: Path, run: str) -> Path:
    """The checkpoint of study run ``run`` that the evaluations score."""
    return out / "runs" / run / "checkpoints" / "last.ckpt"


def plan(cfg: DictConfig) -> list[Step]:
    """The study's steps in order (nothing runs here)."""
    s = cfg.study
    out = Path(str(cfg.out)).expanduser().resolve()
    data = _list(s.data)
    if not any(o.startswith("data.root=") for o in data):  # simulated: the data=synthetic cache under <out>
        data.append(f"data.root={out / 'data' / 'synthetic'}")
    steps: list[Step] = []

    t = s.transfer
    if t.get("root"):  # a real nuScenes-format folder: nothing to make
        nus = Path(str(t.root)).expanduser().resolve()
        if not nus.is_dir():
            raise DataError(f"study.transfer.root={t.root}: no such folder (a nuScenes root with {t.get('version', 'v1.0-mini')}/)")
    else:
        nus = out / "data" / "nuscenes"
        sim = [f"sim.{k}={v}" for k, v in (OmegaConf.to_container(t.sim, resolve=True) if t.get("sim") else {}).items()]
        steps.append(Step(
            "transfer data", "synth",
            ["data", "synth", f"out={nus}", "format=nuscenes", f"frames={t.frames}", f"sensor={t.sensor}", f"seed={t.seed}",
             f"val_fraction={t.val_fraction}", f"nuscenes.frames_per_scene={t.frames_per_scene}", *sim],
            nus, lambda: (nus / "ragno_synth.json").is_file() and json.loads((nus / "ragno_synth.json").read_text()).get("complete", False),
        ))

    runs = OmegaConf.to_container(s.runs, resolve=True)
    for name, overrides in runs.items():
        d = out / "runs" / name
        steps.append(Step(
            name, "train",
            ["train", *data, *_list(s.train), *map(str, overrides), f"hydra.run.dir={d}", "ckpt_path=last",
             "trainer.enable_progress_bar=false"],
            d, (lambda d=d: (d / "metrics.json").is_file()),
        ))

    for name, (ev_runs, ev) in eval_groups(cfg).items():
        ckpts = [_last_ckpt(out, r) for r in ev_runs]
        d = out / "evals" / name
        if ev.get("transfer"):
            where = ["data=nuscenes", f"data.root={nus}", *map(str, t.get("data", []) or [])]
        else:
            where = data
        steps.append(Step(
            name, "eval",
            ["eval", f"ckpt={_hydra_list(ckpts)}", *where, *map(str, ev.get("overrides", [])), f"hydra.run.dir={d}"],
            d, (lambda d=d, ckpts=ckpts: _mtime(d / "eval.json") != math.inf and _mtime(d / "eval.json") > max(map(_mtime, ckpts))),
        ))
    steps += real_steps(cfg, out)
    for st in steps:
        st.log = st.out.parent / f"{st.out.name}.log" if st.kind != "synth" else out / "data" / "nuscenes.log"
    return steps


def eval_groups(cfg: DictConfig) -> dict[str, tuple[list[str], dict]]:
    """The evaluations of ``study.evals`` that share their data and options run as one ``ragno eval``
    over the union of their runs (each model is scored once; the report cuts each evaluation's table
    and figure out of it). Returns step name ("presets+merge+...", its evaluations) -> (runs, options).

    Raises:
        DataError: an evaluation names a run that ``study.runs`` does not define.
    """
    runs = OmegaConf.to_container(cfg.study.runs, resolve=True)
    groups: dict[tuple, tuple[list[str], list[str], dict]] = {}
    for name, ev in OmegaConf.to_container(cfg.study.evals, resolve=True).items():
        unknown = [r for r in ev["runs"] if r not in runs]
        if unknown:
            raise DataError(f"study.evals.{name}.runs names runs that study.runs does not define: {unknown}")
        key = (bool(ev.get("transfer")), tuple(map(str, ev.get("overrides", []))))
        members, union, _ = groups.setdefault(key, ([], [], ev))
        members.append(name)
        union += [r for r in ev["runs"] if r not in union]
    return {"+".join(m): (u, ev) for m, u, ev in groups.values()}


def eval_of(cfg: DictConfig, steps: Sequence[Step], name: str, configs: dict[Path, DictConfig]) -> dict | None:
    """Evaluation ``name``'s part of its group's eval.json: its runs' rows (and camera rows), the models
    named as a ``ragno eval`` of those runs alone names them; None before the group has run.
    ``configs`` caches each checkpoint's training config across the evaluations of one report."""
    import torch

    from ragno.inference import TrainedModel, checkpoint_config, model_names

    step = next((st for st in steps if st.kind == "eval" and name in st.name.split("+")), None)
    f = step.out / "eval.json" if step is not None else None
    if f is None or not f.is_file():
        return None
    ev = json.loads(f.read_text())
    out = Path(str(cfg.out)).expanduser().resolve()
    ckpts = [_last_ckpt(out, r) for r in cfg.study.evals[name].runs]
    models = []
    for p in ckpts:  # their configs only: names come from the choices, no network is built
        if p not in configs:
            configs[p] = checkpoint_config(torch.load(p, map_location="cpu", weights_only=False), p)
        conf = configs[p]
        models.append(TrainedModel(module=None, cfg=conf, path=p, name=str(conf.get("preset", p.stem))))
    names = dict(zip((str(p.resolve()) for p in ckpts), model_names(models)))

    def cut(rows: Sequence[dict]) -> list[dict]:
        keep = [dict(r) for r in rows if str(Path(r["checkpoint"]).resolve()) in names]
        for r in keep:
            r["model"] = names[str(Path(r["checkpoint"]).resolve())]
        return keep

    return {**ev, "rows": cut(ev["rows"]), "camera_rows": cut(ev.get("camera_rows", []))}


def real_root(cfg: DictConfig) -> Path | None:
    """The real KITTI folder of ``study.real`` (``root``/``subdir``), or None when none is configured or it is
    not there (the report then says the fit was not run)."""
    r = cfg.study.get("real")
    if not r or r.get("root") in (None, "", "null"):
        return None
    root = Path(str(r.root)).expanduser().resolve() / str(r.get("subdir", ""))
    return root if (root / "training").is_dir() else None


def real_steps(cfg: DictConfig, out: Path) -> list[Step]:
    """The real-KITTI fit: train on the frames of ``study.real.split`` alone (as both train and val split),
    then evaluate and predict on the same frames. Nothing when no real folder is configured or present."""
    r, root = cfg.study.get("real"), real_root(cfg)
    if root is None:
        return []
    base = out / "real"
    run_dir, ckpt = base / "fit", base / "fit" / "checkpoints" / "last.ckpt"
    split = str(r.get("split", "trainval"))
    if not (root / "ImageSets" / f"{split}.txt").is_file() and not Path(split).is_file():
        # A folder without that ImageSets list (a user's own selection of frames): every labelled frame.
        frames = sorted(p.stem for p in (root / "training" / "velodyne").glob("*.bin")
                        if (root / "training" / "label_2" / f"{p.stem}.txt").is_file())
        if not frames:
            return []
        base.mkdir(parents=True, exist_ok=True)
        listing = base / "frames.txt"
        write_text_atomic(listing, "\n".join(frames) + "\n")
        split = str(listing)
    data = ["data=kitti", f"data.root={root}", f"data.splits.train={split}", f"data.splits.val={split}", *_list(r.get("data"))]

    def newer(f: Path) -> Callable[[], bool]:
        return lambda: _mtime(f) != math.inf and _mtime(f) > _mtime(ckpt)

    ev, pr = base / "eval", base / "predict"
    return [
        Step("real fit", "train", ["train", *data, *_list(r.train), f"hydra.run.dir={run_dir}", "ckpt_path=last",
                                   "trainer.enable_progress_bar=false"], run_dir, lambda: (run_dir / "metrics.json").is_file()),
        Step("real eval", "eval", ["eval", f"ckpt={ckpt}", *data, "split=val", *_list(r.get("eval")), f"hydra.run.dir={ev}"],
             ev, newer(ev / "eval.json")),
        Step("real predict", "predict", ["predict", f"ckpt={ckpt}", *data, "split=val", "viz=true", *_list(r.get("predict")),
                                         f"hydra.run.dir={pr}"], pr, newer(pr / "predictions" / "val.json")),
    ]


def run_step(step: Step) -> float:
    """Run one step as its own process, output to its log; returns its seconds.

    Raises:
        DataError: the step failed (naming its log).
    """
    step.log.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(step.log, "w") as log:
        log.write(f"$ {step.command}\n")
        log.flush()
        rc = subprocess.call([sys.executable, "-m", "ragno.cli", *step.args],
                             stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    seconds = time.perf_counter() - start
    if rc != 0:
        tail = step.log.read_text().strip().splitlines()[-5:]
        raise DataError(f"study step '{step.name}' ({step.kind}) failed with exit code {rc}; log {step.log}:\n  " + "\n  ".join(tail))
    return seconds


def run_steps(
    steps: Sequence[Step], out: Path, force: bool, skip: Callable[[Step], str | None] = lambda st: None, accumulate: bool = False
) -> dict[str, Any]:
    """Run the steps not done yet (all with ``force``), in order, recording each one's seconds and
    command in ``out/times.json``; ``skip(step)`` may give a reason to pass a step over this time.
    ``accumulate``: a training's seconds add to what an earlier, killed invocation recorded. Returns the times."""
    times_path = out / TIMES
    times = json.loads(times_path.read_text()) if times_path.is_file() else {}
    console = wide_console()
    for i, step in enumerate(steps, 1):
        key = f"{step.kind}/{step.name}"
        if step.done() and not force:
            console.print(f"[{i}/{len(steps)}] {step.kind} {step.name}: done, kept ({step.out})")
            continue
        reason = skip(step)
        if reason:
            console.print(f"[{i}/{len(steps)}] {step.kind} {step.name}: {reason}")
            continue
        console.print(f"[{i}/{len(steps)}] {step.kind} {step.name}: running (log {step.log})")
        seconds = run_step(step)
        before = times.get(key, {}).get("seconds", 0.0) if accumulate and step.kind == "train" else 0.0
        times[key] = {"seconds": before + seconds, "command": step.command}
        write_json(times_path, times)
        console.print(f"[{i}/{len(steps)}] {step.kind} {step.name}: {seconds / 60:.1f} min")
    return times


def run(cfg: DictConfig) -> Path:
    """Entry point of ``ragno study``: runs what is not done yet, then writes the report.
    A study of ``kind: learning`` (arms x seeds, ``conf/study/learning.yaml``) runs ``ragno.tasks.learning``."""
    if cfg.study.get("kind", "paper") == "learning":
        from ragno.tasks import learning

        return learning.run(cfg)
    out = Path(str(cfg.out)).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    steps = plan(cfg)
    times = run_steps(steps, out, bool(cfg.force))
    console = wide_console()
    report = Path(str(cfg.report)).expanduser() if cfg.report else out / "report"
    path = write_report(cfg, steps, times, report)
    console.print(f"study {cfg.study.name}: report {path}")
    return path


# ---------------------------------------------------------------------------------------------
# The report


def _pct(v: float | None) -> str:
    return "-" if v is None or v != v else f"{100 * v:.1f}"


def markdown_table(rows: Sequence[dict], classes: Sequence[str], by: str = "layers") -> str:
    """The eval rows as a markdown table, one block per layer count (or camera), best values in bold."""
    head = ["layers" if by == "layers" else "camera", "model", *classes, "mAP"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    keys: list[Any] = []
    for r in rows:
        if r[by] not in keys:
            keys.append(r[by])
    for k in keys:
        block = [r for r in rows if r[by] == k]
        cols = [[r["ap"][c] for r in block] for c in classes] + [[r["mAP"] for r in block]]
        best = [max((v for v in col if v == v), default=None) for col in cols]
        # Bold the best of a column only where the models differ.
        differ = [len({round(v, 6) for v in col if v == v}) > 1 for col in cols]
        for i, r in enumerate(block):
            cells = [("all" if k is None else str(k)) if i == 0 else "", r["model"]]
            for j, col in enumerate(cols):
                text = _pct(col[i])
                cells.append(f"**{text}**" if differ[j] and col[i] == best[j] else text)
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _ap(rows: Sequence[dict], model_prefix: str, layers: int | None, key: str = "mAP") -> float | None:
    for r in rows:
        if r["model"].split(" ")[0] == model_prefix and r["layers"] == layers:
            return r["mAP"] if key == "mAP" else r["ap"].get(key)
    return None


def findings(evals: dict[str, dict]) -> list[str]:
    """The paper's findings, each checked against this study's numbers (holds / does not hold)."""
    out: list[str] = []

    def verdict(ok: bool | None) -> str:
        return "not measured" if ok is None else ("holds" if ok else "does not hold")

    pres = evals.get("presets")
    if pres:
        rows = pres["rows"]
        low = min((r["layers"] for r in rows if r["layers"] is not None), default=None)
        pairs = []
        for base in ("PP", "3D", "Cam3D", "Cam"):
            a, f = _ap(rows, f"{base}_all", low), _ap(rows, f"{base}_few", low)
            if a is not None and f is not None:
                pairs.append((base, a, f))
        ok = None if not pairs else all(f > a for _, a, f in pairs)
        detail = ", ".join(f"{b}: {_pct(f)} vs {_pct(a)}" for b, a, f in pairs)
        out.append(f"_few beats _all at {low} test layers (mAP, few vs all): {verdict(ok)} ({detail})")
        top = max((r["layers"] for r in rows if r["layers"] is not None), default=None)
        drops = {}
        for r in rows:
            if r["layers"] == low:
                hi = _ap(rows, r["model"].split(" ")[0], top)
                if hi is not None and hi == hi and r["mAP"] == r["mAP"]:
                    drops[r["model"]] = hi - r["mAP"]
        if drops:
            image = {m: d for m, d in drops.items() if m.startswith("Cam")}
            other = {m: d for m, d in drops.items() if not m.startswith("Cam")}
            ok = None if not image or not other else sum(image.values()) / len(image) < sum(other.values()) / len(other)
            detail = ", ".join(f"{m} {100 * d:+.1f}" for m, d in sorted(drops.items(), key=lambda x: x[1]))
            out.append(f"the image-based models (Cam, Cam3D) lose the least mAP from {top} to {low} layers: {verdict(ok)} "
                       f"(mean loss image {100 * sum(image.values()) / max(len(image), 1):.1f} vs others "
                       f"{100 * sum(other.values()) / max(len(other), 1):.1f} points; per model: {detail})")
    merge = evals.get("merge")
    if merge:
        rows = merge["rows"]
        soft = [r for r in rows if "merge=softmax" in r["model"]]
        mx = [r for r in rows if "merge=max" in r["model"]]
        small = [c for c in merge["classes"] if c != "Car"]
        if soft and mx:
            s_mean = sum(r["ap"][c] for r in soft for c in small) / (len(soft) * len(small))
            m_mean = sum(r["ap"][c] for r in mx for c in small) / (len(mx) * len(small))
            out.append(f"softmax beats max on the small classes ({', '.join(small)}; mean AP over all test layers): "
                       f"{verdict(s_mean > m_mean)} ({_pct(s_mean)} vs {_pct(m_mean)})")
    trim = evals.get("trim")
    if trim:
        rows = trim["rows"]
        low = min((r["layers"] for r in rows if r["layers"] is not None), default=None)
        lay = [r["mAP"] for r in rows if r["layers"] == low and "trim=layers" in r["model"]]
        uni = [r["mAP"] for r in rows if r["layers"] == low and "trim=uniform" in r["model"]]
        if lay and uni:
            out.append(f"layer trimming beats uniform trimming at {low} test layers (mAP): {verdict(lay[0] > uni[0])} "
                       f"({_pct(lay[0])} vs {_pct(uni[0])})")
    return out


def runs_table(steps: Sequence[Step], times: dict[str, Any]) -> list[str]:
    """The report's table of the trainings as they ran: each run's scale read from its resolved config
    (``.hydra/config.yaml``), its last validation mAP (``metrics.json``) and minutes."""
    lines = ["| run | preset | network | input cell (m) | output cell (m) | width | epochs | max lr | schedule | batch "
             "| train / val frames | val mAP (%) | minutes |", "|" + "---|" * 13]
    for st in steps:
        f = st.out / ".hydra" / "config.yaml"
        if st.kind != "train" or not f.is_file():
            continue
        c = OmegaConf.load(f)
        m = st.out / "metrics.json"
        mAP = json.loads(m.read_text())["metrics"].get("val/mAP") if m.is_file() else None
        o = c.optim
        schedule = str(o.get("schedule") or ("one_cycle" if o.get("one_cycle") else "constant"))
        if schedule == "step":
            schedule = f"x{o.gamma} / {o.step_epochs} ep"
        t = times.get(f"train/{st.name}")
        minutes = f"{t['seconds'] / 60:.1f}" if t else "-"
        frames = c.data.get("frames")
        split = (f"{round(frames * (1 - c.data.val_fraction))} / {round(frames * c.data.val_fraction)}"
                 if frames is not None and c.data.get("val_fraction") is not None else str(c.data.get("splits", {}).get("train", "?")))
        lines.append(
            f"| {st.name} | {c.preset} | {c.arch.name} | {c.voxel.cell:g} | {c.voxel.cell * c.voxel.out_stride:g} | "
            f"{c.net.get('width', '-')} | {c.trainer.max_epochs} | {o.lr:g} | {schedule} | {c.data.loader.batch_size} | "
            f"{split} | {_pct(mAP)} | {minutes} |"
        )
    return lines


def real_section(cfg: DictConfig, steps: Sequence[Step]) -> list[str]:
    """The report's real-KITTI part: the fit's AP on its own training frames, per class present."""
    r = cfg.study.get("real")
    if not r:
        return []
    parts = ["## Real KITTI frames: a model fitted to them alone", ""]
    ev_step = next((st for st in steps if st.name == "real eval"), None)
    f = ev_step.out / "eval.json" if ev_step else None
    if f is None or not f.is_file():
        where = r.get("root")
        parts += [f"Not run: no KITTI folder with training/ at `{where}`/{r.get('subdir', '')} (set RAGNO_REAL_DATA to "
                  "the folder that holds kitti/ and rerun).", ""]
        return parts
    ev = json.loads(f.read_text())
    present = [c for c in ev["classes"] if any(row["num_gt"].get(c, 0) for row in ev["rows"])]
    full = max(ev["rows"], key=lambda row: row["layers"] or 10**9)  # the most layers (null = unaltered)

    def objects(n: int) -> str:
        return f"{n} object" + ("s" if n != 1 else "")

    fit = ", ".join(f"{c} {_pct(full['ap'][c])} % ({objects(full['num_gt'][c])})" for c in present)
    absent = [c for c in ev["classes"] if c not in present]
    parts += [
        f"Trained on the {full['frames']} real frames of split `{r.get('split', 'trainval')}` alone and evaluated on the "
        f"same frames (training AP, IoU 0.5, objects inside the grid): this checks that labels, targets, decoding and "
        f"the metric line up on real KITTI geometry. Training overrides: `{' '.join(_list(r.train))}`.", "",
        f"At {full['layers'] or 'all'} layers: {fit}.", "",
        markdown_table(ev["rows"], ev["classes"]), "",
        *([f"No {', '.join(absent)} inside the grid in these frames: their AP is shown as 0.0 and means nothing. "] if absent else []),
        "`ragno predict viz=true` drew every frame "
        f"into `{cfg.out}/real/predict/viz/` (not copied here: the KITTI images are licensed for non-commercial use "
        "and stay outside the project).", "",
    ]
    return parts


def _versions() -> dict[str, str]:
    import lightning
    import torch

    import ragno

    return {"ragno": ragno.__version__, "torch": torch.__version__, "lightning": lightning.__version__,
            "python": platform.python_version(), "machine": f"{platform.machine()}, {platform.processor() or '?'}, "
            f"{__import__('os').cpu_count()} CPU(s)"}


def write_report(cfg: DictConfig, steps: Sequence[Step], times: dict[str, Any], report: Path) -> Path:
    """``report/README.md`` and one figure per evaluation (copied from its run directory)."""
    report.mkdir(parents=True, exist_ok=True)
    s = cfg.study
    evals: dict[str, dict] = {}
    parts = [f"# ragno study `{s.name}`: R-AGNO-RPN and PointPillars by number of laser layers", ""]
    parts += [
        "Written by `ragno study` (do not edit by hand: rerun it). Every number below comes from the "
        "evaluation files of this run; the commands reproduce them.", "",
        "## Scale and data", "",
        f"- training overrides of every run: `{' '.join(_list(s.train))}`",
        f"- KITTI-format data (train and val): `{' '.join(_list(s.data))}`",
        f"- nuScenes-format transfer set (evaluation only): {OmegaConf.to_container(s.transfer, resolve=True)}",
        f"- versions: {_versions()}", "",
        "The trainings as they ran (read from each run's resolved config; PointPillars follows its own recipe at the "
        "same scale, `conf/arch/scale/pointpillars_cpu.yaml`):", "",
        *runs_table(steps, times), "",
    ]
    from ragno.plots import ap_by_layers
    from ragno.tasks.evaluate import figure_data

    configs: dict[Path, DictConfig] = {}
    for name in s.evals:
        ev = eval_of(cfg, steps, str(name), configs)
        if ev is None:
            continue
        evals[str(name)] = ev
        title = s.evals[name].get("title", name)
        parts += [f"## {title}", "", f"BEV AP at IoU 0.5 (%), {ev['data']} {ev['split']}, trim `{ev['trim']}`:", ""]
        parts += [markdown_table(ev["rows"], ev["classes"]), ""]
        if ev.get("camera_rows"):
            parts += ["Per camera:", "", markdown_table(ev["camera_rows"], ev["classes"], by="camera"), ""]
        fig = figure_data([SimpleNamespace(**r) for r in ev["rows"]], ev["classes"])
        if fig:
            ap_by_layers(fig, [*ev["classes"], "mAP"], report / f"{name}.png", title=f"BEV AP (IoU 0.5), {title}")
            parts += [f"![{title}]({name}.png)", ""]
    parts += real_section(cfg, steps)
    parts += ["## The paper's findings, checked", "",
              "Each line compares this study's numbers the way the paper states the finding (strictly: a tie does not hold).", ""]
    parts += [f"- {line}" for line in findings(evals)] or ["- (no evaluation yet)"]
    discussion = Path(str(s.discussion)).expanduser() if s.get("discussion") else None
    if discussion is not None and discussion.is_file():
        parts += ["", "## Discussion", "", discussion.read_text().strip(), ""]
    real = real_root(cfg)
    env = f"RAGNO_REAL_DATA={Path(str(s.real.root))} " if real is not None else ""
    parts += ["", "## Commands and run times", "", "```", f"{env}ragno study study={s.name} out={cfg.out} report={cfg.report}", "```", "",
              "| step | minutes | command |", "|---|---|---|"]
    for st in steps:
        t = times.get(f"{st.kind}/{st.name}")
        mins = f"{t['seconds'] / 60:.1f}" if t else "-"
        parts.append(f"| {st.kind} {st.name} | {mins} | `{st.command}` |")
    total = sum(t["seconds"] for t in times.values())
    parts += ["", f"Total: {total / 60:.1f} min.", ""]
    path = report / "README.md"
    write_text_atomic(path, "\n".join(parts))
    write_json(report / "study.json", {"study": OmegaConf.to_container(s, resolve=True), "times": times,
                                       "findings": findings(evals), "versions": _versions()})
    return path
