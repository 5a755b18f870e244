"""Insert retries store once: an idempotency key per stream, remembered durably."""

import socket
import threading

import grpc
import numpy as np
import pytest

from replay_server.client import ReplayClient
from tests.conftest import make_episode
from tests.faults import start_faulty_server  # noqa: F401 (a fixture)

SLOW_COMMIT = {"op": "fdatasync", "path": "journal-", "delay": 1.5, "times": 1,
               "fired": "committing"}


class DroppingProxy:
    """A TCP proxy in front of the server whose open connections can be cut at once."""

    def __init__(self, upstream: str):
        host, port = upstream.rsplit(":", 1)
        self._upstream = (host, int(port))
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.address = f"127.0.0.1:{self._listener.getsockname()[1]}"
        self._sockets, self._lock = [], threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            try:
                downstream, _ = self._listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self._upstream)
            with self._lock:
                self._sockets += [downstream, upstream]
            for a, b in ((downstream, upstream), (upstream, downstream)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(source, sink):
        try:
            while data := source.recv(1 << 16):
                sink.sendall(data)
        except OSError:
            pass

    def drop_all(self):
        with self._lock:
            for s in self._sockets:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
            self._sockets.clear()

    def close(self):
        self._listener.close()
        self.drop_all()


def test_a_connection_dropped_after_commit_is_retried_without_a_second_copy(
        start_faulty_server):
    server = start_faulty_server(capacity=1000)
    proxy = DroppingProxy(server.address)
    server.faults.set(SLOW_COMMIT)
    result = {}
    with server.client() as direct, ReplayClient(proxy.address, retries=5, backoff=0.05) as client:
        thread = threading.Thread(target=lambda: result.update(
            r=client.insert([make_episode(10)], metadata={"uid": "once"})))
        thread.start()
        server.faults.wait_fired("committing")  # the server is inside the journal sync
        proxy.drop_all()  # the response can no longer arrive: the client retries
        thread.join(30)
        assert result["r"].duplicate and result["r"].received == 1
        assert direct.info(group_by="uid")["episodes_by_group"] == {"once": 1}
    proxy.close()


def test_a_retry_with_the_same_id_after_a_deadline_stores_nothing_also_after_restart(
        start_faulty_server):
    server = start_faulty_server(capacity=1000)
    server.faults.set(SLOW_COMMIT)
    episodes = [make_episode(10, np.random.default_rng(i)) for i in range(3)]
    with server.client(retries=0) as client:
        with pytest.raises(grpc.RpcError) as error:
            client.insert(episodes, insert_id="run-7/batch-1", timeout=0.5)
        assert error.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        again = client.insert(episodes, insert_id="run-7/batch-1")  # waits for the first commit
        assert again.duplicate and (again.received, again.admitted) == (3, 3)
        assert client.info()["num_episodes"] == 3
        fresh = client.insert(episodes)  # a new call is a new insert
        assert not fresh.duplicate and client.info()["num_episodes"] == 6
    assert server.stop() == 0
    restarted = start_faulty_server(*server.flags[2:], data_dir=server.data_dir, capacity=1000)
    with restarted.client() as client:
        assert client.insert(episodes, insert_id="run-7/batch-1").duplicate
        assert client.info()["num_episodes"] == 6


def test_insert_ids_are_bounded(start_faulty_server):
    server = start_faulty_server("--dedup-window", "2", capacity=1000)
    with server.client() as client:
        with pytest.raises(grpc.RpcError) as error:
            client.insert([make_episode(5)], insert_id="x" * 129)
        assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "insert_id" in error.value.details() and "128" in error.value.details()
        for key in ("a", "b", "c"):
            client.insert([make_episode(5)], insert_id=key)
        assert client.insert([make_episode(5)], insert_id="c").duplicate
        assert not client.insert([make_episode(5)], insert_id="a").duplicate  # out of the window
