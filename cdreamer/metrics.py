"""Continual-RL metrics of one run, from its metrics.jsonl records alone (pure functions).

p_tau(t) is the performance on task tau at evaluation point t (success rate by default, or
mean return). With the run's phases (task, start, end) and t_f its last env step:

    average performance  A  = mean_tau p_tau(t_f)
    forgetting           F  = mean_tau [p_tau(end of tau's last phase) - p_tau(t_f)]
                              (the last task's term is 0; negative = it improved later)
    best in own phase       max of p_tau over the evaluations inside tau's first phase (start, end]
    forward transfer     FT = mean_tau (AUC_tau - AUC_ref_tau) / (1 - AUC_tau)        paper
                         FT = mean_tau (AUC_tau - AUC_ref_tau) / (1 - AUC_ref_tau)    Continual World
    AUC_tau = mean of p_tau over the evaluation points of tau's first phase [start, end];
    AUC_ref_tau = the same over the first (end - start) steps of a single-task run of tau
    (the mean over the reference runs given, e.g. one per seed).

Edge cases, as defined here:
- p_tau(t) at a step between evaluations is the latest evaluation at or before t; before the
  first one it is undefined (NaN), and so is any metric that needs it.
- A task never learned (p = 0 throughout) has forgetting 0 and AUC 0.
- A zero denominator (AUC = 1 in the chosen formula) leaves that task's FT term undefined; FT
  is the mean over the tasks where it is defined, and `undefined` names the others.
- A run is complete when it has an evaluation at t_f; `run_metrics` refuses an incomplete one
  (the report lists it by name). Runs of unequal length are each measured at their own t_f.
"""

import math
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

PERFORMANCE = ("success", "return")
DENOMINATORS = {"paper": "1 - AUC_tau", "continual_world": "1 - AUC_ref"}


class IncompleteRun(ValueError):
    """A run's records cannot give its metrics; the message says what is missing."""


@dataclass
class RunCurves:
    """What one run's records say: its phases and each task's evaluation curve."""
    method: str
    seed: int
    phases: list[tuple[str, int, int]]           # (task, first env step, end env step)
    curves: dict[str, tuple[np.ndarray, np.ndarray]]  # task -> (env steps, performance)
    replay: list[tuple[int, dict[str, int]]] = field(default_factory=list)

    @property
    def tasks(self) -> list[str]:
        return list(dict.fromkeys(task for task, _, _ in self.phases))

    @property
    def final_step(self) -> int:
        return self.phases[-1][2]


def curves_from_records(records: list[dict], performance: str = "success") -> RunCurves:
    if performance not in PERFORMANCE:
        raise ValueError(f"performance: {performance!r}; choose from {PERFORMANCE}")
    runs = [r for r in records if r.get("kind") == "run"]
    if not runs:
        raise IncompleteRun("no run record")
    run = runs[0]
    if len(run["tasks"]) != len(run["steps_per_task"]) or not run["tasks"]:
        raise IncompleteRun("run record: tasks and steps_per_task differ in length or are empty")
    phases, start = [], 0
    for task, steps in zip(run["tasks"], run["steps_per_task"], strict=True):
        phases.append((task, start, start + steps))
        start += steps
    points = defaultdict(dict)  # task -> {env_step: value}; a repeated point keeps the last
    for r in records:
        if r.get("kind") == "eval":
            points[r["task"]][r["env_step"]] = r[performance]
    curves = {task: (np.array(sorted(points[task]), dtype=np.int64),
                     np.array([points[task][s] for s in sorted(points[task])], dtype=float))
              for task in dict.fromkeys(run["tasks"])}
    replay = sorted((r["env_step"], r["steps_by_task"]) for r in records if r.get("kind") == "replay")
    return RunCurves(run["method"], int(run["seed"]), phases, curves, replay)


def value_at(curve: tuple[np.ndarray, np.ndarray], step: int) -> float:
    """The latest evaluation at or before `step` (NaN before the first)."""
    steps, values = curve
    i = np.searchsorted(steps, step, side="right") - 1
    return float(values[i]) if i >= 0 else math.nan


def auc(curve: tuple[np.ndarray, np.ndarray], start: int, end: int) -> float:
    """Mean performance over the evaluation points in [start, end] (NaN if there are none)."""
    steps, values = curve
    inside = (steps >= start) & (steps <= end)
    return float(values[inside].mean()) if inside.any() else math.nan


def first_phases(run: RunCurves) -> dict[str, tuple[int, int]]:
    out = {}
    for task, start, end in run.phases:
        out.setdefault(task, (start, end))
    return out


def best_in(curve: tuple[np.ndarray, np.ndarray], start: int, end: int) -> float:
    """The best evaluation in (start, end]: a phase's own, not the one before it began."""
    steps, values = curve
    inside = (steps > start) & (steps <= end)
    return float(values[inside].max()) if inside.any() else math.nan


def run_metrics(run: RunCurves, refs: dict[str, list[RunCurves]] | None = None) -> dict:
    """Average performance, forgetting and (with single-task `refs` by task) forward transfer
    under both denominators, plus every per-task term."""
    t_f = run.final_step
    missing = [task for task in run.tasks if not (run.curves[task][0] == t_f).any()]
    if missing:
        raise IncompleteRun(f"no evaluation at the final step {t_f} for {missing}")
    last_end = {task: end for task, _, end in run.phases}
    first = first_phases(run)
    final = {task: value_at(run.curves[task], t_f) for task in run.tasks}
    forgetting = {task: value_at(run.curves[task], last_end[task]) - final[task]
                  for task in run.tasks}
    out = {"method": run.method, "seed": run.seed, "final_step": t_f,
           "average_performance": float(np.mean(list(final.values()))),
           "forgetting": float(np.mean(list(forgetting.values()))),
           "per_task": {task: {"own_phase_best": best_in(run.curves[task], *first[task]), "final": final[task],
                               "forgetting": forgetting[task]} for task in run.tasks}}
    if refs is not None:
        out.update(forward_transfer(run, refs))
    return out


def forward_transfer(run: RunCurves, refs: dict[str, list[RunCurves]]) -> dict:
    phases = first_phases(run)
    usable = {task: [ref for ref in refs.get(task, []) if ref.final_step >= end - start]
              for task, (start, end) in phases.items()}  # as long as the task's phase at least
    missing = [task for task in run.tasks if not usable[task]]
    if missing:
        raise IncompleteRun(f"no single-task reference run (as long as its phase) for {missing}")
    out, per_task = {}, {}
    for task in run.tasks:
        start, end = phases[task]
        own = auc(run.curves[task], start, end)
        reference = float(np.mean([auc(ref.curves[task], 0, end - start) for ref in usable[task]]))
        per_task[task] = {"auc": own, "auc_ref": reference}
    for name, which in (("paper", "auc"), ("continual_world", "auc_ref")):
        terms, undefined = {}, []
        for task, t in per_task.items():
            denominator = 1.0 - t[which]
            if math.isnan(t["auc"]) or math.isnan(t["auc_ref"]) or denominator <= 0:
                undefined.append(task)
            else:
                terms[task] = (t["auc"] - t["auc_ref"]) / denominator
        out[f"forward_transfer_{name}"] = float(np.mean(list(terms.values()))) if terms else math.nan
        out[f"forward_transfer_{name}_undefined"] = undefined
        for task in per_task:
            per_task[task][f"ft_{name}"] = terms.get(task, math.nan)
    out["forward_transfer_per_task"] = per_task
    return out
