"""Sampling rules: which stored episode each sequence of a batch comes from.

A rule turns a `Catalog` (per-episode arrays, arrival order) into a draw
function `draw(rng, count) -> positions into the catalog`. The sequence inside the
chosen episode is then placed by the request's window rule (`start_positions`):
by default so that every step of the episode is about equally likely to be in it;
an episode shorter than the sequence starts at 0 and the rest of the row is
padding (`valid` false). The `queue` rule instead hands out each episode once,
oldest first, from its first step; the buffer removes what it hands out.
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Draw = Callable[[np.random.Generator, int], np.ndarray]


@dataclass(frozen=True)
class Catalog:
    ids: np.ndarray     # int64 [N], oldest first
    steps: np.ndarray   # int64 [N]
    ret: np.ndarray     # float64 [N]
    score: np.ndarray   # float64 [N]
    # int64 [N]: an episode's share under uniform sampling: its steps (overlapping windows)
    # or its windows that fit (inside; the catalog then holds only episodes >= L steps)
    windows: np.ndarray


def draw_weighted(weights: np.ndarray) -> Draw:
    """Draws positions in proportion to finite weights >= 0; uniformly while all are 0."""
    weights = np.asarray(weights, np.float64)
    largest = weights.max(initial=0.0)
    # Scaled to at most 1 each, the weights cannot overflow the cumulative sum.
    cumulative = np.cumsum(weights / largest if largest > 0 else np.ones_like(weights))

    def draw(rng, count):
        u = rng.random(count) * cumulative[-1]
        return np.minimum(np.searchsorted(cumulative, u, side="right"), len(cumulative) - 1)

    return draw


def start_positions(rng: np.random.Generator, steps: np.ndarray, length: int,
                    inside: bool = False) -> np.ndarray:
    """Starts [N] of `length`-step sequences in episodes of `steps` [N].

    Default (WINDOWS_OVERLAPPING): uniform over the n + L - 1 windows that overlap an episode
    of n steps, each moved inside it. Every step is then in a sequence with probability
    L / (n + L - 1), steps within L of either end up to (2L - 1) / (n + L - 1). A start
    uniform over the n - L + 1 windows that fit would put the last step (where a sparse
    task's reward is) in a sequence L times less often than a middle step: 16x for 16-step
    sequences, which kept Minigrid's goal reward unlearned.

    `inside` (WINDOWS_INSIDE): uniform over the n - L + 1 windows that fit (episodes of
    n >= L only), so each window, e.g. each transition for L = 2, is equally likely; the
    overlapping rule would draw an episode's first and last transitions twice as often."""
    if inside:
        return rng.integers(0, steps - length + 1)
    overlapping = rng.integers(-(length - 1), steps)
    return np.clip(overlapping, 0, np.maximum(steps - length, 0))


class Rule:
    name: str
    consumes = False  # whether sampled episodes leave the buffer

    def prepare(self, catalog: Catalog) -> Draw:
        raise NotImplementedError


class Uniform(Rule):
    """Uniform over stored steps (or fitting windows): an episode is drawn in proportion to
    its length (its window count)."""

    name = "uniform"

    def prepare(self, catalog: Catalog) -> Draw:
        return draw_weighted(catalog.windows)


class Recent(Rule):
    """The 50:50 rule: a `fraction` of draws from a triangular distribution over arrival
    order with its mode at the newest episode, the rest uniform over stored steps."""

    name = "recent"

    def __init__(self, fraction: float = 0.5):
        self.fraction = fraction

    def prepare(self, catalog):
        uniform = draw_weighted(catalog.windows)
        n = len(catalog.ids)

        def draw(rng, count):
            positions = uniform(rng, count)
            recent = rng.random(count) < self.fraction
            triangular = rng.triangular(0, n, n, int(recent.sum()))
            positions[recent] = np.minimum(triangular.astype(np.int64), n - 1)
            return positions

        return draw


class Reward(Rule):
    """By episode return: softmax(return / temperature) over episodes."""

    name = "reward"

    def __init__(self, temperature: float = 1.0):
        self.temperature = temperature

    def prepare(self, catalog):
        # Halves differ by at most the largest finite float, and a quotient too large to hold
        # is a weight of exp(-inf) = 0 anyway: finite weights for any finite returns.
        with np.errstate(over="ignore"):
            logits = (catalog.ret / 2 - catalog.ret.max() / 2) / self.temperature * 2
        return draw_weighted(np.exp(logits))


class Uncertainty(Rule):
    """In proportion to Episode.score (e.g. Plan2Explore disagreement computed once by the
    client before inserting); uniform over episodes while every score is 0."""

    name = "uncertainty"

    def prepare(self, catalog):
        return draw_weighted(np.maximum(catalog.score, 0))  # negative scores can only predate this rule


class Queue(Rule):
    """Each episode once, oldest first (IMPALA-style learners): a batch waits until it can
    take `batch_size` episodes, and the buffer removes them (durably) as it hands them out."""

    name = "queue"
    consumes = True

    def prepare(self, catalog):
        return lambda rng, count: np.arange(count)


SAMPLINGS = {rule.name: rule for rule in (Uniform, Recent, Reward, Uncertainty, Queue)}
