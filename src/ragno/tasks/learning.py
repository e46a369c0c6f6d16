"""``ragno study study=learning``: a learning study, arms x seeds, resumable, then its report.

A study of ``kind: learning`` (``conf/study/learning.yaml``) asks questions about how the networks
learn; each question compares arms (a name and the training overrides that make it), and each arm
trains once per seed. Steps, each its own ``python -m ragno.cli`` process as in ``ragno study``:

arm by arm, in the order of ``study.arms``:

1. one ``ragno train`` per seed into ``<out>/runs/<arm>/seed<k>`` (``ckpt_path=last``: a killed
   run goes on from its last checkpoint); done when its ``metrics.json`` exists;
2. one ``ragno eval`` over its seeds' checkpoints at ``study.eval_layers`` (``<out>/evals/<arm>``);
   done when its ``eval.json`` is newer than every checkpoint it scores;
3. for the arms of ``study.diagnose``: ``ragno diagnose`` of its first seed on its training frames;

then the report, ``<report>/learning.md``: one table per question (each arm's AP per class and mAP
   at every test layer count as mean +- standard deviation over its seeds, with n, and the
   minutes per run), the diagnoses, a figure of validation mAP per epoch (mean over seeds, band:
   min to max) for the arms of ``study.curves``, and the commands.

A rerun skips what is done; seeds added later (``study.seeds=[0,1,2,3]``) train only the new runs.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from pathlib import Path
from typing import Any, Sequence

from omegaconf import DictConfig, OmegaConf

from ragno.data.io import write_text_atomic
from ragno.errors import ConfigError
from ragno.runtime.console import wide_console
from ragno.tasks.steps import Step, fmt, hydra_list, mean_std, mtime, run_steps, str_list
from ragno.tasks.train import write_json


def arms(cfg: DictConfig) -> dict[str, dict[str, Any]]:
    """``study.arms`` as name -> {"overrides": [...], "seeds": [...], "data": [...] | None, "eval_split": str,
    "runs_of": str | None, "eval_data": [...] | None}.

    ``runs_of: ARM`` evaluates ARM's checkpoints (its seeds, no trainings of its own), on ``eval_data`` (the
    evaluation's data overrides; default: the arm's data): e.g. the same models on a larger validation set.

    Raises:
        ConfigError: an arm without overrides, a seed that is not an integer, ``runs_of`` naming an arm that is
            not defined or itself borrows its runs, or a question naming an unknown arm.
    """
    s = cfg.study
    default_seeds = [int(v) for v in OmegaConf.to_container(s.get("seeds", [0]), resolve=True)]
    out: dict[str, dict[str, Any]] = {}
    for name, node in OmegaConf.to_container(s.arms, resolve=True).items():
        if isinstance(node, list):
            node = {"overrides": node}
        if isinstance(node, dict) and node.get("runs_of") is not None:
            node = {"overrides": [], **node}
        if not isinstance(node, dict) or "overrides" not in node:
            raise ConfigError(f"study.arms.{name} must be a list of overrides or {{overrides: [...], seeds: [...]}} "
                            "(or {runs_of: ARM, eval_data: [...]})")
        seeds = node.get("seeds", default_seeds)
        if not seeds or any(isinstance(v, bool) or not isinstance(v, int) for v in seeds):
            raise ConfigError(f"study.arms.{name}.seeds must be a non-empty list of integers, got {seeds}")
        out[str(name)] = {
            "overrides": [str(o) for o in node["overrides"]],
            "seeds": [int(v) for v in seeds],
            "data": [str(o) for o in node["data"]] if node.get("data") is not None else None,
            "eval_split": str(node.get("eval_split", "val")),
            "runs_of": str(node["runs_of"]) if node.get("runs_of") is not None else None,
            "eval_data": [str(o) for o in node["eval_data"]] if node.get("eval_data") is not None else None,
        }
    for name, arm in out.items():
        src = arm["runs_of"]
        if src is None:
            continue
        if src not in out or out[src]["runs_of"] is not None:
            raise ConfigError(f"study.arms.{name}.runs_of={src}: must name an arm of study.arms that trains its own runs")
        arm["seeds"], arm["overrides"] = list(out[src]["seeds"]), list(out[src]["overrides"])
    for q, qn in OmegaConf.to_container(s.get("questions", {}), resolve=True).items():
        unknown = [a for a in qn.get("arms", []) if a not in out]
        if unknown:
            raise ConfigError(f"study.questions.{q}.arms names arms that study.arms does not define: {unknown}")
    unknown = [a for a in str_list(s.get("curves")) + str_list(s.get("diagnose")) if a not in out]
    if unknown:
        raise ConfigError(f"study.curves / study.diagnose name arms that study.arms does not define: {unknown}")
    return out


def _data(cfg: DictConfig, out: Path, arm: dict[str, Any]) -> list[str]:
    data = arm["data"] if arm["data"] is not None else str_list(cfg.study.data)
    if not any(o.startswith("data.root=") for o in data) and any(o == "data=synthetic" for o in data):
        data = [*data, f"data.root={out / 'data' / 'synthetic'}"]
    return data


def run_path(out: Path, arm: str, seed: int) -> Path:
    return out / "runs" / arm / f"seed{seed}"


def runs_arm(table: dict[str, dict[str, Any]], name: str) -> str:
    """The arm whose trainings ``name`` evaluates (itself, or its ``runs_of``)."""
    return table[name]["runs_of"] or name


def plan(cfg: DictConfig) -> list[Step]:
    """The learning study's steps in order (nothing runs here)."""
    out = Path(str(cfg.out)).expanduser().resolve()
    table = arms(cfg)
    steps: list[Step] = []
    train = str_list(cfg.study.train)
    layers = "[" + ",".join(str(int(v)) for v in OmegaConf.to_container(cfg.study.get("eval_layers", [64, 8]))) + "]"
    diagnose = str_list(cfg.study.get("diagnose"))
    for name, arm in table.items():  # each arm's trainings, then its evaluation (and diagnosis)
        for seed in arm["seeds"] if arm["runs_of"] is None else []:
            d = run_path(out, name, seed)
            steps.append(Step(
                f"{name}/seed{seed}", "train",
                ["train", *_data(cfg, out, arm), *train, *arm["overrides"], f"seed={seed}", f"hydra.run.dir={d}",
                 "ckpt_path=last", "trainer.enable_progress_bar=false"],
                d, (lambda d=d: (d / "metrics.json").is_file()),
            ))
        ckpts = [run_path(out, runs_arm(table, name), s) / "checkpoints" / "last.ckpt" for s in arm["seeds"]]
        d = out / "evals" / name
        eval_data = _data(cfg, out, {**arm, "data": arm["eval_data"] or arm["data"]})
        steps.append(Step(
            name, "eval",
            ["eval", f"ckpt={hydra_list(ckpts)}", *eval_data, f"split={arm['eval_split']}", f"eval.layers={layers}",
             f"hydra.run.dir={d}"],
            d, (lambda d=d, ckpts=ckpts: mtime(d / "eval.json") != math.inf and mtime(d / "eval.json") > max(map(mtime, ckpts))),
        ))
        if name in diagnose:
            ckpt = ckpts[0]
            d = out / "diagnose" / name
            steps.append(Step(
                name, "diagnose",
                ["diagnose", f"ckpt={ckpt}", *_data(cfg, out, arm), "split=train", "pictures=2", f"hydra.run.dir={d}"],
                d, (lambda d=d, ckpt=ckpt: mtime(d / "diagnose.json") != math.inf and mtime(d / "diagnose.json") > mtime(ckpt)),
            ))
    for st in steps:
        st.log = st.out.parent / f"{st.out.name}.log"
    return steps


