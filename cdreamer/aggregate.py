"""Across seeds: interquartile mean with stratified-bootstrap confidence intervals (rliable),
mean +- std as the paper's tables show, median + inter-quartile range curves, and an exact
permutation test of two methods' difference.

NaN values (a metric undefined for a run) are left out; `n` says how many runs remain.
"""

import functools
import itertools
import math

import numpy as np
from rliable import library as rly
from rliable import metrics as rly_metrics


def summarize(values, reps: int = 1000, seed: int = 0, confidence: float = 0.95) -> dict:
    """{n, mean, std (ddof 1; 0 for one run), iqm, ci: [low, high], ci_is_range} of one metric's
    per-run values. The CI resamples runs (rliable's stratified bootstrap, `reps` times, seeded).
    With few runs it is the lowest and highest run (`ci_is_range`): at n <= 4 a resample whose
    middle half is all one run is more likely than 2.5 % (n = 4: 13/256)."""
    x = np.asarray([v for v in values if not math.isnan(v)], dtype=float)
    if x.size == 0:
        return {"n": 0, "mean": math.nan, "std": math.nan, "iqm": math.nan, "ci": [math.nan] * 2,
                "ci_is_range": False}
    if not isinstance(seed, int):  # the memo below holds only seeded, repeatable results
        raise TypeError(f"seed: an int, got {seed!r}")
    iqm, low, high = _iqm_interval(x.tobytes(), reps, seed, confidence)
    return {"n": int(x.size), "mean": float(x.mean()),
            "std": float(x.std(ddof=1)) if x.size > 1 else 0.0, "iqm": iqm,
            "ci": [low, high], "ci_is_range": bool(x.size <= RANGE_UP_TO)}


# Seeded, so a function of its arguments: remembered, as reports and the docs' results tables
# summarize the same runs' values many times over (each bootstrap is ~0.5 s here).
@functools.lru_cache(maxsize=4096)
def _iqm_interval(data: bytes, reps: int, seed: int, confidence: float) -> tuple[float, float, float]:
    x = np.frombuffer(data, dtype=float)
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
    return float(point["m"][0]), float(interval["m"][0, 0]), float(interval["m"][1, 0])


RANGE_UP_TO = 4  # runs: up to here the 95 % bootstrap interval is the lowest and highest run
EXACT_UP_TO = 100_000  # splits; more are sampled


def permutation_test(a, b, draws: int = EXACT_UP_TO, seed: int = 0) -> dict:
    """One-sided test of mean(a) > mean(b): {p, exact, splits}. p is the share of the ways to
    split the pooled values into groups of len(a) and len(b) whose difference of means is at
    least the observed one: all C(n_a + n_b, n_a) of them where that is at most EXACT_UP_TO,
    else `draws` seeded random splits, counting the observed one too ((k + 1) / (draws + 1))."""
    a = np.asarray([v for v in a if not math.isnan(v)], dtype=float)
    b = np.asarray([v for v in b if not math.isnan(v)], dtype=float)
    if a.size == 0 or b.size == 0:
        return {"p": math.nan, "exact": True, "splits": 0}
    pooled = np.concatenate([a, b])
    # with the pooled total fixed, the difference of means grows with the sum of group a
    threshold = a.sum() - 1e-9 * (1 + abs(a.sum()))  # a split as extreme up to rounding counts
    splits = math.comb(pooled.size, a.size)
    if splits <= EXACT_UP_TO:
        groups = np.array(list(itertools.combinations(range(pooled.size), a.size)))
        return {"p": float(np.mean(pooled[groups].sum(axis=1) >= threshold)), "exact": True,
                "splits": splits}
    rng = np.random.default_rng(seed)
    sums = rng.permuted(np.tile(pooled, (draws, 1)), axis=1)[:, :a.size].sum(axis=1)
    return {"p": float((np.sum(sums >= threshold) + 1) / (draws + 1)), "exact": False,
            "splits": draws}


def curve_band(curves: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    """Median and 25th/75th percentiles at every step any run evaluated at, over the runs that
    have that step (`n`); runs of unequal length therefore thin out towards the end."""
    steps = np.unique(np.concatenate([c[0] for c in curves])) if curves else np.zeros(0, int)
    columns = [[v[s == step][-1] for s, v in curves if (s == step).any()] for step in steps]
    q = np.array([np.percentile(c, [25, 50, 75]) for c in columns]).reshape(-1, 3)
    return {"steps": steps, "q25": q[:, 0], "median": q[:, 1], "q75": q[:, 2],
            "n": np.array([len(c) for c in columns])}
