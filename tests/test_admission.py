"""Admission rules alone, with fixed seeds; tolerances are 4 standard errors of the sample."""

import json

import numpy as np
import pytest

from replay_server.admission import ADMISSIONS, Coverage, Fifo, RandomEvict, Reservoir
from replay_server.embedding import EpisodeEmbedder
from replay_server.index import Entry, Index


def offer_all(rule, lengths, tasks=None, embeddings=None):
    index = Index()
    for i, steps in enumerate(lengths):
        entry = Entry(i, int(steps), {"task": str(tasks[i]) if tasks is not None else ""}, 0.0, 0.0,
                      embedding=None if embeddings is None else embeddings[i])
        rule.offer(entry, index)
    return index


def task_sequence(rng, tasks=4, steps_per_task=60_000):
    """Each task offers episodes of 20..100 steps until it has offered steps_per_task."""
    lengths, labels = [], []
    for task in range(tasks):
        total = 0
        while total < steps_per_task:
            lengths.append(int(rng.integers(20, 101)))
            labels.append(task)
            total += lengths[-1]
    return np.array(lengths), np.array(labels)


def step_share(index, tasks=4):
    steps = np.zeros(tasks)
    for entry in index.entries.values():
        steps[int(entry.metadata["task"])] += entry.steps
    return steps / steps.sum()


def test_reservoir_keeps_a_quarter_of_each_of_four_tasks():
    lengths, labels = task_sequence(np.random.default_rng(1))
    capacity = 60_000
    index = offer_all(Reservoir(capacity, seed=0), lengths, labels)
    share = step_share(index)
    stored = len(index)
    # Share of steps ~ share of episodes (lengths independent of task): binomial standard error,
    # inflated by the variation of episode lengths.
    cv2 = lengths.var() / lengths.mean() ** 2
    tolerance = 4 * np.sqrt(0.25 * 0.75 / stored * (1 + cv2))
    assert index.num_steps <= capacity
    assert np.all(np.abs(share - 0.25) < tolerance), (share, tolerance)


def test_random_evict_reproduces_the_papers_skew_towards_recent_tasks():
    lengths, labels = task_sequence(np.random.default_rng(1))
    share = step_share(offer_all(RandomEvict(60_000, seed=0), lengths, labels))
    # The reference measured 5/9/24/62 % for random replacement.
    assert share[0] < 0.10 and share[3] > 0.5, share


def test_reservoir_gives_every_transition_the_same_chance_whatever_its_episode_length():
    lengths = np.tile([10, 90], 10_000)  # 100k steps of each kind, interleaved
    capacity = 20_000
    index = offer_all(Reservoir(capacity, seed=3), lengths)
    rate = capacity / lengths.sum()
    for length in (10, 90):
        offered = (lengths == length).sum()
        kept = sum(1 for e in index.entries.values() if e.steps == length)
        tolerance = 4 * np.sqrt(rate * (1 - rate) / offered)
        assert abs(kept / offered - rate) < tolerance, (length, kept / offered, rate)


def test_reservoir_inclusion_does_not_depend_on_arrival_time():
    lengths = np.full(20_000, 10)
    index = offer_all(Reservoir(20_000, seed=4), lengths)
    kept = np.array(sorted(index.entries))
    rate = len(kept) / len(lengths)
    for quarter in range(4):
        offered = len(lengths) // 4
        share = np.sum((kept >= quarter * offered) & (kept < (quarter + 1) * offered)) / offered
        assert abs(share - rate) < 4 * np.sqrt(rate * (1 - rate) / offered), (quarter, share)


def test_fifo_evicts_the_oldest_first():
    index = offer_all(Fifo(50, seed=0), [10] * 10)
    assert list(index.entries) == [5, 6, 7, 8, 9]
    index = offer_all(Fifo(50, seed=0), [10, 10, 10, 10, 30])
    assert list(index.entries) == [2, 3, 4]


