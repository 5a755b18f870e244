"""Admission rules alone, with fixed seeds; tolerances are 4 standard errors of the sample."""

import json
import sys

import numpy as np
import pytest

from replay_server.admission import (ADMISSIONS, Admission, Coverage, Fifo, RandomEvict, RankedIds,
                                      Reservoir)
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
    assert index.num_steps < capacity + lengths.max()  # a soft capacity: see Reservoir
    assert np.all(np.abs(share - 0.25) < tolerance), (share, tolerance)


def test_random_evict_reproduces_the_papers_skew_towards_recent_tasks():
    lengths, labels = task_sequence(np.random.default_rng(1))
    share = step_share(offer_all(RandomEvict(60_000, seed=0), lengths, labels))
    # The reference measured 5/9/24/62 % for random replacement.
    assert share[0] < 0.10 and share[3] > 0.5, share


class ListRandomEvict(Admission):
    """Random-evict as first written: a list of all older ids per victim."""

    def _victim(self, entry, index):
        older = [i for i in index.entries if i != entry.id]
        return older[self.rng.integers(len(older))]


def test_random_evict_draws_the_same_victims_as_a_list_of_the_older_ids():
    lengths = np.random.default_rng(9).integers(1, 120, 3000)
    fast, fast_index = RandomEvict(1000, seed=2), Index()
    listed, listed_index = ListRandomEvict(1000, seed=2), Index()
    for i, steps in enumerate(lengths.tolist()):
        assert (fast.offer(Entry(i, steps, {}, 0.0, 0.0), fast_index)
                == listed.offer(Entry(i, steps, {}, 0.0, 0.0), listed_index)), i
    assert list(fast_index.entries) == list(listed_index.entries)


def test_ranked_ids_pop_by_rank_like_a_list():
    rng = np.random.default_rng(10)
    ranked, listed = RankedIds([]), []
    for i in range(5000):
        if listed and rng.random() < 0.5:
            rank = int(rng.integers(len(listed)))
            assert ranked.pop(rank) == listed.pop(rank)
        else:
            ranked.append(i)
            listed.append(i)
        assert len(ranked) == len(listed)


def lines_run(call) -> int:
    """How many Python lines `call()` executes: work counted without a clock."""
    count = 0

    def trace(frame, event, arg):
        nonlocal count
        count += event == "line"
        return trace

    previous = sys.gettrace()
    sys.settrace(trace)
    try:
        call()
    finally:
        sys.settrace(previous)
    return count


def test_random_evict_work_per_victim_grows_slower_than_the_number_stored():
    def evict_all(stored):
        rule, index = RandomEvict(stored, seed=0), Index()
        for i in range(stored):
            rule.offer(Entry(i, 1, {}, 0.0, 0.0), index)
        return lines_run(lambda: rule.offer(Entry(stored, stored, {}, 0.0, 0.0), index))

    # One long episode evicts all `stored` one-step ones: 4x as many victims cost 4x the lines
    # at O(1) each, ~4.9x at O(log n) each, 16x at O(n) each (a list of the older ids).
    small, large = evict_all(500), evict_all(2000)
    assert large < 8 * small, (small, large)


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


def test_reservoir_keeps_the_same_fraction_of_short_and_long_episodes():
    # 2000 steps of 10-step episodes and 1950 of 150-step ones (15 % of the capacity) in random
    # order, over 1000 seeds. Keeping the top keys that fit kept 27.0 % of the short ones' steps
    # and 23.0 % of the long ones'.
    capacity, runs, long = 1000, 1000, 150
    offered = np.array([10] * 200 + [long] * 13)
    kept = {10: 0, long: 0}
    for seed in range(runs):
        lengths = np.random.default_rng(seed).permutation(offered)
        index = offer_all(Reservoir(capacity, seed), lengths)
        assert index.num_steps < capacity + long
        for entry in index.entries.values():
            kept[entry.steps] += 1
    counts = {steps: runs * np.sum(offered == steps) for steps in kept}
    rate = {steps: kept[steps] / counts[steps] for steps in kept}
    # Each length's kept fraction has at most a binomial standard error (episodes of one length
    # compete for the same room, so their count varies less), and the standard error of a
    # difference is at most the sum of the two, whatever their correlation.
    pooled = sum(kept.values()) / sum(counts.values())
    se = sum(np.sqrt(pooled * (1 - pooled) / count) for count in counts.values())
    assert abs(rate[long] - rate[10]) < 4 * se, (rate, se)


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


def test_coverage_keeps_an_outlier_that_arrived_first():
    # Its priority was once the median distance to no episode at all, 0: evicted first. The
    # next one's was its distance to the outlier alone (~20), so it outranked its like forever.
    rng = np.random.default_rng(8)
    outlier = np.full(16, 5.0, np.float32)
    similar = [(0.1 * rng.standard_normal(16)).astype(np.float32) for _ in range(200)]
    index = offer_all(Coverage(10 * 50, seed=0), [10] * 201, embeddings=[outlier, *similar])
    assert 0 in index.entries
    assert all(entry.key < 1 for entry in index.entries.values() if entry.id != 0)
    assert not any(entry.provisional for entry in index.entries.values())


@pytest.mark.parametrize("split", [3, 200])  # 3: coverage priorities still provisional
@pytest.mark.parametrize("name", sorted(ADMISSIONS))
def test_a_restored_rule_continues_exactly_like_an_uninterrupted_one(name, split):
    rng = np.random.default_rng(6)
    lengths = rng.integers(5, 40, 400)
    embed = EpisodeEmbedder((4,), seed=0)
    embeddings = [embed(rng.standard_normal((int(n), 4)).astype(np.float32)) for n in lengths]

    def entry(i):
        return Entry(i, int(lengths[i]), {}, 0.0, 0.0, embedding=embeddings[i])

    straight, straight_index = ADMISSIONS[name](2000, seed=7), Index()
    straight_evicted = [straight.offer(entry(i), straight_index) for i in range(400)]

    # Like the buffer's journal: each entry as it was when offered, the rule's state at the end.
    first, first_index, records = ADMISSIONS[name](2000, seed=7), Index(), {}
    for i in range(split):
        offered = entry(i)
        first.offer(offered, first_index)
        records[i] = offered.to_json()
    saved = json.loads(json.dumps({"admission": first.state(),
                                   "entries": [records[i] for i in first_index.entries]}))
    resumed, resumed_index = ADMISSIONS[name](2000, seed=99), Index()
    for data in saved["entries"]:
        resumed_index.add(Entry.from_json(data))
    resumed.load_state(saved["admission"])
    resumed.rebuild(resumed_index)
    resumed_evicted = [resumed.offer(entry(i), resumed_index) for i in range(split, 400)]
    assert resumed_evicted == straight_evicted[split:]
    assert ([(e.id, e.key, e.provisional) for e in resumed_index.entries.values()]
            == [(e.id, e.key, e.provisional) for e in straight_index.entries.values()])


def test_an_entry_recorded_before_provisional_priorities_reads_as_settled():
    data = Entry(3, 10, {}, 0.0, 0.0, key=0.5).to_json()
    assert "provisional" not in data and not Entry.from_json(data).provisional
    assert Entry.from_json(Entry(3, 10, {}, 0.0, 0.0, provisional=True).to_json()).provisional