def selected(step: str, pattern: str) -> bool:
    """Whether ``study.only``'s ``pattern`` picks the step named ``step`` (``arm`` or ``arm/seed<k>``): the
    arm's name (its trainings, evaluation and diagnosis), one training (``arm/seed0``), or, ending in
    ``*``, every arm whose name starts with the rest (``3d_all_legacy*``)."""
    if pattern.endswith("*"):
        return step.startswith(pattern[:-1])
    return step == pattern or step.split("/")[0] == pattern


def run(cfg: DictConfig) -> Path:
    """Runs what is not done yet (``study.only``: just the steps ``selected`` by one of these),
    then writes the report."""
    out = Path(str(cfg.out)).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    steps = plan(cfg)
    only = str_list(cfg.study.get("only"))
    table = arms(cfg)

    def skip(step: Step) -> str | None:
        if only and not any(selected(step.name, o) for o in only):
            return "not in study.only"
        src = runs_arm(table, step.name.split("/")[0])
        if step.kind != "train" and any(
            not (s.out / "metrics.json").is_file() for s in steps if s.kind == "train" and s.name.split("/")[0] == src
        ):
            return "waits for its trainings"
        return None

    # A run resumed in a later invocation adds its time to what the earlier part took.
    times = run_steps(steps, out, bool(cfg.force), skip, accumulate=True)
    console = wide_console()
    report = Path(str(cfg.report)).expanduser() if cfg.report else out / "report"
    path = write_report(cfg, steps, times, report)
    console.print(f"study {cfg.study.name}: report {path}")
    return path


