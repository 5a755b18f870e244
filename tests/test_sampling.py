"""Sampling rules alone: draw frequencies against their formulas, within 4 standard errors."""

import numpy as np
import pytest

from replay_server.sampling import (Catalog, Recent, Reward, Uncertainty, Uniform, draw_weighted,
                                     start_positions)

DRAWS = 40_000


def catalog(steps, ret=None, score=None):
    n = len(steps)
    return Catalog(ids=np.arange(n), steps=np.asarray(steps, np.int64),
                   ret=np.zeros(n) if ret is None else np.asarray(ret, float),
                   score=np.zeros(n) if score is None else np.asarray(score, float),
                   windows=np.asarray(steps, np.int64))


def frequencies(rule, cat, seed=0):
    positions = rule.prepare(cat)(np.random.default_rng(seed), DRAWS)
    return np.bincount(positions, minlength=len(cat.ids)) / DRAWS


def assert_matches(observed, expected):
    expected = np.asarray(expected, float) / np.sum(expected)
    tolerance = 4 * np.sqrt(expected * (1 - expected) / DRAWS)
    assert np.all(np.abs(observed - expected) <= tolerance), (observed, expected)


def test_uniform_draws_episodes_in_proportion_to_their_steps():
    steps = [10, 30, 60, 100]
    assert_matches(frequencies(Uniform(), catalog(steps)), steps)


def test_recent_takes_five_eighths_of_draws_from_the_newest_half():
    freq = frequencies(Recent(0.5), catalog([50] * 100))
    newest_half = freq[50:].sum()
    assert abs(newest_half - 0.625) < 4 * np.sqrt(0.625 * 0.375 / DRAWS), newest_half


def test_recent_fraction_flag_sets_the_triangular_share():
    freq = frequencies(Recent(1.0), catalog([50] * 100))
    # A triangular density with its mode at the newest: P(newest quarter) = 1 - 0.75^2.
    assert abs(freq[75:].sum() - 0.4375) < 4 * np.sqrt(0.4375 * 0.5625 / DRAWS)
    assert_matches(frequencies(Recent(0.0), catalog([10, 30])), [10, 30])


def test_reward_draws_by_softmax_of_return_over_temperature():
    ret = [0.0, 1.0, 2.0, -1.0]
    for temperature in (1.0, 0.5):
        assert_matches(frequencies(Reward(temperature), catalog([20] * 4, ret=ret)),
                       np.exp(np.array(ret) / temperature))


def test_uncertainty_draws_in_proportion_to_score_and_uniformly_when_all_zero():
    score = [1.0, 2.0, 7.0, 0.0]
    freq = frequencies(Uncertainty(), catalog([20] * 4, score=score))
    assert_matches(freq, score)
    assert freq[3] == 0
    assert_matches(frequencies(Uncertainty(), catalog([20, 80], score=[0, 0])), [1, 1])


@pytest.mark.parametrize("steps,length", [(10, 4), (50, 16), (4, 4), (3, 8)])
def test_an_episodes_last_step_is_in_a_sequence_as_often_as_a_middle_one(steps, length):
    drawn = start_positions(np.random.default_rng(0), np.full(DRAWS, steps), length)
    assert drawn.min() >= 0 and drawn.max() <= max(steps - length, 0)
    covered = np.zeros(steps)
    for start, count in enumerate(np.bincount(drawn, minlength=steps)):
        covered[start:start + length] += count / DRAWS
    if steps <= length:
        assert (covered == 1).all()
        return
    base = length / (steps + length - 1)
    # A step's inclusion is Bernoulli over DRAWS draws: 4 standard errors of the largest.
    tolerance = 4 * np.sqrt(2 * base / DRAWS)
    middle = covered[length:steps - length]
    if middle.size:
        assert np.abs(middle - base).max() <= tolerance
    assert abs(covered[-1] - base) <= tolerance and abs(covered[0] - base) <= tolerance
    assert covered.min() >= base - tolerance
    assert covered.max() <= (2 * length - 1) / (steps + length - 1) + tolerance


def test_huge_scores_are_drawn_in_proportion():
    # The cumulative sum of [1e308, 1e308, 1] overflowed to inf, sending every draw to the last.
    freq = frequencies(Uncertainty(), catalog([20] * 3, score=[1e308, 1e308, 1.0]))
    assert_matches(freq, [1, 1, 0])


@pytest.mark.parametrize(("ret", "temperature", "expected"), [
    ([1e308, -1e308, 1e308], 1e-300, [1, 0, 1]),  # ret / temperature overflowed to inf - inf
    ([1e308, -1e308], 1e308, np.exp([1.0, -1.0])),  # their difference overflows, halves do not
])
def test_reward_weights_stay_finite_for_extreme_returns_and_temperatures(ret, temperature,
                                                                        expected):
    cat = catalog([20] * len(ret), ret=ret)
    assert_matches(frequencies(Reward(temperature), cat), expected)


def test_all_zero_weights_draw_uniformly():
    positions = draw_weighted(np.zeros(4))(np.random.default_rng(1), DRAWS)
    assert_matches(np.bincount(positions, minlength=4) / DRAWS, [1, 1, 1, 1])
