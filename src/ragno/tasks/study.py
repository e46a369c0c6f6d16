"""``ragno study``: the paper's experiments end to end at one scale, resumable, then the report.

Steps (``conf/study/<name>.yaml`` defines the runs and evaluations):

1. the nuScenes-format transfer set (``ragno data synth format=nuscenes``); the KITTI-format
   train / val set is the ``data=synthetic`` cache under ``<out>/data``, made by the first training;
2. one ``ragno train`` per run and seed (``study.seeds``, e.g. ``[0, 1, 2]``) into
   ``<out>/runs/<name>/seed<k>`` (``ckpt_path=last``: a killed run goes on from its last checkpoint);
   done when its ``metrics.json`` exists;
3. right after each training, one ``ragno eval`` of its checkpoint per evaluation group that holds the run
   (the evaluations with the same data and options form a group, ``presets+merge+...``: each model is scored
   once) into ``<out>/evals/<group>/<run>/seed<k>``; done when its ``eval.json`` is newer than the checkpoint
   or the checkpoint is gone. A training whose checkpoint is gone counts as done once its evaluations and the
   runs started from it are: a study folder committed without its ``*.ckpt`` continues on another machine;
4. the real-KITTI fit (``study.real``, when its folder exists): one training on those frames alone,
   its evaluation on the same frames and ``ragno predict viz=true`` pictures of them, under ``<out>/real``;
5. the report: ``<report>/README.md`` with every evaluation's table (mean ± std over the seeds, n), its
   figure beside it (the mean, a band of ± one std), the commands, versions, seeds, run times, and the
   paper's findings judged over the seeds (``FINDING_RULE``); ``study.json`` keeps every seed's numbers.

Each step is its own ``python -m ragno.cli`` process (a clean Hydra state, a log file beside its
output); a rerun skips what is done (``force=true`` redoes everything).
"""

from __future__ import annotations

import json
import math
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from omegaconf import DictConfig, OmegaConf

from ragno.data.io import write_text_atomic
from ragno.errors import ConfigError, DataError
from ragno.runtime.console import wide_console
from ragno.tasks.steps import TIMES, Step, fmt, mean_std, mtime, run_steps, str_list
from ragno.tasks.train import write_json


