"""`cdreamer report RUN_DIR... [--refs REF_DIR...] --out DIR`: continual-RL metrics of many runs.

Runs are grouped by the `method` of their run record (`--against METHOD`: that method is
compared with each other one, not every pair with every other); single-task reference runs (`--refs`,
one task each) are matched to tasks by name for forward transfer. A run dir holds its
`metrics.jsonl`, or `metrics.jsonl.gz` as archived under docs/results/EXP/runs. Writes
`report.md`, `report.html`, PNGs beside them and `metrics.json` (every number in the tables and
more). A run dir that is malformed or incomplete is named under "Skipped" and left out.
"""

import argparse
import html
import itertools
import json
import math
import sys
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import yaml

from cdreamer import plots
from cdreamer.aggregate import permutation_test, summarize
from cdreamer.metrics import DENOMINATORS, PERFORMANCE, IncompleteRun, RunCurves, curves_from_records, run_metrics
from cdreamer.records import log_path, read_records
from learner.config import config_changes, with_later_settings

SUMMARY_METRICS = ["average_performance", "forgetting", "forward_transfer_paper",
                   "forward_transfer_continual_world"]
PER_TASK_METRICS = {"own_phase_best": "best in own phase", "final": "final",
                    "forgetting": "forgetting"}
COMPARED_METRICS = ("average_performance", "forgetting")
SPEED_ONLY = ("compile", "run.learner_threads")  # settings that change how fast a run goes, not what it computes


class UnknownMethod(ValueError):
    """`against` names a method none of the usable runs has."""


def load_runs(run_dirs: list[Path], performance: str) -> tuple[list[tuple[Path, RunCurves]], list[dict]]:
    loaded, skipped = [], []
    for run_dir in run_dirs:
        try:
            records = read_records(log_path(run_dir))
            loaded.append((Path(run_dir), curves_from_records(records, performance)))
        except (OSError, EOFError, KeyError, TypeError, ValueError) as e:  # EOF: a cut-off .gz
            skipped.append({"run_dir": str(run_dir), "reason": f"{type(e).__name__}: {e}"})
    return loaded, skipped


def run_settings(run_dir: Path) -> dict | None:
    """The run's config.yaml without its seed (what its method's runs must share), settings
    added since it was saved filled in as it ran, or None where it has none (logs archived
    before config.yaml was)."""
    path = Path(run_dir) / "config.yaml"
    if not path.exists():
        return None
    config = yaml.safe_load(path.read_text())
    if not isinstance(config, dict):
        raise ValueError(f"{path}: not a mapping of settings")
    return {k: v for k, v in with_later_settings(config).items() if k != "seed"}


