"""The report's figures (matplotlib, written as PNG). Each function takes runs grouped by method
and returns nothing but the file it wrote."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter, MaxNLocator  # noqa: E402

from cdreamer.aggregate import curve_band  # noqa: E402
from cdreamer.metrics import RunCurves, value_at  # noqa: E402

METRIC_LABELS = {"average_performance": "average performance", "forgetting": "forgetting",
                 "forward_transfer_paper": "forward transfer (paper)",
                 "forward_transfer_continual_world": "forward transfer (CW)"}


def short_name(task: str) -> str:
    return task.removeprefix("MiniGrid-").removeprefix("MiniHack-")


def _steps_axis(ax) -> None:
    """Env steps in thousands, at most 6 ticks, so labels never collide."""
    ax.xaxis.set_major_locator(MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10], integer=True))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k" if abs(x) >= 1000
                                               else f"{x:g}"))
    ax.set_xlabel("env steps")


def _shade_phases(ax, run: RunCurves, colors: dict[str, str], names: bool = False) -> None:
    """Each phase shaded in its task's colour, with the task's name on top where `names`."""
    for task, start, end in run.phases:
        ax.axvspan(start, end, color=colors[task], alpha=0.08, lw=0)
        if names:
            ax.text((start + end) / 2, 1.01, short_name(task), transform=ax.get_xaxis_transform(),
                    ha="center", va="bottom", fontsize=6, color=colors[task])


def _band(ax, band: dict, color: str, label: str | None = None) -> None:
    ax.plot(band["steps"], band["median"], color=color, label=label)
    ax.fill_between(band["steps"], band["q25"], band["q75"], color=color, alpha=0.25, lw=0)


def _task_colors(tasks: list[str]) -> dict[str, str]:
    return {t: f"C{i}" for i, t in enumerate(tasks)}


def task_curves(runs: list[RunCurves], path: Path, ylabel: str) -> Path:
    """One panel per task: median and IQR over seeds; each task's training phases shaded."""
    tasks = runs[0].tasks
    colors = _task_colors(tasks)
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3.2), squeeze=False, sharey=True)
    for ax, task in zip(axes[0], tasks, strict=True):
        _shade_phases(ax, runs[0], colors)
        _band(ax, curve_band([r.curves[task] for r in runs]), colors[task])
        ax.set_title(short_name(task), fontsize=9)
        _steps_axis(ax)
    axes[0][0].set_ylabel(ylabel)
    fig.suptitle(f"{runs[0].method}: per-task {ylabel} (median, IQR over {len(runs)} runs)",
                 fontsize=10)
    return _save(fig, path)


def _average_curve(run: RunCurves) -> tuple[np.ndarray, np.ndarray]:
    """The average over tasks of p_tau(t) at every step any task was evaluated at."""
    steps = np.unique(np.concatenate([run.curves[t][0] for t in run.tasks]))
    return steps, np.array([np.mean([value_at(run.curves[t], s) for t in run.tasks]) for s in steps])


def _by_schedule(groups: dict[str, list[RunCurves]]) -> list[dict[str, list[RunCurves]]]:
    """The methods grouped by their runs' phases, so that runs of another length (`-xK`
    budgets) get a panel of their own instead of squeezing the others into a corner."""
    out = {}
    for method, runs in groups.items():
        out.setdefault(tuple(runs[0].phases), {})[method] = runs
    return list(out.values())


