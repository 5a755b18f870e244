"""Undo points: offers rolled back (a commit whose journal write failed) leave no trace."""

import json

import numpy as np
import pytest

from replay_server.admission import ADMISSIONS, Coverage
from replay_server.index import Entry, Index


def episodes(seed, max_steps):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, max_steps, 1000)
    embeddings = rng.standard_normal((1000, 8)).astype(np.float32)
    return lambda i, at: Entry(i, int(lengths[at]), {}, 0.0, 0.0, embedding=embeddings[at])


def memory(rule, index):
    """Everything later offers depend on."""
    return (list(index.entries), index.num_steps, json.dumps(rule.state()),
            [(e.id, e.key, e.provisional) for e in index.entries.values()])


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("name", sorted(ADMISSIONS))
def test_offers_rolled_back_leave_no_trace(name, seed):
    rng = np.random.default_rng(seed)
    kept, doomed = episodes(seed + 100, 60), episodes(seed + 200, 400)  # doomed: some evict many
    failed, straight = ADMISSIONS[name](500, seed=1), ADMISSIONS[name](500, seed=1)
    failed_index, straight_index = Index(), Index()
    next_id, next_kept = 0, 0
    for commit in range(150):
        size = int(rng.integers(1, 5))
        if rng.random() < 0.3:  # a commit whose journal write fails, reusing the ids after it
            point, token = failed_index.undo_point(), failed.undo_point(failed_index)
            before, version = memory(failed, failed_index), failed_index.version
            for i in range(size):
                failed.offer(doomed(next_id + i, 5 * commit + i), failed_index)
            failed_index.rollback(point)
            failed.rollback(token, failed_index)
            assert memory(failed, failed_index) == before
            assert failed_index.version > version
            continue
        failed_index.undo_point(), failed.undo_point(failed_index)  # succeeds: never rolled back
        for i in range(size):
            assert (failed.offer(kept(next_id, next_kept), failed_index)
                    == straight.offer(kept(next_id, next_kept), straight_index))
            next_id, next_kept = next_id + 1, next_kept + 1
        assert memory(failed, failed_index) == memory(straight, straight_index)


def test_only_the_latest_undo_point_can_be_rolled_back_to():
    index = Index()
    stale = index.undo_point()
    index.undo_point()
    with pytest.raises(ValueError, match="latest"):
        index.rollback(stale)


@pytest.mark.parametrize("name", sorted(ADMISSIONS))
def test_an_undo_point_costs_nothing_per_stored_episode(name):
    rule, index, entry = ADMISSIONS[name](10**9, seed=0), Index(), episodes(0, 60)
    for i in range(1000):
        rule.offer(entry(i, i), index)
    assert not index.undo_point().changes
    token = rule.undo_point(index)  # the rng state, plus coverage's few revisable priorities
    assert len(token.get("revisable", [])) <= Coverage.settled_after
    assert len(json.dumps(token)) < 2000