def build(run_dirs: list[Path], ref_dirs: list[Path] = (), performance: str = "success",
          reps: int = 1000, seed: int = 0, against: str | None = None
          ) -> tuple[dict, dict[str, list[RunCurves]]]:
    """(metrics.json content, runs grouped by method) of the given run dirs; with `against`,
    the permutation tests compare that method with each other one, not every pair."""
    runs, skipped = load_runs(run_dirs, performance)
    refs_loaded, ref_skipped = load_runs(ref_dirs, performance)
    refs = defaultdict(list)
    for ref_dir, ref in refs_loaded:
        if len(ref.tasks) != 1:
            ref_skipped.append({"run_dir": str(ref_dir), "reason": f"a reference run trains one "
                                f"task, this one {len(ref.tasks)}"})
            continue
        if not (ref.curves[ref.tasks[0]][0] == ref.final_step).any():
            ref_skipped.append({"run_dir": str(ref_dir), "reason": "incomplete: no evaluation "
                                f"at the final step {ref.final_step}"})
            continue
        refs[ref.tasks[0]].append(ref)
    groups, per_run, configs = defaultdict(list), defaultdict(list), {}
    for run_dir, run in runs:
        if (same := groups.get(run.method)) and run.tasks != same[0].tasks:
            skipped.append({"run_dir": str(run_dir), "reason": f"tasks {run.tasks} differ from "
                            f"those of the first {run.method} run; one method, one sequence"})
            continue
        try:
            config = run_settings(run_dir)
        except (OSError, yaml.YAMLError, ValueError) as e:
            skipped.append({"run_dir": str(run_dir), "reason": f"config.yaml: {e}"})
            continue
        if config is not None and run.method in configs:
            first_dir, first = configs[run.method]
            if changes := config_changes(first, config, ignore=SPEED_ONLY):
                skipped.append({"run_dir": str(run_dir), "reason": f"its config.yaml differs from "
                                f"{first_dir}'s ({'; '.join(changes[:3])}): one method, one config"})
                continue
        try:
            metrics = run_metrics(run, refs if refs else None)
        except IncompleteRun as e:
            if not refs or "reference" not in str(e):
                skipped.append({"run_dir": str(run_dir), "reason": f"incomplete: {e}"})
                continue
            metrics = run_metrics(run)  # no reference for some task: no forward transfer
        groups[run.method].append(run)
        per_run[run.method].append({"run_dir": str(run_dir), **metrics})
        if config is not None:  # the reference: the first run of the method the report takes
            configs.setdefault(run.method, (run_dir, config))
    if against is not None and against not in per_run:
        raise UnknownMethod(f"against: no usable run of method {against!r} (methods: "
                         f"{', '.join(sorted(per_run)) or 'none'})")
    methods = {}
    for method, rows in per_run.items():
        summary = {m: summarize([r[m] for r in rows], reps, seed)
                   for m in SUMMARY_METRICS if all(m in r for r in rows)}
        tasks = groups[method][0].tasks
        per_task = {task: {m: summarize([r["per_task"][task][m] for r in rows], reps, seed)
                           for m in PER_TASK_METRICS} for task in tasks}
        methods[method] = {"tasks": tasks, "runs": rows, "summary": summary, "per_task": per_task}
    report = {"performance": performance, "bootstrap": {"reps": reps, "seed": seed},
              "forward_transfer_denominators": DENOMINATORS, "methods": methods,
              "comparisons": comparisons(methods, against),
              "references": {task: len(r) for task, r in refs.items()},
              "skipped": skipped + [{**s, "reference": True} for s in ref_skipped]}
    return report, dict(groups)


def comparisons(methods: dict, against: str | None = None) -> list[dict]:
    """Every pair of methods on the same tasks (or `against` and each other one, as A), on each
    of COMPARED_METRICS: the difference of their means and the one-sided permutation test in
    each direction."""
    pairs = (itertools.combinations(methods.items(), 2) if against is None else
             [((against, methods[against]), (b, mb)) for b, mb in methods.items() if b != against])
    out = []
    for metric, ((a, ma), (b, mb)) in itertools.product(COMPARED_METRICS, list(pairs)):
        if ma["tasks"] == mb["tasks"]:
            x, y = ([r[metric] for r in m["runs"]] for m in (ma, mb))
            sa, sb = ma["summary"][metric], mb["summary"][metric]
            greater = permutation_test(x, y)
            out.append({"metric": metric, "a": a, "b": b, "n_a": sa["n"], "n_b": sb["n"],
                        "difference": sa["mean"] - sb["mean"], "p_a_greater": greater["p"],
                        "p_b_greater": permutation_test(y, x)["p"],
                        "exact": greater["exact"], "splits": greater["splits"]})
    return out


def _p(p: float) -> str:
    """Two decimals, or the first significant digits below 0.01 (1/252 is not 0.00)."""
    return f"{p:.2f}" if p >= 0.01 else f"{p:.2g}"


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _number(x: float) -> str:
    return "undefined" if math.isnan(x) else f"{x:.2f}"


def _spread(s: dict) -> str:
    return "undefined" if s["n"] == 0 else f"{s['mean']:.2f} ± {s['std']:.2f}"


def _interval(s: dict, runs: int | None = None) -> str:
    """IQM [CI]; "[range ...]" where the CI is only the lowest and highest run; the number of
    runs where it is not the row's `runs` (a metric undefined for some)."""
    if s["n"] == 0:
        return "undefined"
    low, high = s["ci"]
    text = f"{s['iqm']:.2f} [{'range ' if s['ci_is_range'] else ''}{low:.2f}, {high:.2f}]"
    return text if runs in (None, s["n"]) else f"{text} (n={s['n']})"


