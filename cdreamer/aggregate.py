"""Across seeds: interquartile mean with stratified-bootstrap confidence intervals (rliable),
mean +- std as the paper's tables show, and median + inter-quartile range curves.

NaN values (a metric undefined for a run) are left out; `n` says how many runs remain.
"""

import math

import numpy as np
from rliable import library as rly
from rliable import metrics as rly_metrics


def summarize(values, reps: int = 1000, seed: int = 0, confidence: float = 0.95) -> dict:
    """{n, mean, std (ddof 1; 0 for one run), iqm, ci: [low, high]} of one metric's per-run
    values. The CI resamples runs (rliable's stratified bootstrap, `reps` times, seeded)."""
    x = np.asarray([v for v in values if not math.isnan(v)], dtype=float)
    if x.size == 0:
        return {"n": 0, "mean": math.nan, "std": math.nan, "iqm": math.nan, "ci": [math.nan] * 2}
    iqm = lambda scores: np.array([rly_metrics.aggregate_iqm(scores)])  # noqa: E731
    # rliable 1.2 draws resamples from numpy's global RNG whatever random_state says: seed it
    # for this call and put it back.
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        point, interval = rly.get_interval_estimates(
            {"m": x[:, None]}, iqm, reps=reps, confidence_interval_size=confidence)
    finally:
        np.random.set_state(saved)
    return {"n": int(x.size), "mean": float(x.mean()),
            "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
            "iqm": float(point["m"][0]), "ci": [float(interval["m"][0, 0]), float(interval["m"][1, 0])]}


def curve_band(curves: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    """Median and 25th/75th percentiles at every step any run evaluated at, over the runs that
    have that step (`n`); runs of unequal length therefore thin out towards the end."""
    steps = np.unique(np.concatenate([c[0] for c in curves])) if curves else np.zeros(0, int)
    columns = [[v[s == step][-1] for s, v in curves if (s == step).any()] for step in steps]
    q = np.array([np.percentile(c, [25, 50, 75]) for c in columns]).reshape(-1, 3)
    return {"steps": steps, "q25": q[:, 0], "median": q[:, 1], "q75": q[:, 2],
            "n": np.array([len(c) for c in columns])}
