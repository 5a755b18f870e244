"""Episodes held in memory (`--cache-mb`): batches identical to those read from files, bounded
by the budget, restored on start, and dropped with their episodes."""

import signal

import grpc
import numpy as np
import pytest

from tests.conftest import make_episode


def first_batches(server, count=3):
    with server.client() as client:
        return list(client.sample(8, 6, num_batches=count))


def test_cached_and_file_batches_are_identical_and_survive_a_restart(start_server, tmp_path):
    rng = np.random.default_rng(0)
    episodes = [make_episode(int(n), rng, tag=t) for t, n in enumerate(rng.integers(3, 20, 12))]
    batches = {}
    for cache_mb in ("256", "0", "0.01"):  # all, none, a few episodes (of about 3 KB each)
        server = start_server("--cache-mb", cache_mb, "--seed", "5",
                              data_dir=tmp_path / cache_mb, capacity=1000)
        with server.client() as client:
            client.insert(episodes[:6])
            client.insert(episodes[6:])
        batches[cache_mb] = first_batches(server)
        server.stop(signal.SIGKILL)
        restarted = start_server("--cache-mb", cache_mb, "--seed", "5",
                                 data_dir=tmp_path / cache_mb, capacity=1000)
        batches[cache_mb + " restarted"] = first_batches(restarted)
        assert restarted.stop() == 0
    reference = batches["0"]
    for label, got in batches.items():
        for a, b in zip(got, reference):
            assert a.keys() == b.keys(), label
            for name in a:
                np.testing.assert_array_equal(a[name], b[name], err_msg=f"{label}: {name}")


def test_cached_rows_hold_no_files_and_removed_episodes_leave_the_cache(start_server, tmp_path):
    for cache_mb, refused in (("256", False), ("0", True)):
        server = start_server("--cache-mb", cache_mb, "--max-sample-files", "1",
                              data_dir=tmp_path / cache_mb, capacity=1000)
        with server.client(retries=0) as client:
            ids = client.insert([make_episode(10, tag=t) for t in range(4)]).ids
            if refused:  # a batch from 4 files, 1 allowed
                with pytest.raises(grpc.RpcError) as error:
                    next(iter(client.sample(16, 4, num_batches=1)))
                assert error.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
                assert "--max-sample-files" in error.value.details()
            else:
                client.remove(ids[:3])
                batch = next(iter(client.sample(16, 4, num_batches=1)))
                assert np.all(batch["tag"] == 3)
        assert server.stop() == 0


def test_the_cache_budget_counts_staged_copies_and_is_given_back(start_server):
    """A budget of 0.05 MiB holds about 28 of these 1.8 KB episodes: never more, whether they
    come in one stream or many, and refused or removed episodes give their bytes back."""
    server = start_server("--cache-mb", "0.05", capacity=100_000)
    limit = int(0.05 * 2**20)
    with server.client(retries=0) as client:
        client.insert([make_episode(10, tag=t) for t in range(100)])  # one stream
        info = client.info()
        assert info["limits"]["cache_bytes"] == limit and 0 < info["cached_bytes"] <= limit
        full = info["cached_bytes"]
        for _ in range(5):  # streams refused at their last episode stage copies first
            with pytest.raises(grpc.RpcError):
                client.insert([make_episode(10)] * 20 + [{"valid": np.ones(10, bool)}])
        assert client.info()["cached_bytes"] == full
        assert client.reset() == 100 and client.info()["cached_bytes"] == 0
        client.insert([make_episode(10, tag=t) for t in range(100)])
        assert client.info()["cached_bytes"] == full  # every byte came back
        batch = next(iter(client.sample(64, 10, num_batches=1)))
        assert np.all(batch["episode_id"] - 100 == batch["tag"][:, 0])  # cached or not, right rows
    assert server.stop() == 0
