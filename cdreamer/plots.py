"""The report's figures (matplotlib, written as PNG). Each function takes runs grouped by method
and returns nothing but the file it wrote."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cdreamer.aggregate import curve_band  # noqa: E402
from cdreamer.metrics import RunCurves, value_at  # noqa: E402

METRIC_LABELS = {"average_performance": "average performance", "forgetting": "forgetting",
                 "forward_transfer_paper": "forward transfer (paper)",
                 "forward_transfer_continual_world": "forward transfer (CW)"}


def _shade_phases(ax, run: RunCurves, colors: dict[str, str]) -> None:
    for task, start, end in run.phases:
        ax.axvspan(start, end, color=colors[task], alpha=0.08, lw=0)


def _band(ax, band: dict, color: str, label: str | None = None) -> None:
    ax.plot(band["steps"], band["median"], color=color, label=label)
    ax.fill_between(band["steps"], band["q25"], band["q75"], color=color, alpha=0.25, lw=0)


def task_curves(runs: list[RunCurves], path: Path, ylabel: str) -> Path:
    """One panel per task: median and IQR over seeds; each task's training phases shaded."""
    tasks = runs[0].tasks
    colors = {t: f"C{i}" for i, t in enumerate(tasks)}
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3.2), squeeze=False, sharey=True)
    for ax, task in zip(axes[0], tasks, strict=True):
        _shade_phases(ax, runs[0], colors)
        _band(ax, curve_band([r.curves[task] for r in runs]), colors[task])
        ax.set_title(task.removeprefix("MiniGrid-").removeprefix("MiniHack-"), fontsize=9)
        ax.set_xlabel("env steps")
    axes[0][0].set_ylabel(ylabel)
    fig.suptitle(f"{runs[0].method}: per-task {ylabel} (median, IQR over {len(runs)} runs)",
                 fontsize=10)
    return _save(fig, path)


def average_curves(groups: dict[str, list[RunCurves]], path: Path, ylabel: str) -> Path:
    """The average over tasks of p_tau(t), per run, then median and IQR over runs (every task
    is evaluated at the same points, so the average is defined at each)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, (method, runs) in enumerate(groups.items()):
        averaged = []
        for run in runs:
            steps = np.unique(np.concatenate([run.curves[t][0] for t in run.tasks]))
            values = [np.mean([value_at(run.curves[t], s) for t in run.tasks]) for s in steps]
            averaged.append((steps, np.array(values)))
        _band(ax, curve_band(averaged), f"C{i}", label=method)
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"mean {ylabel} over tasks")
    ax.legend(fontsize=8)
    return _save(fig, path)


def replay_composition(runs: list[RunCurves], path: Path) -> Path:
    """Share of stored steps per task over time (mean over runs at each replay record)."""
    tasks = runs[0].tasks
    steps = sorted({s for run in runs for s, _ in run.replay})
    shares = np.zeros((len(tasks), len(steps)))
    for j, step in enumerate(steps):
        rows = []
        for run in runs:
            at = dict(run.replay).get(step)
            if at:
                total = sum(at.values()) or 1
                rows.append([at.get(t, 0) / total for t in tasks])
        if rows:
            shares[:, j] = np.mean(rows, axis=0)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.stackplot(steps, shares, labels=[t.removeprefix("MiniGrid-").removeprefix("MiniHack-")
                                        for t in tasks], alpha=0.8)
    ax.set_ylim(0, 1)
    ax.set_xlabel("env steps")
    ax.set_ylabel("share of stored steps")
    ax.set_title(f"{runs[0].method}: replay buffer composition", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")
    return _save(fig, path)


def metric_bars(summaries: dict[str, dict], path: Path) -> Path:
    """IQM with its bootstrap CI per method, one panel per metric."""
    metrics = [m for m in METRIC_LABELS if any(m in s for s in summaries.values())]
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.2 * len(metrics), 3), squeeze=False)
    methods = list(summaries)
    for ax, metric in zip(axes[0], metrics, strict=True):
        for i, method in enumerate(methods):
            s = summaries[method].get(metric)
            if s is None or s["n"] == 0:
                continue
            low, high = s["iqm"] - s["ci"][0], s["ci"][1] - s["iqm"]
            ax.bar(i, s["iqm"], color=f"C{i}", yerr=[[max(low, 0)], [max(high, 0)]], capsize=4)
        ax.set_xticks(range(len(methods)), methods, rotation=30, ha="right", fontsize=7)
        ax.set_title(METRIC_LABELS[metric], fontsize=9)
        ax.axhline(0, color="k", lw=0.5)
    fig.suptitle("IQM and 95 % stratified-bootstrap CI over runs", fontsize=10)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