def episodes_with_duplicates(rng):
    """60 noisy copies of one episode with 20 distinct episodes spread among them."""
    base = rng.integers(0, 11, (10, 7, 7, 3), dtype=np.uint8)
    episodes, distinct = [], []
    for i in range(80):
        if i % 4 == 1:
            episodes.append(rng.integers(0, 11, (10, 7, 7, 3), dtype=np.uint8))
            distinct.append(i)
        else:
            copy = base.copy()
            copy.reshape(-1)[rng.integers(0, copy.size, 3)] += 1
            episodes.append(copy)
    return episodes, set(distinct)


@pytest.mark.parametrize("shape", [(7, 7, 3), (16, 16, 3)])
def test_coverage_keeps_diverse_episodes_over_near_duplicates(shape):
    rng = np.random.default_rng(5)
    episodes, distinct = episodes_with_duplicates(rng)
    if shape != (7, 7, 3):  # the image (ConvLSTM) path: upsample the grids to images
        episodes = [np.repeat(np.repeat(e, 3, axis=1), 3, axis=2)[:, :16, :16] * 20 for e in episodes]
    embed = EpisodeEmbedder(shape, seed=0)
    embeddings = [embed(e) for e in episodes]
    capacity = 25 * 10
    coverage = offer_all(Coverage(capacity, seed=0), [10] * 80, embeddings=embeddings)
    fifo = offer_all(Fifo(capacity, seed=0), [10] * 80)
    # Keeping 25 of the 80 at random holds 6.25 distinct ones on average (hypergeometric);
    # coverage must beat that by 4 standard deviations, and FIFO (the order alone) must not.
    kept, distinct_share = 25, len(distinct) / 80
    sd = np.sqrt(kept * distinct_share * (1 - distinct_share) * (80 - kept) / 79)
    by_chance = kept * distinct_share + 4 * sd
    assert len(distinct & set(coverage.entries)) > by_chance
    assert len(distinct & set(fifo.entries)) < by_chance


def test_coverage_under_keeps_the_first_task_as_its_priorities_are_fixed_on_arrival():
    # Two equally spread tasks, one after the other, capacity one task. The first task's
    # episodes are only ever scored against their own task; the second's early ones against the
    # first, far away, so they outrank everything. Reservoir would keep half of each.
    rng = np.random.default_rng(0)
    n, dims = 300, 16
    centres = rng.standard_normal((2, dims))
    embeddings = [(centres[task] + 0.3 * rng.standard_normal(dims)).astype(np.float32)
                  for task in (0, 1) for _ in range(n)]
    index = offer_all(Coverage(10 * n, seed=0), [10] * 2 * n, [0] * n + [1] * n, embeddings)
    first_share = step_share(index, tasks=2)[0]
    assert first_share < 0.5 - 4 * np.sqrt(0.25 / n), first_share


@pytest.mark.parametrize("name", sorted(ADMISSIONS))
def test_a_restored_rule_continues_exactly_like_an_uninterrupted_one(name):
    rng = np.random.default_rng(6)
    lengths = rng.integers(5, 40, 400)
    embed = EpisodeEmbedder((4,), seed=0)
    embeddings = [embed(rng.standard_normal((int(n), 4)).astype(np.float32)) for n in lengths]

    def entry(i):
        return Entry(i, int(lengths[i]), {}, 0.0, 0.0, embedding=embeddings[i])

    straight, straight_index = ADMISSIONS[name](2000, seed=7), Index()
    for i in range(400):
        straight.offer(entry(i), straight_index)

    first, first_index = ADMISSIONS[name](2000, seed=7), Index()
    for i in range(200):
        first.offer(entry(i), first_index)
    saved = json.loads(json.dumps({"admission": first.state(),
                                   "entries": [e.to_json() for e in first_index.entries.values()]}))
    resumed, resumed_index = ADMISSIONS[name](2000, seed=99), Index()
    for data in saved["entries"]:
        resumed_index.add(Entry.from_json(data))
    resumed.load_state(saved["admission"])
    resumed.rebuild(resumed_index)
    for i in range(200, 400):
        resumed.offer(entry(i), resumed_index)
    assert list(resumed_index.entries) == list(straight_index.entries)
