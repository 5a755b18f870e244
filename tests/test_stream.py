"""SampleStream's bounded run-ahead, the window rules, and the client's background writer."""

import queue
import signal
import threading
import time

import grpc
import numpy as np
import pytest

from replay_server.proto import replay_pb2, replay_pb2_grpc
from tests.conftest import make_episode, wait_until


def sampled(client) -> int:
    return client.info()["batches_sampled"]


def open_raw_stream(server, **request):
    """A SampleStream driven by hand: returns (responses, acks queue; None ends the requests)."""
    stub = replay_pb2_grpc.ReplayServiceStub(grpc.insecure_channel(server.address))
    acks = queue.Queue()

    def requests():
        yield replay_pb2.SampleStreamRequest(request=replay_pb2.SampleSequencesRequest(**request))
        while (taken := acks.get()) is not None:
            yield replay_pb2.SampleStreamRequest(batches_taken=taken)

    return stub.SampleStream(requests()), acks


def test_the_server_sends_at_most_prefetch_batches_beyond_the_acknowledged(start_server):
    server = start_server(capacity=1000)
    with server.client() as client:
        client.insert([make_episode(10)])
        responses, acks = open_raw_stream(server, batch_size=2, sequence_length=4,
                                          prefetch_batches=3)
        assert wait_until(lambda: sampled(client) == 3)
        time.sleep(0.5)
        assert sampled(client) == 3  # nothing acknowledged: it waits
        next(responses)
        acks.put(2)
        assert wait_until(lambda: sampled(client) == 5)
        time.sleep(0.3)
        assert sampled(client) == 5
        acks.put(None)  # the client closes its side: the stream ends once the credit is spent
        assert len(list(responses)) == 4
        assert sampled(client) == 5


@pytest.mark.parametrize("request_fields,ack,names", [
    ({"prefetch_batches": 65}, None, "prefetch_batches"),
    ({"prefetch_batches": -1}, None, "prefetch_batches"),
    ({"windows": 7}, None, "windows"),
    ({}, 5, "batches_taken"),
    ({}, -1, "batches_taken"),
    ({}, 0, "batches_taken"),  # acknowledges nothing: a flood of them would cost CPU for nothing
])
def test_bad_stream_requests_are_refused_by_name(start_server, request_fields, ack, names):
    server = start_server(capacity=1000)
    with server.client() as client:
        client.insert([make_episode(10)])
        responses, acks = open_raw_stream(server, batch_size=2, sequence_length=4,
                                          **request_fields)
        if ack is not None:
            next(responses)
            acks.put(ack)
        with pytest.raises(grpc.RpcError) as error:
            list(responses)
        acks.put(None)
        assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert names in error.value.details()


def test_the_client_runs_at_most_prefetch_batches_ahead_and_reads_little_after_sigterm(
        start_server):
    """The issue's case: after SIGTERM a client kept reading 2,613 stale batches for 25 s."""
    server = start_server("--grace", "1", capacity=1000)
    with server.client(retries=0) as client:
        client.insert([make_episode(3)])
        batches = client.sample(1, 2, prefetch=2)
        for taken in range(1, 6):
            next(batches)
            assert wait_until(lambda: sampled(client) == taken + 2)
            time.sleep(0.1)
            assert sampled(client) == taken + 2
    server.proc.send_signal(signal.SIGTERM)
    stale = 0
    with pytest.raises(grpc.RpcError):
        for _ in batches:
            stale += 1
    batches.close()
    assert stale <= 2
    assert server.proc.wait(30) == 0


def test_inside_windows_draw_every_transition_equally_often(start_server):
    """Episodes of 3 and 10 steps, L = 2: 11 transitions. Inside: each 1/11 (the short
    episode's 2 of 11 draws); overlapping moves windows in, so each episode's first and last
    transitions are drawn about twice as often as a middle one. n = 8192 rows; bounds of 5
    binomial standard deviations."""
    server = start_server(capacity=1000)
    with server.client() as client:
        client.insert([make_episode(3, tag=0), make_episode(10, tag=1)])
        counts = {}
        for windows in ("inside", "overlapping"):
            rows = [np.stack([b["tag"][:, 0], b["episode_start"]], 1)
                    for b in client.sample(2048, 2, num_batches=4, windows=windows)]
            rows = np.concatenate(rows)
            assert np.all(rows[:, 1] <= np.where(rows[:, 0] == 0, 1, 8))  # windows fit
            counts[windows] = {(int(t), int(s)): int(c) for (t, s), c in
                               zip(*np.unique(rows, axis=0, return_counts=True))}
    n = 8192
    p = 1 / 11
    assert set(counts["inside"]) == {(0, 0), (0, 1), *((1, s) for s in range(9))}
    for count in counts["inside"].values():
        assert abs(count - n * p) <= 5 * np.sqrt(n * p * (1 - p)), counts["inside"]
    long_episode = counts["overlapping"]
    assert long_episode[(1, 0)] > 1.6 * long_episode[(1, 4)]
    assert long_episode[(1, 8)] > 1.6 * long_episode[(1, 4)]


