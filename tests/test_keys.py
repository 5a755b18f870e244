"""Episode ids, sampled row keys, UpdatePriorities, RemoveEpisodes and ResetTable: correct,
all-or-nothing, durable across SIGKILL, and rolled back when the journal fails."""

import shutil
import signal

import grpc
import numpy as np
import pytest

from tests.conftest import make_episode
from tests.faults import start_faulty_server  # noqa: F401 (a fixture)


def refused(call) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as error:
        call()
    return error.value.code(), error.value.details()


def tags_sampled(client, batches=5, **kwargs) -> set[int]:
    rows = [b["tag"][:, 0] for b in client.sample(32, 2, num_batches=batches, **kwargs)]
    return set(np.concatenate(rows).tolist())


def test_inserts_return_consecutive_ids_and_rows_carry_them(start_server):
    server = start_server("--admission", "fifo", capacity=35)
    with server.client() as client:
        first = client.insert([make_episode(10, tag=t) for t in range(3)])
        assert first.ids == [0, 1, 2]
        retry = client.insert([make_episode(10, tag=3)], insert_id="k")
        assert retry.ids == [3] and client.insert([make_episode(10)], insert_id="k").ids == [3]
        assert client.info()["num_episodes"] == 3  # id 0 evicted by FIFO
        for batch in client.sample(64, 4, num_batches=3):
            assert np.all(batch["episode_id"] == batch["tag"][:, 0])
            assert np.all(batch["episode_start"] == batch["step"][:, 0])
            assert set(batch["episode_id"].tolist()) <= {1, 2, 3}


def test_updated_priorities_steer_uncertainty_sampling_and_survive_sigkill(start_server):
    server = start_server("--sampling", "uncertainty", capacity=1000)
    with server.client() as client:
        ids = client.insert([make_episode(10, tag=t) for t in range(4)], scores=[1.0] * 4).ids
        assert tags_sampled(client) == {0, 1, 2, 3}
        assert client.update_priorities([ids[2], ids[3], 99], [0.0, 5.0, 1.0]) == (2, 1)
        assert client.update_priorities(ids[:2], [0.0, 0.0]) == (2, 0)
        assert tags_sampled(client) == {3}
    server.stop(signal.SIGKILL)
    restarted = start_server("--sampling", "uncertainty", data_dir=server.data_dir, capacity=1000)
    with restarted.client() as client:
        assert tags_sampled(client) == {3}


def test_prioritized_draws_follow_the_updated_scores(start_server):
    """Draws of 4 episodes with scores 1:2:3:4, 4096 rows: each count is within 5 standard
    deviations of n p (binomial), about 1 in 3 million by chance."""
    server = start_server("--sampling", "uncertainty", capacity=1000)
    with server.client() as client:
        ids = client.insert([make_episode(5, tag=t) for t in range(4)]).ids
        client.update_priorities(ids, [1.0, 2.0, 3.0, 4.0])
        rows = np.concatenate([b["episode_id"] for b in client.sample(1024, 2, num_batches=4)])
    p, n = np.array([0.1, 0.2, 0.3, 0.4]), len(rows)
    counts = np.bincount(rows - ids[0], minlength=4)
    assert np.all(np.abs(counts - n * p) <= 5 * np.sqrt(n * p * (1 - p))), counts


@pytest.mark.parametrize("ids,scores,names", [
    ([0, 1], [1.0], "scores"),
    ([0, 1], [1.0, -1.0], "scores[1]"),
    ([0, 1], [float("nan"), 1.0], "scores[0]"),
    ([0, 1], [1.0, float("inf")], "scores[1]"),
    ([1, 1], [1.0, 2.0], "episode_ids"),
])
def test_a_bad_priority_update_is_refused_by_name_and_changes_nothing(start_server, ids, scores,
                                                                      names):
    server = start_server("--sampling", "uncertainty", capacity=1000)
    with server.client(retries=0) as client:
        client.insert([make_episode(5, tag=t) for t in range(2)], scores=[0.0, 1.0])
        code, details = refused(lambda: client.update_priorities(ids, scores))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and names in details, details
        assert tags_sampled(client) == {1}


