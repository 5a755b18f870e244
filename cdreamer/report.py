"""`cdreamer report RUN_DIR... [--refs REF_DIR...] --out DIR`: continual-RL metrics of many runs.

Runs are grouped by the `method` of their run record; single-task reference runs (`--refs`,
one task each) are matched to tasks by name for forward transfer. Writes `report.md`,
`report.html`, PNGs beside them and `metrics.json` (every number in the tables and more).
A run dir that is malformed or incomplete is named under "Skipped" and left out.
"""

import argparse
import html
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

from cdreamer import plots
from cdreamer.aggregate import summarize
from cdreamer.metrics import DENOMINATORS, PERFORMANCE, IncompleteRun, RunCurves, curves_from_records, run_metrics
from cdreamer.records import read_records

SUMMARY_METRICS = ["average_performance", "forgetting", "forward_transfer_paper",
                   "forward_transfer_continual_world"]
PER_TASK_METRICS = {"own_phase_best": "best in own phase", "final": "final",
                    "forgetting": "forgetting"}


def load_runs(run_dirs: list[Path], performance: str) -> tuple[list[tuple[Path, RunCurves]], list[dict]]:
    loaded, skipped = [], []
    for run_dir in run_dirs:
        try:
            records = read_records(Path(run_dir) / "metrics.jsonl")
            loaded.append((Path(run_dir), curves_from_records(records, performance)))
        except (OSError, KeyError, TypeError, ValueError) as e:
            skipped.append({"run_dir": str(run_dir), "reason": f"{type(e).__name__}: {e}"})
    return loaded, skipped


def build(run_dirs: list[Path], ref_dirs: list[Path] = (), performance: str = "success",
          reps: int = 1000, seed: int = 0) -> tuple[dict, dict[str, list[RunCurves]]]:
    """(metrics.json content, runs grouped by method) of the given run dirs."""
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
    groups, per_run = defaultdict(list), defaultdict(list)
    for run_dir, run in runs:
        if (same := groups.get(run.method)) and run.tasks != same[0].tasks:
            skipped.append({"run_dir": str(run_dir), "reason": f"tasks {run.tasks} differ from "
                            f"those of the first {run.method} run; one method, one sequence"})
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
              "references": {task: len(r) for task, r in refs.items()},
              "skipped": skipped + [{**s, "reference": True} for s in ref_skipped]}
    return report, dict(groups)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _cell(s: dict) -> tuple[str, str]:
    if s["n"] == 0:
        return "undefined", "undefined"
    return f"{s['mean']:.2f} ± {s['std']:.2f}", f"{s['iqm']:.2f} [{s['ci'][0]:.2f}, {s['ci'][1]:.2f}]"


def blocks(report: dict, images: dict[str, list[Path]]) -> list[tuple]:
    """The document as (kind, content) blocks, rendered to markdown and to HTML alike."""
    out = [("h1", "Continual-RL report"),
           ("p", f"Performance: {report['performance']} rate" if report["performance"] == "success"
            else "Performance: mean episode return"),
           ("p", "Forward transfer (paper) divides by 1 - AUC_tau; (CW) is Continual World's, "
                 "divided by 1 - AUC_ref. Mean ± std over runs; IQM [95 % stratified-bootstrap CI, "
                 f"{report['bootstrap']['reps']} resamples, seed {report['bootstrap']['seed']}].")]
    for method, m in report["methods"].items():
        out.append(("h2", f"{method} ({_count(len(m['runs']), 'run')})"))
        rows = [[plots.METRIC_LABELS[k], *_cell(s), str(s["n"])] for k, s in m["summary"].items()]
        out.append(("table", (["metric", "mean ± std", "IQM [CI]", "n"], rows)))
        rows = [[task, *(_cell(s)[1] for s in m["per_task"][task].values())] for task in m["tasks"]]
        out.append(("table", (["task (IQM [CI])", *PER_TASK_METRICS.values()], rows)))
        out += [("img", p) for p in images.get(method, [])]
    out.append(("h2", "All methods"))
    out += [("img", p) for p in images.get("", [])]
    if report["skipped"]:
        out.append(("h2", "Skipped"))
        out.append(("table", (["run dir", "why"], [[s["run_dir"], s["reason"]] for s in report["skipped"]])))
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


def write(report: dict, groups: dict[str, list[RunCurves]], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    ylabel = "success" if report["performance"] == "success" else "return"
    images = defaultdict(list)
    for i, (method, runs) in enumerate(groups.items()):
        images[method].append(plots.task_curves(runs, out / f"curves_{i}.png", ylabel))
        if any(run.replay for run in runs):
            images[method].append(plots.replay_composition(runs, out / f"replay_{i}.png"))
    if groups:
        images[""].append(plots.average_curves(groups, out / "average.png", ylabel))
        images[""].append(plots.metric_bars(
            {m: v["summary"] for m, v in report["methods"].items()}, out / "metrics.png"))
    doc = blocks(report, images)
    (out / "report.md").write_text(to_markdown(doc))
    (out / "report.html").write_text(to_html(doc))
    (out / "metrics.json").write_text(json.dumps(_finite(report), indent=2) + "\n")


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
    args = p.parse_args(argv)
    if args.reps < 1:
        p.error("--reps: must be positive")
    report, groups = build(args.run_dirs, args.refs, args.performance, args.reps, args.seed)
    for s in report["skipped"]:
        print(f"skipped {s['run_dir']}: {s['reason']}", file=sys.stderr)
    if not groups:
        sys.exit(f"cdreamer report: none of the {_count(len(args.run_dirs), 'run dir')} is a "
                 "usable run (see the reasons above); nothing written")
    write(report, groups, args.out)
    print(f"wrote {args.out / 'report.md'} ({_count(len(groups), 'method')}, "
          f"{_count(sum(len(g) for g in groups.values()), 'run')})", file=sys.stderr)