def tables(report: dict) -> list[tuple]:
    """The report's numbers as (kind, content) blocks, no headings or images: report.md shows
    them, and scripts/results_tables.py puts them into the docs."""
    performance = (f"{report['performance']} rate" if report["performance"] == "success"
                   else "mean episode return")
    bootstrap = report["bootstrap"]
    out = [("p", f"Performance: {performance}. Forward transfer (paper) divides by 1 - AUC_tau; "
                 "(CW) is Continual World's, divided by 1 - AUC_ref. Mean ± std over runs; IQM "
                 f"[95 % stratified-bootstrap CI, {bootstrap['reps']} resamples, seed "
                 f"{bootstrap['seed']}].")]
    if any(s["ci_is_range"] for s in _summaries(report["methods"])):
        out.append(("p", "[range low, high]: with this few runs (at most 4 for a 95 % interval) "
                         "the bootstrap interval is just the lowest and highest run."))
    out += [summary_table(report["methods"]), per_task_table(report["methods"]),
            *per_run_tables(report["methods"])]
    if report["comparisons"]:
        out += comparison_table(report["comparisons"])
    return out


def _summaries(methods: dict) -> list[dict]:
    return [s for m in methods.values() for s in [
        *m["summary"].values(), *(v for task in m["per_task"].values() for v in task.values())]]


def summary_table(methods: dict) -> tuple:
    rows = [[method, plots.METRIC_LABELS[k], str(s["n"]), _spread(s), _interval(s)]
            for method, m in methods.items() for k, s in m["summary"].items()]
    return "table", (["method", "metric", "runs", "mean ± std", "IQM [CI]"], rows)


def per_task_table(methods: dict) -> tuple:
    header = ["method", "task", "runs", *(f"{v} (IQM [CI])" for v in PER_TASK_METRICS.values())]
    rows = [[method, task, str(len(m["runs"])), *(_interval(s, len(m["runs"])) for s in t.values())]
            for method, m in methods.items() for task, t in m["per_task"].items()]
    return "table", (header, rows)


def per_run_tables(methods: dict) -> list[tuple]:
    """One row per run, by seed; a table per task sequence (usually one for all methods)."""
    by_tasks = defaultdict(list)
    for method, m in methods.items():
        by_tasks[tuple(m["tasks"])].append(method)
    out = []
    for tasks, names in by_tasks.items():
        header = ["method", "seed", "average performance", "forgetting",
                  *(f"{plots.short_name(t)}: best in own phase → final" for t in tasks)]
        rows = [[method, str(r["seed"]), _number(r["average_performance"]),
                 _number(r["forgetting"]),
                 *(" → ".join(_number(r["per_task"][t][k]) for k in ("own_phase_best", "final"))
                   for t in tasks)]
                for method in names for r in sorted(methods[method]["runs"], key=lambda r: r["seed"])]
        out.append(("table", (header, rows)))
    return out


def comparison_table(comparisons: list[dict]) -> list[tuple]:
    rows = [[plots.METRIC_LABELS[c["metric"]], f"{c['a']} vs {c['b']}", _number(c["difference"]),
             _p(c["p_a_greater"]), _p(c["p_b_greater"]), str(c["n_a"]), str(c["n_b"]),
             f"{c['splits']} {'(all)' if c['exact'] else 'random'}"] for c in comparisons]
    return [("p", "One-sided permutation tests of the difference of means: p (A > B) is the share "
                  "of the ways to split both methods' runs into groups of their sizes whose "
                  "difference is at least the observed one (every split, or 100000 seeded random "
                  "ones where there are more), so never below 1 / splits."),
            ("table", (["metric", "A vs B", "mean A - mean B", "p (A > B)", "p (B > A)", "runs A",
                        "runs B", "splits"], rows))]


def blocks(report: dict, images: dict[str, list[Path]]) -> list[tuple]:
    """The document as (kind, content) blocks, rendered to markdown and to HTML alike."""
    out = [("h1", "Continual-RL report"), *tables(report)]
    for method, m in report["methods"].items():
        out.append(("h2", f"{method} ({_count(len(m['runs']), 'run')})"))
        out += [("img", p) for p in images.get(method, [])]
    out.append(("h2", "All methods"))
    out += [("img", p) for p in images.get("", [])]
    if report["skipped"]:
        out.append(("h2", "Skipped"))
        rows = [[s["run_dir"], s["reason"]] for s in report["skipped"]]
        out.append(("table", (["run dir", "why"], rows)))
    return out