def average_curves(groups: dict[str, list[RunCurves]], path: Path, ylabel: str) -> Path:
    """The average over tasks per run, then median and IQR over runs (every task is evaluated at
    the same points, so the average is defined at each); a panel per schedule, its phases
    shaded."""
    color = {method: f"C{i}" for i, method in enumerate(groups)}
    schedules = _by_schedule(groups)
    fig, axes = plt.subplots(1, len(schedules), figsize=(6.5 * len(schedules), 3.8),
                             squeeze=False, sharey=True)
    for ax, schedule in zip(axes[0], schedules, strict=True):
        first = next(iter(schedule.values()))[0]
        _shade_phases(ax, first, _task_colors(first.tasks), names=True)
        for method, runs in schedule.items():
            _band(ax, curve_band([_average_curve(run) for run in runs]), color[method],
                  label=f"{method} (n={len(runs)})")
        _steps_axis(ax)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel(f"mean {ylabel} over tasks")
    fig.suptitle(f"average {ylabel} over tasks (median, IQR over runs)", fontsize=10)
    return _save(fig, path)


def seed_curves(groups: dict[str, list[RunCurves]], path: Path, ylabel: str) -> Path:
    """Every run's own curve, thin, one colour per method: a panel per task and one for the
    average over tasks, a row per schedule (as in `average_curves`)."""
    color = {method: f"C{i}" for i, method in enumerate(groups)}
    tasks = list(dict.fromkeys(t for runs in groups.values() for t in runs[0].tasks))
    panels = [*tasks, "average"]
    schedules = _by_schedule(groups)
    fig, axes = plt.subplots(len(schedules), len(panels),
                             figsize=(3.4 * len(panels), 3.2 * len(schedules)), squeeze=False,
                             sharey=True)
    for row, schedule in zip(axes, schedules, strict=True):
        for method, runs in schedule.items():
            for j, run in enumerate(runs):
                label = f"{method} ({len(runs)} seeds)" if j == 0 else None
                for ax, panel in zip(row, panels, strict=True):
                    curve = _average_curve(run) if panel == "average" else run.curves.get(panel)
                    if curve is not None:
                        ax.plot(*curve, color=color[method], lw=0.8, alpha=0.7, label=label)
        for ax, panel in zip(row, panels, strict=True):
            ax.set_title(short_name(panel), fontsize=9)
            _steps_axis(ax)
        row[0].set_ylabel(ylabel)
        row[-1].legend(fontsize=7)
    fig.suptitle(f"{ylabel} of each run", fontsize=10)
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
    ax.stackplot(steps, shares, labels=[short_name(t) for t in tasks], alpha=0.8)
    ax.set_ylim(0, 1)
    _steps_axis(ax)
    ax.set_ylabel("share of stored steps")
    seeds = sum(1 for run in runs if run.replay)
    ax.set_title(f"{runs[0].method}: replay buffer composition (mean over {seeds} seeds)",
                 fontsize=10)
    ax.legend(fontsize=7, loc="upper left")
    return _save(fig, path)


def metric_bars(summaries: dict[str, dict], path: Path) -> Path:
    """IQM with its bootstrap CI per method, one panel per metric; n runs under each bar."""
    metrics = [m for m in METRIC_LABELS if any(m in s for s in summaries.values())]
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.2 * len(metrics), 3.2), squeeze=False)
    methods = list(summaries)
    for ax, metric in zip(axes[0], metrics, strict=True):
        labels = []
        for i, method in enumerate(methods):
            s = summaries[method].get(metric)
            labels.append(f"{method} (n={s['n'] if s else 0})")
            if s is None or s["n"] == 0:
                continue
            low, high = s["iqm"] - s["ci"][0], s["ci"][1] - s["iqm"]
            ax.bar(i, s["iqm"], color=f"C{i}", yerr=[[max(low, 0)], [max(high, 0)]], capsize=4)
        ax.set_xticks(range(len(methods)), labels, rotation=30, ha="right", fontsize=7)
        ax.set_title(METRIC_LABELS[metric], fontsize=9)
        ax.axhline(0, color="k", lw=0.5)
    ranges = any(s.get("ci_is_range") for m in summaries.values() for s in m.values())
    fig.suptitle("IQM and 95 % stratified-bootstrap CI over runs"
                 + (" (from at most 4 runs: their range)" if ranges else ""), fontsize=10)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
