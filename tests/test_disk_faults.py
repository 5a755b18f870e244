"""Disk faults at every step of insert, eviction, snapshot and Checkpoint, injected at the
os-call level in a real server process (tests/fault_server.py), plus a real file-size limit.

After each fault: memory and disk agree with the state before the failed request, the client
got an error naming the cause, the server recovers once the fault is gone (inserts, Checkpoint,
SIGTERM exit 0), and a restart holds exactly the acknowledged episodes.
"""

import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from replay_server.process import wait_listening
from replay_server.syncer import MAX_PENDING_SYNCS
from tests.conftest import ServerProcess, make_episode
from tests.faults import start_faulty_server  # noqa: F401 (a fixture)
from tests.test_hostile import open_files

CAPACITY = 100  # ten 10-step episodes: every insert below evicts


def insert(client, uid):
    return client.insert([make_episode(10, np.random.default_rng(len(uid)))],
                         metadata={"uid": uid})


def uids(client) -> dict[str, int]:
    return client.info(group_by="uid")["episodes_by_group"]


def state(client) -> dict:
    info = client.info(group_by="uid")
    return {k: info[k] for k in ("num_episodes", "num_steps", "episodes_received",
                                 "steps_received", "episodes_by_group")}


def full_server(start):
    server = start("--admission", "reservoir", capacity=CAPACITY)
    client = server.client(retries=0)
    for i in range(12):
        insert(client, f"a{i}")
    return server, client


def assert_restart_holds(start, server, expected: dict) -> None:
    restarted = start(*server.flags[2:], data_dir=server.data_dir, capacity=CAPACITY)
    with restarted.client() as client:
        assert uids(client) == expected
        batch = next(iter(client.sample(4, 10, num_batches=1)))
        assert np.all(np.diff(batch["step"], axis=1) == 1)
    assert restarted.stop() == 0


@pytest.mark.parametrize("rule,code,cause", [
    ({"op": "writev", "path": "incoming/", "errno": "ENOSPC"}, "RESOURCE_EXHAUSTED", "staging"),
    ({"op": "fdatasync", "path": "incoming/", "errno": "EIO"}, "UNAVAILABLE", "staging"),
    ({"op": "close", "path": "incoming/", "errno": "EIO"}, "UNAVAILABLE", "staging"),
    ({"op": "rename", "path": "incoming/", "errno": "EIO"}, "UNAVAILABLE", "moving episodes"),
    ({"op": "fsync", "path": "/episodes", "errno": "EIO"}, "UNAVAILABLE", "moving episodes"),
    ({"op": "writev", "path": "journal-", "errno": "ENOSPC"}, "RESOURCE_EXHAUSTED", "journal"),
    ({"op": "writev", "path": "journal-", "errno": "EFBIG"}, "RESOURCE_EXHAUSTED", "journal"),
    ({"op": "fdatasync", "path": "journal-", "errno": "EIO", "times": 1}, "UNAVAILABLE",
     "journal"),
])
def test_a_failed_insert_step_rolls_back_completely(start_faulty_server, rule, code, cause):
    server, client = full_server(start_faulty_server)
    before = state(client)
    episodes = set((server.data_dir / "episodes").iterdir())
    server.faults.set({"times": -1, **rule, "fired": "hit"})
    with pytest.raises(grpc.RpcError) as error:
        insert(client, "failed")
    server.faults.wait_fired("hit")
    assert error.value.code() == getattr(grpc.StatusCode, code), error.value.details()
    assert cause in error.value.details(), error.value.details()
    assert state(client) == before  # nothing evicted, nothing counted, nothing stored
    assert set((server.data_dir / "episodes").iterdir()) == episodes
    assert list((server.data_dir / "incoming").iterdir()) == []
    server.faults.clear()  # the space returns: no restart needed
    insert(client, "after")
    client.checkpoint()
    acknowledged = uids(client)
    assert "failed" not in acknowledged and "after" in acknowledged
    assert server.stop() == 0
    assert_restart_holds(start_faulty_server, server, acknowledged)


def test_a_commit_waits_for_its_staged_files_sync(start_faulty_server):
    """Staged files are fdatasync'd on the syncer's threads while the stream goes on; the
    commit (and so the acknowledgement) comes only after every one of them is on disk."""
    server, client = full_server(start_faulty_server)
    server.faults.set({"op": "fdatasync", "path": "incoming/", "delay": 1.0, "after": 1,
                       "fired": "slow"})
    start = time.monotonic()
    client.insert([make_episode(10, np.random.default_rng(i)) for i in range(3)])
    assert time.monotonic() - start >= 1.0
    assert server.faults.has_fired("slow")
    assert server.stop() == 0


def test_files_waiting_for_their_sync_are_bounded(start_faulty_server):
    """A slow disk holds at most MAX_PENDING_SYNCS staged files open (plus the one being
    written), however many episodes a stream sends."""
    server = start_faulty_server(capacity=10_000)
    server.faults.set({"op": "fdatasync", "path": "incoming/", "delay": 0.02, "times": -1})
    client = server.client()
    done = threading.Event()
    most = 0
    sender = threading.Thread(target=lambda: (client.insert(
        [make_episode(10, np.random.default_rng(i)) for i in range(150)]), done.set()))
    sender.start()
    while not done.is_set() and sender.is_alive():
        most = max(most, sum("/incoming/" in f for f in open_files(server)))
        time.sleep(0.005)
    sender.join()
    assert done.is_set()
    assert MAX_PENDING_SYNCS // 2 <= most <= MAX_PENDING_SYNCS + 1, most
    assert client.info()["num_episodes"] == 150
    assert server.stop() == 0