def test_inside_windows_need_an_episode_long_enough(start_server):
    server = start_server(capacity=1000)
    with server.client(retries=0) as client:
        client.insert([make_episode(3)])
        with pytest.raises(grpc.RpcError) as error:
            next(iter(client.sample(2, 5, num_batches=1, windows="inside")))
        assert error.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "sequence_length" in error.value.details()
        assert next(iter(client.sample(2, 5, num_batches=1)))["valid"].sum() == 6
        with pytest.raises(ValueError, match="windows"):
            client.sample(2, 5, windows="sideways")


def test_the_writer_inserts_in_the_background_in_batches(start_server):
    server = start_server(capacity=10_000)
    with server.client() as client:
        with client.writer(max_queued=8, max_batch=4) as writer:
            for tag in range(20):
                writer.insert(make_episode(5, tag=tag), metadata={"k": str(tag % 2)})
            ids = writer.flush()
            writer.insert(make_episode(5, tag=20), score=2.0)
        assert ids == list(range(20))
        info = client.info(group_by="k")
        assert info["num_episodes"] == 21 and info["episodes_by_group"] == {"0": 10, "1": 10, "": 1}
        batch = next(iter(client.sample(64, 5, num_batches=1)))
        assert np.all(batch["episode_id"] == batch["tag"][:, 0])
        with pytest.raises(ValueError, match="closed"):
            writer.insert(make_episode(5))


def test_the_writer_surfaces_a_failed_send_on_the_next_call(start_server):
    server = start_server("--table", "side:capacity_steps=100", capacity=10_000)
    with server.client(retries=0) as client:
        writer = client.writer(table="nope")
        writer.insert(make_episode(5))
        with pytest.raises(grpc.RpcError) as error:
            writer.flush()
        assert error.value.code() == grpc.StatusCode.NOT_FOUND
        assert writer.flush() == []  # raised once
        writer.close()
        with client.writer(table="side") as good:
            good.insert(make_episode(5))
            assert good.flush() == [0]
            good.insert({"obs": np.zeros((5, 2), np.uint8), "valid": np.ones(5, bool)})
            with pytest.raises(grpc.RpcError) as error:
                good.close()
        assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "valid" in error.value.details()
        assert client.info(table="side")["num_episodes"] == 1


def test_closing_a_sample_iterator_stops_it_promptly_from_any_thread(start_server):
    server = start_server("--min-steps", "1", capacity=1000)  # an empty table waits
    with server.client() as client:
        client.insert([make_episode(5)])
        for _ in range(5):  # closed before its stream opened, the thread used to open it anyway
            batches = client.sample(2, 2)
            start = time.monotonic()
            batches.close()
            assert time.monotonic() - start < 2 and not batches._thread.is_alive()
            with pytest.raises(StopIteration):
                next(batches)
        batches = client.sample(2, 2, prefetch=1)
        next(batches)
        client.reset()  # nothing left to sample: a blocked next() waits ...
        waiting = []
        consumer = threading.Thread(target=lambda: waiting.append(list(batches)))
        consumer.start()
        time.sleep(0.5)
        batches.close()  # ... until another thread closes the iterator
        consumer.join(5)
        assert not consumer.is_alive() and len(waiting) == 1


def test_sigterm_does_not_wait_for_a_stream_that_is_not_acknowledging(start_server):
    server = start_server("--grace", "20", capacity=1000)
    with server.client() as client:
        client.insert([make_episode(5)])
        batches = client.sample(2, 2, prefetch=1)
        next(batches)  # acknowledged; the server sends one more, then waits for credit
        assert wait_until(lambda: sampled(client) == 2)
        start = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        assert server.proc.wait(30) == 0
        assert time.monotonic() - start < 5  # it used to wait out the whole grace
        batches.close()


def test_the_writer_copies_episodes_and_bounds_a_flush(start_server):
    server = start_server(capacity=1000)
    with server.client() as client:
        writer = client.writer(timeout=5.0)
        episode = make_episode(5, tag=7)
        writer.insert(episode)
        episode["tag"][:] = -1  # an agent reusing its buffers
        writer.flush()
        assert np.all(next(iter(client.sample(4, 5, num_batches=1)))["tag"] == 7)
        server.proc.send_signal(signal.SIGSTOP)
        try:
            writer.insert(make_episode(5))
            with pytest.raises(TimeoutError, match="not sent"):
                writer.flush(timeout=1.0)
        finally:
            server.proc.send_signal(signal.SIGCONT)
        writer.close(timeout=10)


def test_closing_a_writer_with_a_stuck_send_and_a_full_queue_keeps_its_timeout(start_server):
    server = start_server(capacity=1000)
    with server.client(retries=0) as client:
        writer = client.writer(max_queued=2, max_batch=1)
        writer.insert(make_episode(5))
        writer.flush()
        server.proc.send_signal(signal.SIGSTOP)  # connected, answering nothing
        try:
            for _ in range(3):  # one in flight, two queued: the queue is full
                writer.insert(make_episode(5))
            start = time.monotonic()
            with pytest.raises(TimeoutError):
                writer.close(timeout=1.0)
            assert time.monotonic() - start < 5
        finally:
            server.proc.send_signal(signal.SIGCONT)