def test_removal_and_reset_are_durable_and_ids_keep_counting(start_server):
    server = start_server(capacity=1000)
    with server.client() as client:
        ids = client.insert([make_episode(5, tag=t) for t in range(5)]).ids
        assert client.remove([ids[0], ids[3], 1234]) == (2, 1)
        assert client.remove([ids[0]]) == (0, 1)
        assert tags_sampled(client) == {1, 2, 4}
        assert client.info()["num_episodes"] == 3
        assert len(list((server.data_dir / "episodes").iterdir())) == 3
    server.stop(signal.SIGKILL)
    server = start_server(data_dir=server.data_dir, capacity=1000)
    with server.client() as client:
        assert tags_sampled(client) == {1, 2, 4}
        assert client.reset() == 3 and client.reset() == 0
        info = client.info()
        assert (info["num_episodes"], info["num_steps"], info["episodes_received"]) == (0, 0, 5)
        assert client.insert([make_episode(5, tag=9)]).ids == [5]
    server.stop(signal.SIGKILL)
    server = start_server(data_dir=server.data_dir, capacity=1000)
    with server.client() as client:
        assert tags_sampled(client) == {9} and client.info()["num_episodes"] == 1
    assert list((server.data_dir / "episodes").iterdir()) == [
        server.data_dir / "episodes" / "000000000005.ep"]
    assert server.stop() == 0


def test_a_removed_episode_leaves_every_admission_rule_consistent(start_server):
    for admission in ("fifo", "reservoir", "coverage", "random-evict"):
        server = start_server("--admission", admission, data_dir=None, capacity=40)
        with server.client() as client:
            ids = client.insert([make_episode(10, tag=t) for t in range(4)]).ids
            client.remove(ids[1:3])
            client.insert([make_episode(10, tag=t) for t in range(4, 8)])  # evicts as usual
            info = client.info()
            assert info["num_steps"] <= 40 + (10 if admission == "reservoir" else 0), admission
            assert not tags_sampled(client) & {1, 2}, admission
        assert server.stop() == 0
        shutil.rmtree(server.data_dir)


@pytest.mark.parametrize("change", ["update_priorities", "remove", "reset"])
def test_a_change_the_journal_cannot_take_is_rolled_back(start_faulty_server, change):
    server = start_faulty_server("--sampling", "uncertainty", capacity=1000)
    with server.client(retries=0) as client:
        ids = client.insert([make_episode(5, tag=t) for t in range(3)], scores=[1.0] * 3).ids
        calls = {"update_priorities": lambda: client.update_priorities(ids, [0.0, 0.0, 1.0]),
                 "remove": lambda: client.remove(ids[:2]), "reset": lambda: client.reset()}
        server.faults.set({"op": "writev", "path": "journal-", "errno": "ENOSPC", "times": 1,
                           "fired": "hit"})
        code, details = refused(calls[change])
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "journal" in details
        assert tags_sampled(client) == {0, 1, 2} and client.info()["num_episodes"] == 3
        assert len(list((server.data_dir / "episodes").iterdir())) == 3
        calls[change]()  # the space is back
        expected = {"update_priorities": {2}, "remove": {2}, "reset": set()}[change]
        if expected:
            assert tags_sampled(client) == expected
        else:
            assert client.info()["num_episodes"] == 0
    assert server.stop() == 0


def test_too_many_ids_are_refused(start_server):
    server = start_server(capacity=1000)
    with server.client(retries=0) as client:
        code, details = refused(lambda: client.remove(list(range((1 << 20) + 1))))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "episode_ids" in details
        assert client.info()["limits"]["max_ids_per_request"] == 1 << 20