# ---------------------------------------------------------------------------------------------
# The report


def arm_results(out: Path, name: str, arm: dict[str, Any]) -> dict[str, Any]:
    """The seeds' eval rows of one arm: {"classes", "layers": {L: {"mAP": [...], class: [...]}},
    "seeds": [seed, ...], "per_seed": [{"seed", "layers": {L: {...}}}]}; empty before its eval ran."""
    f = out / "evals" / name / "eval.json"
    if not f.is_file():
        return {}
    ev = json.loads(f.read_text())
    runs = arm.get("runs_of") or name
    by_ckpt = {str((run_path(out, runs, s) / "checkpoints" / "last.ckpt").resolve()): s for s in arm["seeds"]}
    layers: dict[Any, dict[str, list[float]]] = {}
    per_seed: dict[int, dict[Any, dict[str, float]]] = {}
    for r in ev["rows"]:
        seed = by_ckpt.get(str(Path(r["checkpoint"]).resolve()))
        if seed is None:
            continue
        entry = layers.setdefault(r["layers"], {k: [] for k in (*ev["classes"], "mAP")})
        for c in ev["classes"]:
            entry[c].append(r["ap"][c])
        entry["mAP"].append(r["mAP"])
        per_seed.setdefault(seed, {})[r["layers"]] = {**r["ap"], "mAP": r["mAP"]}
    return {"classes": ev["classes"], "layers": layers, "seeds": sorted(per_seed),
            "per_seed": [{"seed": s, "layers": per_seed[s]} for s in sorted(per_seed)]}


