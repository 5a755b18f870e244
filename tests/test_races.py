"""Calls that end, or overlap a slow disk, at the worst moment (faults from tests/faults.py)."""

import threading
import time

import grpc
import numpy as np
import pytest

from replay_server.buffer import ReplayBuffer
from replay_server.config import TableConfig
from replay_server.errors import Unavailable
from replay_server.storage import Journal
from tests.conftest import make_episode
from tests.faults import start_faulty_server  # noqa: F401 (a fixture)


def test_inserts_cancelled_while_staging_leave_nothing_behind(start_faulty_server):
    """Deadlines expiring while episodes are validated and embedded (coverage's ConvLSTM, tens
    of ms each): the discard used to run before the late write, which
    then stayed in incoming/ with its bytes reserved, so after a few such calls every insert
    was refused until a restart."""
    server = start_faulty_server("--admission", "coverage", capacity=400)
    episode = make_episode(100, obs_shape=(64, 64, 3))  # 1.2 MB: a quarter of the staging limit
    with server.client(retries=0) as client:
        client.insert([episode])
        cancelled = 0
        for timeout in (0.05, 0.1, 0.15, 0.2, 0.05, 0.1, 0.15, 0.2):
            try:
                client.insert([episode] * 4, timeout=timeout)
            except grpc.RpcError as error:
                assert error.code() == grpc.StatusCode.DEADLINE_EXCEEDED
                cancelled += 1
        assert cancelled >= 3
        time.sleep(1.0)
        assert client.insert([episode]).admitted == 1  # RESOURCE_EXHAUSTED when bytes leaked
    incoming = server.data_dir / "incoming"
    deadline = time.monotonic() + 5  # the last cancelled write may still be under way
    while list(incoming.iterdir()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list(incoming.iterdir()) == []


def test_a_sampler_waits_while_the_only_stored_episodes_are_being_replaced(start_faulty_server):
    """FIFO with room for one episode: while the commit that evicts it syncs, no durable
    episode is left. A new sample call must wait for the commit, not fail as 'empty'."""
    server = start_faulty_server(capacity=10)
    with server.client(retries=0) as client:
        client.insert([make_episode(10, tag=1)])
        server.faults.set({"op": "fdatasync", "path": "journal-", "delay": 0.8, "times": 1,
                           "fired": "sync"})
        inserting = threading.Thread(target=client.insert, args=([make_episode(10, tag=2)],))
        inserting.start()
        server.faults.wait_fired("sync")
        batch = next(iter(client.sample(4, 5, num_batches=1)))
        inserting.join()
        assert np.all(batch["tag"] == 2)


def test_a_failed_journal_close_at_checkpoint_is_survivable(start_faulty_server):
    server = start_faulty_server(capacity=1000)
    with server.client(retries=0) as client:
        client.insert([make_episode(10)], metadata={"uid": "a"})
        server.faults.set({"op": "close", "path": "journal-", "errno": "EIO", "times": 1,
                           "fired": "close"})
        client.checkpoint()  # the old journal's records were synced when appended
        server.faults.wait_fired("close")
        client.insert([make_episode(10)], metadata={"uid": "b"})
        client.checkpoint()
        assert client.info(group_by="uid")["episodes_by_group"] == {"a": 1, "b": 1}
    assert server.stop() == 0
    restarted = start_faulty_server(data_dir=server.data_dir, capacity=1000)
    with restarted.client() as client:
        assert client.info(group_by="uid")["episodes_by_group"] == {"a": 1, "b": 1}


def test_a_cancelled_streams_pending_syncs_do_not_hold_up_the_next_insert(start_faulty_server):
    """A stream cancelled with 64 files waiting for a slow disk: they are closed unsynced (the
    stream is discarded), so the next stream's commit waits for its own file, not for theirs."""
    server = start_faulty_server(capacity=10_000)
    server.faults.set({"op": "fdatasync", "path": "incoming/", "delay": 0.3, "times": -1})
    with server.client(retries=0) as client:
        try:
            client.insert([make_episode(10, np.random.default_rng(i)) for i in range(100)],
                          timeout=1.0)
        except grpc.RpcError as error:
            assert error.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        start = time.monotonic()
        client.insert([make_episode(10)])
        # 64 waiting syncs of 0.3 s on 2 threads would take 9.6 s
        assert time.monotonic() - start < 3.0
        assert client.info()["num_episodes"] == 1
    assert server.stop() == 0


def test_a_table_closed_under_a_late_stream_refuses_its_commit(tmp_path):
    """The server closes tables only after draining; a stream that still commits after that
    (a buffer used directly) is refused, and neither journal nor incoming/ keep anything."""
    buffer = ReplayBuffer(TableConfig(capacity_steps=1000), tmp_path)
    stream = buffer.insert_stream()
    stream.add(make_episode(10), {}, 0.0, "episodes[0]")
    buffer.close()
    with pytest.raises(Unavailable, match="the table is closed"):
        stream.commit()
    assert list((tmp_path / "incoming").iterdir()) == []
    assert buffer.info()["num_episodes"] == 0
    assert not any(record.get("entries") for journal in tmp_path.glob("journal-*.log")
                   for record in Journal.read(journal)[0])