def seeds_of(cfg: DictConfig) -> list[int]:
    """``study.seeds``: the seeds every run is trained with (default ``[0]``).

    Raises:
        ConfigError: an empty list, or a value that is not an integer.
    """
    seeds = OmegaConf.to_container(cfg.study.get("seeds", [0]), resolve=True) if cfg.study.get("seeds") is not None else [0]
    if not isinstance(seeds, list) or not seeds or any(isinstance(v, bool) or not isinstance(v, int) for v in seeds):
        raise ConfigError(f"study.seeds must be a non-empty list of integers, e.g. [0,1,2], got {seeds}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"study.seeds lists a seed twice: {seeds}")
    return [int(v) for v in seeds]


def run_dir(out: Path, run: str, seed: int) -> Path:
    """The directory of study run ``run`` trained with ``seed``."""
    return out / "runs" / run / f"seed{seed}"


def _last_ckpt(out: Path, run: str, seed: int) -> Path:
    """The checkpoint of study run ``run`` (seed ``seed``) that the evaluations score."""
    return run_dir(out, run, seed) / "checkpoints" / "last.ckpt"


def plan(cfg: DictConfig) -> list[Step]:
    """The study's steps in order (nothing runs here)."""
    s = cfg.study
    out = Path(str(cfg.out)).expanduser().resolve()
    data = str_list(s.data)
    if not any(o.startswith("data.root=") for o in data):  # simulated: the data=synthetic cache under <out>
        data.append(f"data.root={out / 'data' / 'synthetic'}")
    steps: list[Step] = []

    t = s.get("transfer")
    nus = None
    if t is None:  # no transfer set (a study whose evaluations name their own data)
        pass
    elif t.get("root"):  # a real nuScenes-format folder: nothing to make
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

    runs = run_specs(cfg)
    seeds = seeds_of(cfg)
    groups = {name: (ev_runs, _eval_where(cfg, name, ev, data, nus, t)) for name, (ev_runs, ev) in eval_groups(cfg).items()}
    needs: dict[tuple[str, int], list[Step]] = {}  # what needs a run's checkpoint: its evaluations, the runs started from it
    for seed in seeds:  # every run of one seed before the next seed: a study stopped early has whole seeds
        for name, spec in runs.items():
            d = run_dir(out, name, seed)
            init = [f"init={run_dir(out, spec.init, seed)}"] if spec.init else []
            train = Step(
                f"{name}/seed{seed}", "train",
                ["train", *(spec.data if spec.data is not None else data), *str_list(s.train), *spec.overrides, *init,
                 f"seed={seed}", f"hydra.run.dir={d}", "ckpt_path=last", "trainer.enable_progress_bar=false"],
                d, (lambda key=(name, seed): _trained(out, key, needs)),
            )
            steps.append(train)
            if spec.init:
                needs.setdefault((spec.init, seed), []).append(train)
            for group, (ev_runs, where) in groups.items():  # scored right after training: its checkpoint can go
                if name not in ev_runs:
                    continue
                ckpt, e = _last_ckpt(out, name, seed), eval_dir(out, group, name, seed)
                ev_step = Step(f"{group}/{name}/seed{seed}", "eval", ["eval", f"ckpt={ckpt}", *where, f"hydra.run.dir={e}"], e,
                               (lambda e=e, ckpt=ckpt: _evaluated(e, ckpt)))
                needs.setdefault((name, seed), []).append(ev_step)
                steps.append(ev_step)
    steps += real_steps(cfg, out)
    for st in steps:
        st.log = st.out.parent / f"{st.out.name}.log" if st.kind != "synth" else out / "data" / "nuscenes.log"
    return steps



def eval_dir(out: Path, group: str, run: str, seed: int) -> Path:
    """The folder of evaluation group ``group``'s scores of study run ``run`` (seed ``seed``)."""
    return out / "evals" / group / run / f"seed{seed}"


def _evaluated(e: Path, ckpt: Path) -> bool:
    """An evaluation is done when its ``eval.json`` exists and is newer than the checkpoint it scored (or that
    checkpoint is gone: a study carried to another machine without its checkpoints keeps its scores)."""
    f = e / "eval.json"
    return f.is_file() and (not ckpt.exists() or mtime(f) > mtime(ckpt))


def _trained(out: Path, key: tuple[str, int], needs: dict[tuple[str, int], list[Step]]) -> bool:
    """A training is done when its ``metrics.json`` exists and either its checkpoint is there or nothing still
    needs it (its evaluations and the runs started from it are done): a study's folder without checkpoints
    (``*.ckpt`` left out of a copy or a commit) resumes where it stopped and retrains only what a pending step needs."""
    d = run_dir(out, *key)
    if not (d / "metrics.json").is_file():
        return False
    return _last_ckpt(out, *key).is_file() or all(st.done() for st in needs.get(key, []))


def _eval_where(cfg: DictConfig, name: str, ev: dict, data: list[str], nus: Path | None, t: Any) -> list[str]:
    """The data and options of evaluation group ``name``."""
    if ev.get("transfer"):
        if nus is None:
            raise ConfigError(f"study.evals.{name}: transfer=true but the study has no transfer set (study.transfer)")
        where = ["data=nuscenes", f"data.root={nus}", *map(str, t.get("data", []) or [])]
    elif ev.get("data") is not None:
        where = [str(v) for v in ev["data"]]
    else:
        where = list(data)
    return [*where, *map(str, ev.get("overrides", []))]


@dataclass(frozen=True)
class RunSpec:
    """One entry of ``study.runs``: the overrides that make the run, the data it trains on (None: the
    study's ``data``) and the run whose checkpoint of the same seed it starts from (``init=``: fine-tuning)."""

    overrides: list[str]
    data: list[str] | None = None
    init: str | None = None


def run_specs(cfg: DictConfig) -> dict[str, RunSpec]:
    """``study.runs``: name -> a list of overrides, or {overrides, data, init}.

    Raises:
        ConfigError: an entry of another form, or an ``init`` that names no run defined before it.
    """
    out: dict[str, RunSpec] = {}
    for name, value in OmegaConf.to_container(cfg.study.runs, resolve=True).items():
        if isinstance(value, list):
            out[name] = RunSpec([str(v) for v in value])
            continue
        if not isinstance(value, dict) or set(value) - {"overrides", "data", "init"}:
            raise ConfigError(f"study.runs.{name}: a list of overrides, or a mapping of overrides, data and init")
        init = value.get("init")
        if init is not None and init not in out:
            raise ConfigError(f"study.runs.{name}.init={init}: no run of that name defined before it (runs start from earlier ones)")
        data = value.get("data")
        out[name] = RunSpec([str(v) for v in value.get("overrides") or []], None if data is None else [str(v) for v in data],
                            None if init is None else str(init))
    return out


def eval_groups(cfg: DictConfig) -> dict[str, tuple[list[str], dict]]:
    """The evaluations of ``study.evals`` that share their data and options run as one ``ragno eval``
    over the union of their runs (each model is scored once; the report cuts each evaluation's table
    and figure out of it). Returns step name ("presets+merge+...", its evaluations) -> (runs, options).

    Raises:
        ConfigError: an evaluation names a run that ``study.runs`` does not define.
    """
    runs = OmegaConf.to_container(cfg.study.runs, resolve=True)
    groups: dict[tuple, tuple[list[str], list[str], dict]] = {}
    for name, ev in OmegaConf.to_container(cfg.study.evals, resolve=True).items():
        unknown = [r for r in ev["runs"] if r not in runs]
        measure_of(cfg, name)
        if unknown:
            raise ConfigError(f"study.evals.{name}.runs names runs that study.runs does not define: {unknown}")
        key = (bool(ev.get("transfer")), tuple(map(str, ev.get("data") or [])), tuple(map(str, ev.get("overrides", []))))
        members, union, _ = groups.setdefault(key, ([], [], ev))
        members.append(name)
        union += [r for r in ev["runs"] if r not in union]
    return {"+".join(m): (u, ev) for m, u, ev in groups.values()}


#: An evaluation's ``measure`` (the ``ap`` and ``mAP`` of its rows): the paper's BEV AP of squares (default), KITTI's
#: BEV or 3D AP|R40 at moderate difficulty on rotated boxes, or nuScenes' detection AP (``ragno eval``'s measures of
#: a second stage's boxes); and how the report names it.
MEASURES: dict[str, str] = {
    "paper": "BEV AP at IoU 0.5 (%)",
    "kitti": "KITTI BEV AP|R40, moderate (%; rotated boxes, IoU 0.7 Car, 0.5 Pedestrian and Cyclist)",
    "kitti3d": "KITTI 3D AP|R40, moderate (%; rotated boxes, IoU 0.7 Car, 0.5 Pedestrian and Cyclist)",
    "nuscenes": "nuScenes detection AP of the boxes (%; centre distance 0.5, 1, 2, 4 m)",
}


def measure_of(cfg: DictConfig, name: str) -> str:
    """``study.evals.<name>.measure`` (default "paper"), checked."""
    m = str(cfg.study.evals[name].get("measure", "paper"))
    if m not in MEASURES:
        raise ConfigError(f"study.evals.{name}.measure must be one of {sorted(MEASURES)}, got {m!r}")
    return m


def measured(row: dict, measure: str, classes: Sequence[str]) -> dict | None:
    """``row`` with ``ap`` / ``mAP`` of ``measure`` (None when the row does not have it: a model without boxes)."""
    if measure == "paper":
        return row
    m = row.get(measure)
    if m is None:
        return None
    if measure == "nuscenes":
        return {**row, "ap": {c: m["class_ap"][c] for c in classes}, "mAP": m["mAP"]}
    return {**row, "ap": {c: m["ap"][c]["moderate"]["r40"] for c in classes}, "mAP": m["mean"]["moderate"]["r40"]}


def eval_of(cfg: DictConfig, steps: Sequence[Step], name: str, configs: dict[Path, DictConfig]) -> dict | None:
    """Evaluation ``name``'s rows (and camera rows) of every run and seed scored so far, from the ``eval.json`` of
    each (run, seed) of its group, each row with ``run``, ``seed`` and ``model`` (the name a ``ragno eval`` of those
    runs alone gives them, the same for every seed); None before any is scored. ``configs`` caches each run's
    training config (its ``.hydra/config.yaml``: no checkpoint is read) across the evaluations of one report."""
    from ragno.compose.inference import TrainedModel, model_names

    step = next((st for st in steps if st.kind == "eval" and name in st.name.split("/")[0].split("+")), None)
    if step is None:
        return None
    group = step.name.split("/")[0]
    out = Path(str(cfg.out)).expanduser().resolve()
    seeds = seeds_of(cfg)
    runs = list(cfg.study.evals[name].runs)
    scored = {(r, k): eval_dir(out, group, r, k) / "eval.json" for r in runs for k in seeds}
    scored = {key: f for key, f in scored.items() if f.is_file()}
    if not scored:
        return None
    models = []
    for r in runs:  # one seed's config per run: names come from the choices, no network is built
        conf_file = next((run_dir(out, r, k) / ".hydra" / "config.yaml" for k in seeds
                          if (run_dir(out, r, k) / ".hydra" / "config.yaml").is_file()), None)
        if conf_file is None:
            continue
        if conf_file not in configs:
            configs[conf_file] = OmegaConf.load(conf_file)
        conf = configs[conf_file]
        models.append((r, TrainedModel(module=None, cfg=conf, path=_last_ckpt(out, r, seeds[0]), name=str(conf.get("preset", r)))))
    # Names from the runs' own overrides, not the seed; runs that no component choice tells apart (3d_all and
    # 3d_all_crop: label_crop) by the study's run name.
    names = dict(zip([r for r, _ in models], model_names([m for _, m in models], [r for r, _ in models])))
    measure = measure_of(cfg, name)
    rows, camera_rows, head = [], [], None
    for (r, k), f in sorted(scored.items(), key=lambda kv: (runs.index(kv[0][0]), kv[0][1])):
        ev = json.loads(f.read_text())
        head = head or ev
        tag = {"run": r, "seed": k, "model": names.get(r, r)}
        rows += [m for row in ev["rows"] if (m := measured({**row, **tag}, measure, ev["classes"])) is not None]
        if measure == "paper":  # per camera: the paper's measure only
            camera_rows += [{**row, **tag} for row in ev.get("camera_rows", [])]
    return {**head, "rows": rows, "camera_rows": camera_rows, "seeds": seeds, "measure": measure}


def aggregate(rows: Sequence[dict], classes: Sequence[str], by: str = "layers") -> list[dict]:
    """The rows of every seed as one row per (model, ``by``) in first-seen order: ``ap`` / ``mAP`` become
    lists over the seeds (in seed order), ``seeds`` the seeds they come from."""
    out: dict[tuple, dict] = {}
    for r in sorted(rows, key=lambda r: r.get("seed", 0)):
        key = (r["model"], r[by])
        a = out.setdefault(key, {"model": r["model"], by: r[by], "run": r.get("run"), "ap": {c: [] for c in classes}, "mAP": [],
                                 "seeds": []})
        for c in classes:
            a["ap"][c].append(r["ap"][c])
        a["mAP"].append(r["mAP"])
        a["seeds"].append(r.get("seed", 0))
    order = {}
    for r in rows:
        order.setdefault((r["model"], r[by]), len(order))
    return sorted(out.values(), key=lambda a: order[(a["model"], a[by])])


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
    data = ["data=kitti", f"data.root={root}", f"data.splits.train={split}", f"data.splits.val={split}", *str_list(r.get("data"))]

    def newer(f: Path) -> Callable[[], bool]:  # as _evaluated: a checkpoint that is gone leaves the output standing
        return lambda: f.is_file() and (not ckpt.exists() or mtime(f) > mtime(ckpt))

    ev, pr = base / "eval", base / "predict"
    after = [newer(ev / "eval.json"), newer(pr / "predictions" / "val.json")]
    return [
        Step("real fit", "train", ["train", *data, *str_list(r.train), f"hydra.run.dir={run_dir}", "ckpt_path=last",
                                   "trainer.enable_progress_bar=false"], run_dir,
             lambda: (run_dir / "metrics.json").is_file() and (ckpt.is_file() or all(d() for d in after))),
        Step("real eval", "eval", ["eval", f"ckpt={ckpt}", *data, "split=val", *str_list(r.get("eval")), f"hydra.run.dir={ev}"],
             ev, after[0]),
        Step("real predict", "predict", ["predict", f"ckpt={ckpt}", *data, "split=val", "viz=true", *str_list(r.get("predict")),
                                         f"hydra.run.dir={pr}"], pr, after[1]),
    ]


def run(cfg: DictConfig) -> Path:
    """Entry point of ``ragno study``: runs what is not done yet, then writes the report.
    A study of ``kind: learning`` (arms x seeds, ``conf/study/learning.yaml``) runs ``ragno.tasks.learning``."""
    if cfg.study.get("kind", "paper") == "learning":
        from ragno.tasks import learning

        return learning.run(cfg)
    out = Path(str(cfg.out)).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    steps = plan(cfg)
    if cfg.get("report_only", False):  # the report of what is done, nothing run
        times = json.loads((out / TIMES).read_text()) if (out / TIMES).is_file() else {}
        pending = [st for st in steps if not st.done()]
        wide_console().print(f"study {cfg.study.name}: report only; {len(steps) - len(pending)} of {len(steps)} steps done"
                             + (f", next: {pending[0].kind} {pending[0].name}" if pending else ""))
    else:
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


def _values(v: Any) -> list[float]:
    return list(v) if isinstance(v, (list, tuple)) else [v]


def _cell(v: Any) -> str:
    """A table cell in %: one value as it is, several (seeds) as mean ± std."""
    return fmt(_values(v))


def markdown_table(rows: Sequence[dict], classes: Sequence[str], by: str = "layers") -> str:
    """Eval rows as a markdown table, one block per layer count (or camera), the best (mean) of a column in
    bold where the models differ. A row's values are numbers, or lists over seeds (``aggregate``): then
    each cell is mean ± std and a column ``n`` gives the number of seeds."""
    multi = any(isinstance(r["mAP"], (list, tuple)) for r in rows)
    head = ["layers" if by == "layers" else "camera", "model", *(["n"] if multi else []), *classes, "mAP"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    keys: list[Any] = []
    for r in rows:
        if r[by] not in keys:
            keys.append(r[by])
    for k in keys:
        block = [r for r in rows if r[by] == k]
        cols = [[r["ap"][c] for r in block] for c in classes] + [[r["mAP"] for r in block]]
        means = [[mean_std(_values(v))[0] for v in col] for col in cols]
        best = [max((v for v in col if v == v), default=None) for col in means]
        differ = [len({round(v, 6) for v in col if v == v}) > 1 for col in means]
        for i, r in enumerate(block):
            cells = [("all" if k is None else str(k)) if i == 0 else "", r["model"]]
            if multi:
                cells.append(str(len(_values(r["mAP"]))))
            for j, col in enumerate(cols):
                text = _cell(col[i])
                cells.append(f"**{text}**" if differ[j] and means[j][i] == best[j] else text)
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


FINDING_RULE = (
    "Each finding is judged over the seeds by a paired difference (both sides trained with the same seed; its sign "
    "such that a positive difference is what the paper claims): it **holds** when the mean difference exceeds twice "
    "its standard error (std / sqrt(n)), **does not hold** when it is below minus twice the standard error (the "
    "reverse holds), and is **inconclusive** otherwise. With one seed there is no standard error: inconclusive."
)


def judge(diffs: Sequence[float]) -> dict[str, Any]:
    """``FINDING_RULE`` on paired differences: {"mean", "std", "n", "verdict"}."""
    m, sd, n = mean_std(diffs)
    if n < 2:
        verdict = "inconclusive"
    else:
        se = sd / math.sqrt(n)
        verdict = "holds" if m > 2 * se else "does not hold" if m < -2 * se else "inconclusive"
    return {"mean": m, "std": sd, "n": n, "verdict": verdict}


def _by_seed(rows: Sequence[dict], model_prefix: str, layers: int | None, key: str = "mAP") -> dict[int, float]:
    """seed -> AP (``key``: "mAP" or a class) of the model whose name starts with ``model_prefix`` at ``layers``."""
    return {r.get("seed", 0): (r["mAP"] if key == "mAP" else r["ap"][key])
            for r in rows if r["model"].split(" ")[0] == model_prefix and r["layers"] == layers}


def _paired(a: dict[int, float], b: dict[int, float]) -> list[float]:
    """a - b for the seeds both have."""
    return [a[k] - b[k] for k in sorted(a) if k in b and a[k] == a[k] and b[k] == b[k]]


def _low_layers(rows: Sequence[dict]) -> list[int]:
    """The reduced layer counts the findings are judged at: 16 and 8 where evaluated (else the fewest)."""
    counts = sorted({r["layers"] for r in rows if r["layers"] is not None})
    low = [L for L in (16, 8) if L in counts]
    return low or counts[:1]


def _effect(j: dict[str, Any]) -> str:
    """A judged difference in points: ``+m ± s`` (one seed: ``+m``; none: "-")."""
    if j["n"] == 0:
        return "-"
    return f"{100 * j['mean']:+.1f}" + (f" ± {100 * j['std']:.1f}" if j["n"] > 1 else "")


def _fmt_effect(j: dict[str, Any]) -> str:
    return "not measured" if j["n"] == 0 else f"{_effect(j)} (n = {j['n']}, {j['verdict']})"


def _few_vs_all(rows: Sequence[dict], layers: int | None) -> tuple[dict[str, dict], str, str] | None:
    """_few minus _all per family (PP, 3D, Cam3D, Cam) at ``layers``, judged: (effects, the overall verdict,
    the per-family text); None when no family has both."""
    effects = {}
    for base in ("PP", "3D", "Cam3D", "Cam"):
        d = _paired(_by_seed(rows, f"{base}_few", layers), _by_seed(rows, f"{base}_all", layers))
        if d:
            effects[base] = judge(d)
    if not effects:
        return None
    held = sum(e["verdict"] == "holds" for e in effects.values())
    failed = sum(e["verdict"] == "does not hold" for e in effects.values())
    verdict = "holds" if held == len(effects) else "does not hold" if failed == len(effects) else (
        f"holds for {held} of {len(effects)} families, does not hold for {failed}")
    return effects, verdict, "; ".join(f"{b} {_fmt_effect(e)}" for b, e in effects.items())


def findings(evals: dict[str, dict]) -> list[dict[str, Any]]:
    """The paper's findings judged over the seeds (``FINDING_RULE``), from the per-seed rows of ``eval_of``.

    Returns one entry per finding and layer count: {"finding", "layers", "text", "verdict", "effects"}; effects
    are the judged differences (``judge``), per family where the finding is per family, in AP points / 100.
    """
    out: list[dict[str, Any]] = []
    pres = evals.get("presets")
    if pres:
        rows = pres["rows"]
        top = max((r["layers"] for r in rows if r["layers"] is not None), default=None)
        for low in _low_layers(rows):
            few = _few_vs_all(rows, low)
            if few:
                effects, verdict, detail = few
                out.append({"finding": "few_beats_all", "layers": low, "verdict": verdict, "effects": effects,
                            "text": f"_few beats _all at {low} test layers (mAP of _few minus _all, points): {verdict} ({detail})"})
            models = sorted({r["model"].split(" ")[0] for r in rows})
            image = [m for m in models if m.startswith("Cam")]
            other = [m for m in models if not m.startswith("Cam")]
            if image and other and top is not None and top != low:
                seeds = sorted({r.get("seed", 0) for r in rows})

                def drop(m: str, k: int) -> float:
                    return _by_seed(rows, m, top).get(k, math.nan) - _by_seed(rows, m, low).get(k, math.nan)

                d = [sum(drop(m, k) for m in other) / len(other) - sum(drop(m, k) for m in image) / len(image) for k in seeds]
                j = judge([v for v in d if v == v])
                out.append({"finding": "image_loses_least", "layers": low, "verdict": j["verdict"], "effects": {"all": j},
                            "text": f"the image-based models (Cam, Cam3D) lose the least mAP from {top} to {low} layers (the "
                                    f"others' mean loss minus theirs, points): {_fmt_effect(j)}"})
    merge = evals.get("merge")
    if merge:
        rows = merge["rows"]
        small = [c for c in merge["classes"] if c != "Car"]
        layers = sorted({r["layers"] for r in rows if r["layers"] is not None})

        def small_mean(tag: str, at: Sequence[int]) -> dict[int, float]:
            vals: dict[int, list[float]] = {}
            for r in rows:
                if f"merge={tag}" in r["model"] and r["layers"] in at:
                    vals.setdefault(r.get("seed", 0), []).extend(r["ap"][c] for c in small)
            return {k: sum(v) / len(v) for k, v in vals.items() if v}

        # Over every test layer count, then at the reduced ones alone (16 and 8).
        for at, where in [(layers, "mean AP over the test layers"), *(([L], f"at {L} test layers") for L in _low_layers(rows))]:
            d = _paired(small_mean("softmax", at), small_mean("max", at))
            if d:
                j = judge(d)
                out.append({"finding": "softmax_beats_max", "layers": None if at is layers else at[0], "verdict": j["verdict"],
                            "effects": {"all": j},
                            "text": f"softmax beats max on the small classes ({', '.join(small)}; {where}, softmax minus max, "
                                    f"points): {_fmt_effect(j)}"})
    trim = evals.get("trim")
    if trim:
        rows = trim["rows"]
        for low in _low_layers(rows):
            lay = {r.get("seed", 0): r["mAP"] for r in rows if r["layers"] == low and "trim=layers" in r["model"]}
            uni = {r.get("seed", 0): r["mAP"] for r in rows if r["layers"] == low and "trim=uniform" in r["model"]}
            d = _paired(lay, uni)
            if d:
                j = judge(d)
                out.append({"finding": "layers_beats_uniform", "layers": low, "verdict": j["verdict"], "effects": {"all": j},
                            "text": f"layer trimming beats uniform trimming at {low} test layers (mAP, layers minus uniform, "
                                    f"points): {_fmt_effect(j)}"})
    transfer = evals.get("transfer")
    if transfer:  # the same comparison on the other sensor's set (unaltered clouds: one row per model, layers None)
        few = _few_vs_all(transfer["rows"], None)
        if few:
            effects, verdict, detail = few
            out.append({"finding": "few_beats_all_transfer", "layers": None, "verdict": verdict, "effects": effects,
                        "text": f"_few beats _all on the nuScenes-format set (another sensor, mAP of _few minus _all, points): "
                                f"{verdict} ({detail})"})
    return out


def comparisons(cfg: DictConfig, evals: dict[str, dict]) -> list[dict[str, Any]]:
    """``study.compare``: named differences between two runs judged over the seeds (``FINDING_RULE``).

    Each entry: ``a`` and ``b`` (runs; or lists of runs, compared pairwise, e.g. one per family), ``layers``
    (test layer counts, null for unaltered clouds) and ``key`` ("mAP" or a class), ``text`` (what a
    positive difference means), ``eval`` (optional: the evaluation whose rows are compared, for runs that
    several evaluations score, e.g. by different measures) and ``b_eval`` (``b``'s, if not ``eval``: the same
    run in two evaluations). Without ``eval`` a run's rows are those of the evaluation that scores it.
    Returns entries as ``findings`` does ({"finding", "layers", "text", "verdict", "effects"}).
    """

    def rows_by_run(chosen: Sequence[dict]) -> dict[str, list[dict]]:
        out: dict[str, list[dict]] = {}
        for ev in chosen:
            for r in ev["rows"]:
                out.setdefault(r["run"], []).append(r)
        return out

    every = rows_by_run(list(evals.values()))
    found = []
    node = cfg.study.get("compare")
    for name, c in (OmegaConf.to_container(node, resolve=True) if node is not None else {}).items():
        for k in ("eval", "b_eval"):
            if c.get(k) is not None and str(c[k]) not in cfg.study.evals:
                raise ConfigError(f"study.compare.{name}.{k}={c[k]}: no evaluation of that name in study.evals")

        def chosen(ev_name: Any) -> dict[str, list[dict]]:
            return every if ev_name is None else rows_by_run([evals[str(ev_name)]] if str(ev_name) in evals else [])

        rows_a, rows_b = chosen(c.get("eval")), chosen(c.get("b_eval", c.get("eval")))
        a_runs, b_runs = _values(c["a"]), _values(c["b"])
        key = str(c.get("key", "mAP"))
        for layers in _values(c.get("layers")):
            effects = {}
            for a, b in zip(a_runs, b_runs):
                def by_seed(run: str, rows_of: dict[str, list[dict]]) -> dict[int, float]:
                    return {r["seed"]: (r["mAP"] if key == "mAP" else r["ap"][key]) for r in rows_of.get(run, [])
                            if r["layers"] == layers}
                d = _paired(by_seed(a, rows_a), by_seed(b, rows_b))
                if d:
                    effects[f"{a} - {b}"] = judge(d)
            if not effects:
                continue
            held = sum(e["verdict"] == "holds" for e in effects.values())
            failed = sum(e["verdict"] == "does not hold" for e in effects.values())
            verdict = next(iter(effects.values()))["verdict"] if len(effects) == 1 else (
                "holds" if held == len(effects) else "does not hold" if failed == len(effects)
                else f"holds for {held} of {len(effects)}, does not hold for {failed}")
            found.append({"finding": str(name), "name": str(c.get("text", name)), "layers": layers, "verdict": verdict, "effects": effects,
                          "text": f"{c.get('text', name)} ({key}, at {layers or 'all'} layers): {verdict}"})
    return found


FINDING_NAMES = {
    "few_beats_all": "_few beats _all (mAP, _few minus _all)",
    "image_loses_least": "the image-based models lose the least (the others' mAP loss from the most layers minus theirs)",
    "softmax_beats_max": "softmax beats max on the small classes (their AP, softmax minus max)",
    "layers_beats_uniform": "layer trimming beats uniform trimming (mAP, layers minus uniform)",
    "few_beats_all_transfer": "_few beats _all on the nuScenes-format set (mAP, _few minus _all)",
}


def findings_table(found: Sequence[dict[str, Any]]) -> list[str]:
    """The judged findings as one markdown table: a row per finding, test layers and family (the
    per-family findings also get a row with their overall verdict), effect in points as mean ± std."""
    lines = ["| finding | test layers | family | effect (points) | n | verdict |", "|---|---|---|---|---|---|"]
    for f in found:
        name = f.get("name") or FINDING_NAMES.get(f["finding"], f["finding"])
        layers = str(f["layers"]) if f["layers"] is not None else "unaltered" if f["finding"].endswith("transfer") else "mean over all"
        for fam, j in f["effects"].items():
            lines.append(f"| {name} | {layers} | {'-' if fam == 'all' else fam} | {_effect(j)} | {j['n']} | {j['verdict']} |")
        if len(f["effects"]) > 1:
            lines.append(f"| {name} | {layers} | all {len(f['effects'])} | | | **{f['verdict']}** |")
    return lines


def runs_table(steps: Sequence[Step], times: dict[str, Any]) -> list[str]:
    """The report's table of the trainings as they ran, one row per run over its seeds: the scale read from
    its resolved config (``.hydra/config.yaml``), its seeds, final validation mAP (``metrics.json``: mean ±
    std over the seeds) and minutes per training (mean)."""
    lines = ["| run | preset | network | input cell (m) | output cell (m) | width | epochs | max lr | schedule | batch "
             "| train / val frames | seeds | val mAP (%) | minutes |", "|" + "---|" * 14]
    groups: dict[str, list[Step]] = {}
    for st in steps:
        if st.kind == "train" and (st.out / ".hydra" / "config.yaml").is_file():
            groups.setdefault(st.name.split("/seed")[0], []).append(st)
    for run, sts in groups.items():
        c = OmegaConf.load(sts[0].out / ".hydra" / "config.yaml")
        maps = [json.loads((st.out / "metrics.json").read_text())["metrics"].get("val/mAP")
                for st in sts if (st.out / "metrics.json").is_file()]
        o = c.optim
        schedule = str(o.get("schedule") or ("one_cycle" if o.get("one_cycle") else "constant"))
        if schedule == "step":
            schedule = f"x{o.gamma} / {o.step_epochs} ep"
        secs = [times[f"train/{st.name}"]["seconds"] for st in sts if f"train/{st.name}" in times]
        minutes = f"{sum(secs) / len(secs) / 60:.1f}" if secs else "-"
        seeds = ", ".join(st.name.split("/seed")[1] for st in sts if "/seed" in st.name) or str(c.get("seed", "-"))
        frames = c.data.get("frames")
        split = (f"{round(frames * (1 - c.data.val_fraction))} / {round(frames * c.data.val_fraction)}"
                 if frames is not None and c.data.get("val_fraction") is not None else str(c.data.get("splits", {}).get("train", "?")))
        lines.append(
            f"| {run} | {c.preset} | {c.arch.name} | {c.voxel.cell:g} | {c.voxel.cell * c.voxel.out_stride:g} | "
            f"{c.net.get('width', '-')} | {c.trainer.max_epochs} | {o.lr:g} | {schedule} | {c.data.loader.batch_size} | "
            f"{split} | {seeds} | {_cell(maps) if maps else '-'} | {minutes} |"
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
        f"the metric line up on real KITTI geometry. Training overrides: `{' '.join(str_list(r.train))}`.", "",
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


def figure_with_bands(rows: Sequence[dict], classes: Sequence[str]) -> tuple[dict, dict]:
    """(model -> panel -> {layers: mean AP}, the same with the std over seeds) of ``aggregate``d rows."""
    means: dict[str, dict[str, dict[int, float]]] = {}
    stds: dict[str, dict[str, dict[int, float]]] = {}
    for r in rows:
        if r["layers"] is None:
            continue
        m = means.setdefault(r["model"], {p: {} for p in (*classes, "mAP")})
        sd = stds.setdefault(r["model"], {p: {} for p in (*classes, "mAP")})
        for panel, vals in [*((c, r["ap"][c]) for c in classes), ("mAP", r["mAP"])]:
            mu, dev, n = mean_std(_values(vals))
            if n:
                m[panel][r["layers"]], sd[panel][r["layers"]] = mu, dev
    return means, stds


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
        f"- training overrides of every run: `{' '.join(str_list(s.train))}`",
        f"- data of every run (train and val) unless said below: `{' '.join(str_list(s.data))}`",
        *([f"- nuScenes-format transfer set (evaluation only): {OmegaConf.to_container(s.transfer, resolve=True)}"]
          if s.get("transfer") is not None else []),
        *[f"- run `{n}` trains on `{' '.join(r.data)}`" + (f", starting from run `{r.init}` (init=)" if r.init else "")
          for n, r in run_specs(cfg).items() if r.data is not None],
        f"- seeds: {seeds_of(cfg)} (every run trained once with each; every table cell is mean ± std over them, n seeds; "
        "every figure draws the mean with a band of ± one std)",
        f"- versions: {_versions()}", "",
        "The trainings as they ran (read from each run's resolved config; PointPillars follows its own recipe at the "
        "same scale, `conf/arch/scale/pointpillars_cpu.yaml`):", "",
        *runs_table(steps, times), "",
    ]
    from ragno.pictures.plots import ap_by_layers

    configs: dict[Path, DictConfig] = {}
    per_seed: dict[str, Any] = {}
    for name in s.evals:
        ev = eval_of(cfg, steps, str(name), configs)
        if ev is None:
            continue
        evals[str(name)] = ev
        per_seed[str(name)] = [{k: r[k] for k in ("model", "run", "seed", "layers", "trim", "ap", "mAP", "num_gt", "frames") if k in r}
                               for r in ev["rows"]]
        title = s.evals[name].get("title", name)
        rows = aggregate(ev["rows"], ev["classes"])
        what = MEASURES[ev["measure"]]
        parts += [f"## {title}", "", f"{what}, {ev['data']} {ev['split']}, trim `{ev['trim']}`, mean ± std over "
                  f"the seeds {ev['seeds']}:", ""]
        parts += [markdown_table(rows, ev["classes"]), ""]
        if ev.get("camera_rows"):  # at the most layers scored (null = unaltered): n counts seeds, not layer counts
            top = max((r["layers"] for r in ev["camera_rows"]), key=lambda v: math.inf if v is None else v)
            cams = aggregate([r for r in ev["camera_rows"] if r["layers"] == top], ev["classes"], by="camera")
            at = "" if top is None else f", at {top} test layers"
            parts += [f"Per camera{at}:", "", markdown_table(cams, ev["classes"], by="camera"), ""]
        fig, bands = figure_with_bands(rows, ev["classes"])
        if fig:
            short = what.split(" (")[0]
            ap_by_layers(fig, [*ev["classes"], "mAP"], report / f"{name}.png", title=f"{short}, {title}", bands=bands)
            parts += [f"![{title}]({name}.png)", ""]
    parts += real_section(cfg, steps)
    found = findings(evals) + comparisons(cfg, evals)
    parts += ["## The paper's findings, judged over the seeds", "", FINDING_RULE, ""]
    parts += findings_table(found) if found else ["- (no evaluation yet)"]
    discussion = Path(str(s.discussion)).expanduser() if s.get("discussion") else None
    if discussion is not None and discussion.is_file():
        parts += ["", "## Discussion", "", discussion.read_text().strip(), ""]
    real = real_root(cfg)
    env = f"RAGNO_REAL_DATA={Path(str(s.real.root))} " if real is not None else ""
    parts += ["", "## Commands and run times", "", "```", f"{env}ragno study study={s.name} out={cfg.out} report={cfg.report}", "```", "",
              "| step | minutes | command |", "|---|---|---|"]
    out_abs = str(Path(str(cfg.out)).expanduser().resolve())
    for st in steps:
        t = times.get(f"{st.kind}/{st.name}")
        mins = f"{t['seconds'] / 60:.1f}" if t else "-"
        command = st.command.replace(out_abs, str(cfg.out))  # the out folder as the command above gives it
        parts.append(f"| {st.kind} {st.name} | {mins} | `{command}` |")
    total = sum(t["seconds"] for t in times.values())
    parts += ["", f"Total: {total / 60:.1f} min.", ""]
    path = report / "README.md"
    write_text_atomic(path, "\n".join(parts))
    write_json(report / "study.json", {"study": OmegaConf.to_container(s, resolve=True), "seeds": seeds_of(cfg), "times": times,
                                       "rule": FINDING_RULE, "findings": found, "per_seed": per_seed, "versions": _versions()})
    return path