def question_table(questions_arms: Sequence[str], table: dict[str, dict], results: dict[str, dict], minutes: dict[str, list[float]],
                   base: Sequence[str]) -> list[str]:
    """Markdown: one row per arm, AP per class and mAP at each test layer count as mean ± std (n)."""
    res = [results.get(a, {}) for a in questions_arms]
    classes = next((r["classes"] for r in res if r), ["Car", "Pedestrian", "Cyclist"])
    layer_keys = sorted({k for r in res for k in r.get("layers", {})}, key=lambda v: -(v or 10**9))
    head = ["arm", "overrides", "n"]
    for L in layer_keys:
        lab = "all" if L is None else str(L)
        head += [f"{c} @{lab}" for c in classes] + [f"**mAP @{lab}**"]
    head += ["min / run"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for a, r in zip(questions_arms, res):
        extra = [o for o in table[a]["overrides"] if o not in base]
        n = len(r.get("seeds", [])) if r else 0
        cells = [a, "`" + " ".join(extra) + "`" if extra else "-", str(n)]
        for L in layer_keys:
            e = r.get("layers", {}).get(L, {}) if r else {}
            cells += [fmt(e.get(c, [])) for c in classes] + [f"**{fmt(e.get('mAP', []))}**"]
        m, _, k = mean_std(minutes.get(a, []))
        cells.append("-" if k == 0 else f"{m:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def epoch_curves(out: Path, name: str, seeds: Sequence[int]) -> dict[int, list[float]]:
    """epoch -> validation mAP of each seed that logged it (``csv/metrics.csv`` of the runs)."""
    curves: dict[int, list[float]] = {}
    for s in seeds:
        f = run_path(out, name, s) / "csv" / "metrics.csv"
        if not f.is_file():
            continue
        with f.open() as fh:
            for row in csv.DictReader(fh):
                if row.get("val/mAP") not in (None, ""):
                    curves.setdefault(int(row["epoch"]), []).append(float(row["val/mAP"]))
    return curves


def curves_figure(out: Path, names: Sequence[str], table: dict[str, dict], path: Path) -> Path | None:
    """Validation mAP per epoch, one line per arm (mean over seeds), band from min to max."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    data = {n: epoch_curves(out, runs_arm(table, n), table[n]["seeds"]) for n in names}
    data = {n: c for n, c in data.items() if c}
    if not data:
        return None
    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    for n, c in data.items():
        ep = sorted(c)
        mean = [100 * statistics.fmean(c[e]) for e in ep]
        lo, hi = [100 * min(c[e]) for e in ep], [100 * max(c[e]) for e in ep]
        x = [e + 1 for e in ep]
        (line,) = ax.plot(x, mean, "-o", markersize=3, label=f"{n} (n={max(len(v) for v in c.values())})")
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("epoch")
    ax.set_ylabel("validation mAP (%)")
    ax.set_title("Validation mAP per epoch (mean over seeds; band: min to max)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def diagnose_section(out: Path, names: Sequence[str]) -> list[str]:
    parts: list[str] = []
    for n in names:
        f = out / "diagnose" / n / "diagnose.json"
        if not f.is_file():
            continue
        d = json.loads(f.read_text())
        parts += [f"`{n}` (seed of its first run) on its {d['frames']} training frames (`ragno diagnose ckpt=... split=train`):", "",
                  "| class | objects | own-class peak | wrong-class peak | found (IoU 0.5, top K) | median score | median abs dx, dy (m) "
                  "| median s error (m, rel.) | merge share out16 / out8 / out4 |", "|---|---|---|---|---|---|---|---|---|"]
        for cls, e in d["summary"].items():
            if not e.get("objects"):
                continue
            merge = " / ".join(f"{100 * e.get(f'merge_{s}', math.nan):.0f}" for s in ("out16", "out8", "out4"))
            parts.append(f"| {cls} | {e['objects']} | {100 * e['peak']:.0f} % | {100 * e['wrong_class']:.0f} % | "
                         f"{100 * e['found']:.0f} % | "
                         f"{e['score_median']:.2f} | {e['dx_abs_median']:.2f}, {e['dy_abs_median']:.2f} | "
                         f"{e['s_err_median']:+.2f} ({100 * e['s_rel_err_median']:+.0f} %) | {merge} |")
        g = d.get("grad_norms", {})
        if g:
            parts += ["", "Gradient norm per component (first / middle / last logged step): " + "; ".join(
                f"{k} {v[0][1]:.3g} / {v[len(v) // 2][1]:.3g} / {v[-1][1]:.3g}" for k, v in g.items()) + "."]
        parts.append("")
    return parts


def write_report(cfg: DictConfig, steps: Sequence[Step], times: dict[str, Any], report: Path) -> Path:
    """``report/learning.md`` (and ``learning.json`` with every seed's numbers, ``learning_curves.png``)."""
    report.mkdir(parents=True, exist_ok=True)
    s = cfg.study
    out = Path(str(cfg.out)).expanduser().resolve()
    table = arms(cfg)
    results = {a: arm_results(out, a, table[a]) for a in table}
    minutes = {a: [times[f"train/{runs_arm(table, a)}/seed{k}"]["seconds"] / 60 for k in table[a]["seeds"]
                   if f"train/{runs_arm(table, a)}/seed{k}" in times] for a in table}
    base = str_list(s.train)
    parts = [f"# Learning study `{s.name}`", "",
             "Written by `ragno study study=" + str(s.name) + "` (do not edit by hand: rerun it). Each cell is mean ± standard "
             "deviation over the arm's seeds (n seeds; one value where n = 1), BEV AP at IoU 0.5 in %, on the "
             "evaluation split at the test layer counts shown (`@64`: all 64 layers). Minutes: wall time of one training "
             "on this machine (the first one includes making the data).", "",
             f"- data: `{' '.join(str_list(s.data))}`", f"- every training: `{' '.join(base)}`",
             f"- seeds: {OmegaConf.to_container(s.get('seeds', [0]))} unless an arm says otherwise", ""]
    if s.get("intro"):
        parts += [str(s.intro).strip(), ""]
    for q, qn in OmegaConf.to_container(s.get("questions", {}), resolve=True).items():
        parts += [f"## {qn.get('title', q)}", ""]
        if qn.get("text"):
            parts += [str(qn["text"]).strip(), ""]
        parts += question_table(qn["arms"], table, results, minutes, base) + [""]
        if any(not results.get(a) for a in qn["arms"]):
            parts += ["n = 0: not run yet (rerun the study to continue where it stopped).", ""]
    curves = str_list(s.get("curves"))
    if curves and curves_figure(out, curves, table, report / "learning_curves.png") is not None:
        parts += ["## Validation mAP per epoch", "", "![validation mAP per epoch](learning_curves.png)", ""]
    diag = diagnose_section(out, str_list(s.get("diagnose")))
    if diag:
        parts += ["## Diagnoses", "", *diag]
    discussion = Path(str(s.discussion)).expanduser() if s.get("discussion") else None
    if discussion is not None and discussion.is_file():
        parts += ["## Discussion", "", discussion.read_text().strip(), ""]
    parts += ["## Commands", "", "```", f"ragno study study={s.name} out={cfg.out} report={cfg.report}", "```", "",
              "| step | minutes | command |", "|---|---|---|"]
    for st in steps:
        t = times.get(f"{st.kind}/{st.name}")
        mins = f"{t['seconds'] / 60:.1f}" if t else "-"
        parts.append(f"| {st.kind} {st.name} | {mins} | `{st.command}` |")
    path = report / "learning.md"
    write_text_atomic(path, "\n".join(parts) + "\n")
    write_json(report / "learning.json", {"study": OmegaConf.to_container(s, resolve=True), "results": results,
                                          "minutes": minutes})
    return path