def test_an_undo_that_fails_stops_writing_safely(start_faulty_server):
    """The journal append's sync fails after the record reached the file, and truncating it
    back fails too: the server stops writing; the restart must not resurrect the insert."""
    server, client = full_server(start_faulty_server)
    acknowledged = uids(client)
    server.faults.set({"op": "fdatasync", "path": "journal-", "errno": "EIO", "times": 1},
                      {"op": "ftruncate", "path": "journal-", "errno": "EIO", "times": -1})
    with pytest.raises(grpc.RpcError) as error:
        insert(client, "failed")
    assert error.value.code() == grpc.StatusCode.UNAVAILABLE
    server.faults.clear()
    health = health_pb2_grpc.HealthStub(grpc.insecure_channel(server.address))
    assert health.Check(health_pb2.HealthCheckRequest()).status == \
        health_pb2.HealthCheckResponse.NOT_SERVING
    with pytest.raises(grpc.RpcError) as error:
        insert(client, "refused")
    assert error.value.code() == grpc.StatusCode.UNAVAILABLE
    assert "stopped writing" in error.value.details()
    assert uids(client) == acknowledged  # memory rolled back; sampling goes on
    assert next(iter(client.sample(2, 5, num_batches=1)))["valid"].all()
    assert server.stop() == 1  # no snapshot of a dir it no longer trusts
    log = server.proc.stderr.read()
    assert log.count("inserts are refused until a restart") == 1 and "Traceback" not in log
    assert_restart_holds(start_faulty_server, server, acknowledged)


@pytest.mark.parametrize("rule,cause", [
    ({"op": "open", "path": "journal-", "errno": "ENOSPC"}, "creating a new journal"),
    ({"op": "fsync", "path": "/replay", "errno": "EIO", "times": 1}, "creating a new journal"),
    ({"op": "writev", "path": "snapshot.json", "errno": "ENOSPC"}, "snapshot"),
    ({"op": "replace", "path": "snapshot.json", "errno": "EIO"}, "snapshot"),
])
def test_a_failed_checkpoint_changes_nothing_and_is_survivable(start_faulty_server, rule, cause):
    server, client = full_server(start_faulty_server)
    server.faults.set({"times": -1, **rule})
    with pytest.raises(grpc.RpcError) as error:
        client.checkpoint()
    assert error.value.code() in (grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE)
    assert cause in error.value.details(), error.value.details()
    insert(client, "during")  # inserts go on while snapshots fail
    server.faults.clear()
    client.checkpoint()
    insert(client, "after")
    acknowledged = uids(client)
    assert server.stop() == 0
    assert_restart_holds(start_faulty_server, server, acknowledged)


def test_sigterm_while_the_snapshot_fails_exits_1_and_loses_nothing(start_faulty_server):
    server, client = full_server(start_faulty_server)
    acknowledged = uids(client)
    server.faults.set({"op": "writev", "path": "snapshot.json", "errno": "ENOSPC", "times": -1})
    assert server.stop() == 1
    assert "final snapshot failed" in server.proc.stderr.read()
    assert_restart_holds(start_faulty_server, server, acknowledged)


def test_an_eviction_whose_unlink_fails_still_commits(start_faulty_server):
    server, client = full_server(start_faulty_server)
    server.faults.set({"op": "unlink", "path": "/episodes/", "errno": "EIO", "times": -1})
    insert(client, "evicting")
    server.faults.clear()
    acknowledged = uids(client)
    assert "evicting" in acknowledged or len(acknowledged) == 10
    assert server.stop() == 0
    assert_restart_holds(start_faulty_server, server, acknowledged)
    assert len(list((server.data_dir / "episodes").iterdir())) == sum(acknowledged.values())


def test_a_real_file_size_limit(tmp_path):
    """prlimit --fsize: writes past 256 KB fail with EFBIG (Python ignores SIGXFSZ)."""
    command = ["prlimit", f"--fsize={256 << 10}", sys.executable, "-m", "replay_server",
               "--port", "0", "--data-dir", str(tmp_path / "d"), "--capacity-steps", "10000"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    server = ServerProcess(proc, wait_listening(proc), tmp_path / "d")
    try:
        with server.client(retries=0) as client:
            client.insert([make_episode(10, obs_shape=(32, 32, 3))])
            big = make_episode(100, obs_shape=(32, 32, 3))  # ~300 KB
            with pytest.raises(grpc.RpcError) as error:
                client.insert([big])
            assert error.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "File too large" in error.value.details()
            client.insert([make_episode(10, obs_shape=(32, 32, 3))])
            assert client.info()["num_episodes"] == 2
            client.checkpoint()
        assert server.stop() == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_sampling_never_sees_an_episode_before_it_is_journaled(start_faulty_server):
    """The journal sync is slow and then fails: while it runs, samplers must not draw the
    episode (its insert is then refused, so it was never stored)."""
    server = start_faulty_server(capacity=10_000)
    with server.client(retries=0) as client:
        client.insert([make_episode(10, tag=1) for _ in range(3)])
        server.faults.set({"op": "fdatasync", "path": "journal-", "delay": 1.0, "errno": "EIO",
                           "times": 1, "fired": "sync"})
        errors = []

        def insert_new():
            try:
                client.insert([make_episode(10, tag=99)])
            except grpc.RpcError as e:
                errors.append(e.code())

        thread = threading.Thread(target=insert_new)
        thread.start()
        server.faults.wait_fired("sync")
        tags = np.concatenate([b["tag"] for b in client.sample(16, 5, num_batches=20)])
        thread.join()
        assert errors == [grpc.StatusCode.UNAVAILABLE]
        assert set(np.unique(tags)) == {1}
        client.insert([make_episode(10, tag=98)])
        tags = np.concatenate([b["tag"] for b in client.sample(16, 5, num_batches=20)])
        assert 98 in tags and 99 not in tags
