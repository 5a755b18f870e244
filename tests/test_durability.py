"""kill -9 at any moment loses no acknowledged episode; junk in the data dir is never loaded."""

import signal
import threading
import time

import grpc
import numpy as np
import pytest

from tests.conftest import make_episode


def test_kill_9_during_inserts_loses_no_acknowledged_episode(start_server):
    server = start_server("--admission", "fifo", capacity=1_000_000)
    acknowledged, stop = [], threading.Event()

    def writer(worker):
        rng = np.random.default_rng(worker)
        with server.client(retries=0) as client:
            for i in range(100_000):
                if stop.is_set():
                    return
                uid = f"{worker}-{i}"
                try:
                    client.insert([make_episode(20, rng, obs_shape=(16, 16, 3))],
                                  metadata={"uid": uid})
                except grpc.RpcError:
                    return
                acknowledged.append(uid)

    threads = [threading.Thread(target=writer, args=(w,)) for w in range(2)]
    for t in threads:
        t.start()
    time.sleep(2.0)
    server.proc.send_signal(signal.SIGKILL)
    server.proc.wait()
    stop.set()
    for t in threads:
        t.join()
    assert len(acknowledged) > 20
    restarted = start_server(*server.flags, data_dir=server.data_dir, capacity=1_000_000)
    with restarted.client() as client:
        info = client.info(group_by="uid")
        stored = info["episodes_by_group"]
        assert set(acknowledged) <= set(stored)  # every acknowledged one is back
        assert all(count == 1 for count in stored.values())
        assert len(stored) <= len(acknowledged) + 2  # at most the in-flight ones besides
        batch = next(iter(client.sample(8, 20, num_batches=1)))
        assert np.all(np.diff(batch["step"], axis=1) == 1)
    assert list((server.data_dir / "incoming").iterdir()) == []


def test_half_written_and_stray_files_are_ignored(start_server):
    server = start_server(capacity=10_000)
    with server.client() as client:
        client.insert([make_episode(10, np.random.default_rng(i)) for i in range(4)])
    assert server.proc.send_signal(signal.SIGKILL) is None and server.proc.wait() != 0
    episodes = sorted((server.data_dir / "episodes").iterdir())
    assert len(episodes) == 4
    stray = server.data_dir / "episodes" / "000000000999.ep"  # a file no journal names
    stray.write_bytes(episodes[0].read_bytes())
    (server.data_dir / "incoming" / "half.tmp").write_bytes(b"\0" * 100)
    episodes[1].write_bytes(episodes[1].read_bytes()[:200])  # truncated under our feet
    journal = sorted(server.data_dir.glob("journal-*.log"))[-1]
    with open(journal, "ab") as f:
        f.write(b"\x10\x00\x00\x00garbage")  # a torn final record
    restarted = start_server(*server.flags, data_dir=server.data_dir)
    with restarted.client() as client:
        info = client.info()
        assert info["num_episodes"] == 3 and info["num_steps"] == 30
        assert info["episodes_received"] == 4
        for batch in client.sample(4, 10, num_batches=5):
            assert batch["valid"].all() and np.all(batch["step"] == np.arange(10))
        client.insert([make_episode(10)])  # the journal is appendable after the cut
        assert client.info()["num_episodes"] == 4
    assert not stray.exists() and list((server.data_dir / "incoming").iterdir()) == []


def test_reservoir_after_kill_and_restart_continues_like_an_uninterrupted_run(start_server,
                                                                             tmp_path):
    rng = np.random.default_rng(3)
    episodes = [make_episode(int(rng.integers(10, 50)), rng, tag=i) for i in range(80)]
    flags = ("--admission", "reservoir", "--seed", "11")

    def insert(server, chunk):
        with server.client() as client:
            for i in chunk:
                client.insert([episodes[i]], metadata={"tag": str(i)})

    straight = start_server(*flags, capacity=600, data_dir=tmp_path / "straight")
    insert(straight, range(80))
    interrupted = start_server(*flags, capacity=600, data_dir=tmp_path / "interrupted")
    insert(interrupted, range(40))
    interrupted.proc.send_signal(signal.SIGKILL)
    interrupted.proc.wait()
    resumed = start_server(*flags, capacity=600, data_dir=tmp_path / "interrupted")
    insert(resumed, range(40, 80))
    with straight.client() as a, resumed.client() as b:
        assert a.info(group_by="tag")["episodes_by_group"] == b.info(group_by="tag")["episodes_by_group"]


@pytest.mark.parametrize("admission", ["reservoir", "coverage"])
def test_an_episode_dropped_at_restart_is_never_chosen_for_eviction(start_server, admission):
    server = start_server("--admission", admission, capacity=40)
    with server.client() as client:
        client.insert([make_episode(10, np.random.default_rng(i)) for i in range(4)])
    server.proc.send_signal(signal.SIGKILL)
    server.proc.wait()
    for episode in sorted((server.data_dir / "episodes").iterdir()):
        episode.write_bytes(episode.read_bytes()[:200])  # every stored file truncated
    restarted = start_server(*server.flags, data_dir=server.data_dir)
    with restarted.client() as client:
        assert client.info()["num_episodes"] == 0
        for i in range(12):  # 120 steps through a 40-step buffer: every insert evicts
            client.insert([make_episode(10, np.random.default_rng(10 + i))])
        info = client.info()
        assert info["num_episodes"] == 4 and info["num_steps"] == 40
        for batch in client.sample(4, 10, num_batches=3):
            assert batch["valid"].all()