def to_markdown(doc: list[tuple]) -> str:
    lines = []
    for kind, content in doc:
        if kind in ("h1", "h2"):
            lines += [("# " if kind == "h1" else "## ") + content, ""]
        elif kind == "p":
            lines += [content, ""]
        elif kind == "img":
            lines += [f"![{content.stem}]({content.name})", ""]
        else:
            header, rows = content
            lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            lines += ["| " + " | ".join(row) + " |" for row in rows] + [""]
    return "\n".join(lines)


def to_html(doc: list[tuple]) -> str:
    e, parts = html.escape, []
    for kind, content in doc:
        if kind in ("h1", "h2", "p"):
            parts.append(f"<{kind}>{e(content)}</{kind}>")
        elif kind == "img":
            parts.append(f'<img src="{e(content.name)}" alt="{e(content.stem)}">')
        else:
            header, rows = content
            head = "".join(f"<th>{e(h)}</th>" for h in header)
            body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows)
            parts.append(f"<table><tr>{head}</tr>{body}</table>")
    style = "body{font-family:sans-serif;max-width:70em;margin:auto}td,th{padding:2px 8px;border-bottom:1px solid #ddd}img{max-width:100%}"
    return f"<!doctype html><html><head><meta charset='utf-8'><title>Continual-RL report</title><style>{style}</style></head><body>{''.join(parts)}</body></html>\n"


def image_plan(report: dict, groups: dict[str, list[RunCurves]], out: Path
               ) -> dict[str, list[tuple[Path, Callable[[Path], Path]]]]:
    """Per method ("" for all of them) the images the report shows: (path, function drawing
    it at that path)."""
    ylabel = "success" if report["performance"] == "success" else "return"
    plan = defaultdict(list)
    for i, (method, runs) in enumerate(groups.items()):
        plan[method].append((out / f"curves_{i}.png",
                             lambda path, runs=runs: plots.task_curves(runs, path, ylabel)))
        if any(stored for run in runs for _, stored in run.replay):  # IMPALA keeps no episodes
            plan[method].append((out / f"replay_{i}.png",
                                 lambda path, runs=runs: plots.replay_composition(runs, path)))
    if groups:
        summaries = {m: v["summary"] for m, v in report["methods"].items()}
        plan[""] += [(out / "average.png", lambda path: plots.average_curves(groups, path, ylabel)),
                     (out / "seeds.png", lambda path: plots.seed_curves(groups, path, ylabel)),
                     (out / "metrics.png", lambda path: plots.metric_bars(summaries, path))]
    return dict(plan)


def texts(report: dict, plan: dict) -> dict[str, str]:
    """report.md, report.html and metrics.json as written beside the images of `plan`."""
    doc = blocks(report, {method: [path for path, _ in images] for method, images in plan.items()})
    return {"report.md": to_markdown(doc), "report.html": to_html(doc),
            "metrics.json": json.dumps(_finite(report), indent=2) + "\n"}


def write(report: dict, groups: dict[str, list[RunCurves]], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    plan = image_plan(report, groups, out)
    for images in plan.values():
        for path, draw in images:
            draw(path)
    for name, text in texts(report, plan).items():
        (out / name).write_text(text)


def _finite(value):
    """JSON has no NaN: undefined numbers are written as null."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="cdreamer report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    p.add_argument("--refs", nargs="*", default=[], type=Path, metavar="REF_DIR",
                   help="single-task reference runs (forward transfer)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--performance", default="success", choices=PERFORMANCE)
    p.add_argument("--reps", type=int, default=1000, help="bootstrap resamples")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--against", metavar="METHOD",
                   help="compare this method with each other one (default: every pair)")
    args = p.parse_args(argv)
    if args.reps < 1:
        p.error("--reps: must be positive")
    try:
        report, groups = build(args.run_dirs, args.refs, args.performance, args.reps, args.seed,
                               args.against)
    except UnknownMethod as e:
        sys.exit(f"cdreamer report: --{e}; nothing written")
    for s in report["skipped"]:
        print(f"skipped {s['run_dir']}: {s['reason']}", file=sys.stderr)
    if not groups:
        sys.exit(f"cdreamer report: none of the {_count(len(args.run_dirs), 'run dir')} is a "
                 "usable run (see the reasons above); nothing written")
    write(report, groups, args.out)
    print(f"wrote {args.out / 'report.md'} ({_count(len(groups), 'method')}, "
          f"{_count(sum(len(g) for g in groups.values()), 'run')})", file=sys.stderr)
