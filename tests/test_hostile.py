"""Requests meant to hurt: each gets a fast, specific status and costs the server nothing."""

import contextlib
import os
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from replay_server import wire
from replay_server.proto import replay_pb2, replay_pb2_grpc
from replay_server.tensors import to_tensor
from tests.conftest import make_episode


def stub_for(server, message_mb=16):
    channel = grpc.insecure_channel(server.address, [
        ("grpc.max_receive_message_length", message_mb << 20),
        ("grpc.max_send_message_length", 64 << 20)])
    return replay_pb2_grpc.ReplayServiceStub(channel)


def open_files(server) -> list[str]:
    """The files of its data dir the server holds open (episodes, journal): what a leak keeps.
    Sockets are left out: a client channel of an earlier test on a reused port reconnects when
    its backoff says, whatever the server under test does."""
    fd_dir, data = f"/proc/{server.proc.pid}/fd", str(server.data_dir.resolve())
    targets = []
    for fd in os.listdir(fd_dir):
        with contextlib.suppress(FileNotFoundError):  # closed while listed
            targets.append(os.readlink(f"{fd_dir}/{fd}"))
    return sorted(t for t in targets if t.startswith(data))


def open_fds(server) -> int:
    return len(open_files(server))


def refused(call, code, *names, within=1.0):
    """Runs call, expects status `code` with every name in its details, in under `within` s."""
    start = time.monotonic()
    with pytest.raises(grpc.RpcError) as error:
        call()
    took = time.monotonic() - start
    assert error.value.code() == code, error.value.details()
    for name in names:
        assert name in error.value.details(), error.value.details()
    assert took < within, (took, error.value.details())


def raw_insert(stub, *episodes, insert_id=""):
    return stub.InsertEpisodes(iter([replay_pb2.InsertEpisodesRequest(
        episodes=list(episodes), insert_id=insert_id)]), timeout=30)


def episode_message(fields, metadata=None, score=0.0):
    return replay_pb2.Episode(fields={k: to_tensor(v) for k, v in fields.items()},
                              metadata=metadata or {}, score=score)


@pytest.fixture
def seeded(start_server):
    server = start_server("--max-sample-files", "64", "--cache-mb", "0", capacity=5_000)  # files, not memory
    client = server.client()
    client.insert([make_episode(20, np.random.default_rng(i), tag=i) for i in range(100)])
    stub = stub_for(server)
    stub.GetInfo(replay_pb2.GetInfoRequest())  # its connection is open before fds are counted
    yield server, client, stub
    client.close()


@pytest.mark.parametrize("fields,names", [
    ({"batch_size": 2**31 - 1}, ["batch_size", "4096", "--max-sample-rows"]),
    ({"batch_size": 10**8}, ["batch_size", "4096"]),
    ({"batch_size": 70_000}, ["batch_size", "4096"]),
    ({"sequence_length": 10**9}, ["sequence_length", "5000"]),
    ({"sequence_length": 2**31 - 1}, ["sequence_length"]),
    ({"timeout_seconds": float("nan")}, ["timeout_seconds"]),
])
def test_oversized_sample_requests_are_refused_at_once(seeded, fields, names):
    server, client, stub = seeded
    before, fds = client.info(), open_fds(server)
    request = replay_pb2.SampleSequencesRequest(**{"batch_size": 4, "sequence_length": 8,
                                                   "num_batches": 1, **fields})
    refused(lambda: list(stub.SampleSequences(request, timeout=10)),
            grpc.StatusCode.INVALID_ARGUMENT, *names)
    after = client.info()
    assert after["steps_sampled"] == before["steps_sampled"]
    assert open_fds(server) == fds
    assert next(iter(client.sample(4, 8, num_batches=1)))["valid"].any()


def test_a_batch_needing_more_files_than_allowed_is_refused_and_leaks_none(seeded):
    """Today's server opened one fd per row and, at EMFILE, never closed those already open:
    every later insert and sample failed. Now files are bounded per batch in flight."""
    server, client, stub = seeded
    fds = open_fds(server)
    request = replay_pb2.SampleSequencesRequest(batch_size=4096, sequence_length=8, num_batches=1)
    refused(lambda: list(stub.SampleSequences(request, timeout=10)),
            grpc.StatusCode.RESOURCE_EXHAUSTED, "--max-sample-files", "64")
    assert open_fds(server) == fds
    client.insert([make_episode(20, tag=500)])
    assert next(iter(client.sample(32, 8, num_batches=1)))["valid"].all()


def test_a_huge_num_batches_is_just_a_long_stream(seeded):
    server, client, stub = seeded
    fds = open_fds(server)
    stream = stub.SampleSequences(replay_pb2.SampleSequencesRequest(
        batch_size=4, sequence_length=8, num_batches=2**31 - 1))
    for _ in range(3):
        next(stream)
    stream.cancel()
    deadline = time.monotonic() + 30  # generous: a full suite on 2 cores once took over 5 s
    while len(left := open_files(server)) > fds and time.monotonic() < deadline:
        time.sleep(0.05)
    # the cancelled stream's batch files are closed
    assert len(left) == fds, left


@pytest.mark.parametrize("shape,names", [
    ([5, 0, 2**60], ["shape", str(2**31 - 1)]),
    ([5, 1, 1, 1, 1, 1, 1, 1, 0], ["shape", "9 dimensions", "at most 8"]),
    ([5, 0, 2**30, 2**30], ["shape", "elements"]),
    ([5, -1], ["shape"]),
])
def test_absurd_shapes_are_refused_before_they_fix_a_signature(start_server, shape, names):
    server = start_server(capacity=1000)
    stub = stub_for(server)
    episode = episode_message(make_episode(5))
    episode.fields["action"].CopyFrom(replay_pb2.Tensor(dtype="float32", shape=shape, data=b""))
    refused(lambda: raw_insert(stub, episode), grpc.StatusCode.INVALID_ARGUMENT,
            "episodes[0].fields['action'].shape", *names)
    with server.client() as client:
        assert client.info()["signature"] == {}
        client.insert([make_episode(5)])
        assert next(iter(client.sample(2, 4, num_batches=1)))["valid"].all()


def test_metadata_is_bounded_counted_and_group_by_always_answers(start_server):
    server = start_server("--max-message-mb", "2", capacity=100_000)
    stub = stub_for(server)
    fields = {"x": np.zeros(1, np.float32)}
    refused(lambda: raw_insert(stub, episode_message(fields, {"k": "v" * 1_000_000})),
            grpc.StatusCode.INVALID_ARGUMENT, "episodes[0].metadata", "4096",
            "--max-metadata-bytes")
    refused(lambda: raw_insert(stub, episode_message(fields, {str(i): "" for i in range(33)})),
            grpc.StatusCode.INVALID_ARGUMENT, "episodes[0].metadata", "33 keys",
            "--max-metadata-keys")
    # 3000 distinct 1000-byte values: ~6 MB of group keys, three times the message limit.
    values = [f"{i:04d}" + "x" * 996 for i in range(3000)]
    with server.client() as client:
        client.insert([fields] * 3000, metadata=[{"uid": v} for v in values])
        info = client.info(group_by="uid")
    assert info["num_episodes"] == 3000
    assert info["metadata_bytes"] == 3000 * (3 + 1000)
    assert 0 < len(info["episodes_by_group"]) < 3000
    assert len(info["episodes_by_group"]) + info["groups_omitted"] == 3000
    assert set(info["episodes_by_group"]) <= set(values)


def test_a_stream_cannot_stage_more_than_twice_the_buffer(start_server):
    """A 1 MB buffer offered 100 MB: refused once about 2 x its size on disk (2.6 MB, counting
    a one-step file's header per step) plus one episode are staged."""
    server = start_server(capacity=1000)  # 1000 steps of 1000 bytes
    incoming = server.data_dir / "incoming"
    most, done = [0], threading.Event()

    def staged() -> int:
        size = 0
        for f in incoming.iterdir():
            try:
                size += f.stat().st_size
            except FileNotFoundError:  # committed or dropped between the listing and the stat
                pass
        return size

    def watch():
        while not done.is_set():
            most[0] = max(most[0], staged())
            time.sleep(0.002)

    watcher = threading.Thread(target=watch)
    watcher.start()
    episode = {"obs": np.zeros((100, 1000), np.uint8)}  # 0.1 MB
    with server.client() as client:
        try:
            refused(lambda: client.insert([episode] * 1000), grpc.StatusCode.RESOURCE_EXHAUSTED,
                    "--stage-factor", within=30)
        finally:
            done.set()
            watcher.join()
        assert client.info()["num_episodes"] == 0
        client.insert([episode] * 5)  # an ordinary insert still works
        info = client.info()
    assert info["num_episodes"] == 5
    limit = info["limits"]["max_stream_bytes"]
    assert limit < 3 * 1000 * 1000
    file_size = 100 * 1000 + 4096  # one staged episode file, header and alignment included
    assert most[0] <= limit + 2 * file_size, most[0]
    assert list(incoming.iterdir()) == []


def test_chunks_fit_the_message_limit_with_their_framing(start_server):
    """4095 bytes per step + the valid byte: 64 x 64 rows are exactly 16 MiB of data, which
    today's server sent as one message and gRPC refused ("Sent message larger than max")."""
    server = start_server("--max-message-mb", "16", capacity=10_000)
    with server.client() as client:
        client.insert([{"obs": np.full((100, 4095), i, np.uint8)} for i in range(3)])
    stub = stub_for(server, message_mb=16)
    messages = list(stub.SampleSequences(replay_pb2.SampleSequencesRequest(
        batch_size=64, sequence_length=64, num_batches=1, max_message_bytes=16 << 20)))
    assert len(messages) == 2 and messages[-1].last_chunk
    assert all(m.ByteSize() <= 16 << 20 for m in messages)
    assert sum(m.fields["obs"].shape[0] for m in messages) == 64


def test_limits_are_reported(seeded):
    _, client, _ = seeded
    limits = client.info()["limits"]
    assert limits["max_sample_rows"] == 4096 and limits["max_metadata_bytes"] == 4096
    assert limits["max_stream_bytes"] > 0 and limits["dedup_window"] == 10_000


def test_many_waiting_samplers_leave_every_other_rpc_served(start_server):
    """64 samplers blocked on --min-steps: today each held one of 16 worker threads, so the
    insert that would release them, GetInfo, Checkpoint and health all timed out."""
    server = start_server("--min-steps", "50", capacity=1000)
    stub = stub_for(server)
    request = replay_pb2.SampleSequencesRequest(batch_size=2, sequence_length=4, num_batches=1)
    waiting = [stub.SampleSequences(request, timeout=60) for _ in range(64)]
    time.sleep(1.0)  # every stream has reached the rate limiter
    health = health_pb2_grpc.HealthStub(grpc.insecure_channel(server.address))
    with server.client(retries=0) as client:
        for call in (lambda: client.insert([make_episode(10)], timeout=3),
                     lambda: client.info(), lambda: client.checkpoint(),
                     lambda: health.Check(health_pb2.HealthCheckRequest(), timeout=3)):
            start = time.monotonic()
            call()
            assert time.monotonic() - start < 2.0
        client.insert([make_episode(10) for _ in range(4)], timeout=3)  # 50 steps: released
    batches = [list(stream) for stream in waiting]
    assert all(len(b) == 1 for b in batches)


def test_insert_request_codec_carries_the_insert_id_and_table():
    data = wire.encode_insert_request([wire.encode_episode(make_episode(3), {}, 0.0)], "abc",
                                      "side")
    parsed = replay_pb2.InsertEpisodesRequest.FromString(data)
    assert (parsed.insert_id, parsed.table, len(parsed.episodes)) == ("abc", "side", 1)
    episodes, insert_id, table = wire.decode_insert_request(parsed.SerializeToString())
    assert (insert_id, table, len(episodes)) == ("abc", "side", 1)


def test_before_a_signature_staging_has_an_absolute_bound(start_server):
    """With no signature fixed, the relative bound would follow the client's own (huge)
    steps; --max-staged-mb caps every stream together whatever they claim."""
    server = start_server("--max-staged-mb", "1", capacity=1_000_000)
    with server.client(retries=0) as client:
        refused(lambda: client.insert([{"obs": np.zeros((10, 100_000), np.uint8)}] * 4),
                grpc.StatusCode.RESOURCE_EXHAUSTED, "--max-staged-mb", within=10)
        assert client.info()["num_episodes"] == 0
    assert list((server.data_dir / "incoming").iterdir()) == []


def test_fields_and_their_names_are_bounded_and_the_journal_holds_the_signature_once(
        start_server):
    server = start_server(capacity=10_000)
    stub = stub_for(server)
    many = episode_message({f"f{i}": np.zeros(1, np.uint8) for i in range(257)})
    refused(lambda: raw_insert(stub, many), grpc.StatusCode.INVALID_ARGUMENT,
            "257 fields", "256")
    long_name = episode_message({"x" * 300: np.zeros(1, np.uint8)})
    refused(lambda: raw_insert(stub, long_name), grpc.StatusCode.INVALID_ARGUMENT,
            "300 bytes", "256")
    wide = {f"{'n' * 200}{i}": np.zeros(1, np.uint8) for i in range(200)}  # ~50 KB signature
    with server.client() as client:
        for _ in range(10):
            client.insert([wide])
    journal = sum(p.stat().st_size for p in server.data_dir.glob("journal-*.log"))
    assert journal < 3 * 50_000, journal  # today: the signature in all 10 records


def test_error_messages_echo_at_most_a_little_of_what_the_client_sent(start_server):
    server = start_server(capacity=1000)
    stub = stub_for(server)
    episode = episode_message(make_episode(5))
    episode.fields["action"].dtype = "d" * 20_000
    refused(lambda: raw_insert(stub, episode), grpc.StatusCode.INVALID_ARGUMENT, "dtype")
    bad = episode_message({"y" * 100_000: np.full(5, np.nan, np.float32)})
    with pytest.raises(grpc.RpcError) as error:
        raw_insert(stub, bad)
    assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert len(error.value.details()) <= 4096


def test_invalid_utf8_is_refused_not_replaced(start_server):
    """'job-\\xff' and 'job-\\xfe' decoded with replacement were the same insert id."""
    server = start_server(capacity=1000)
    episode = wire.encode_episode(make_episode(5), {}, 0.0)
    body = wire.encode_insert_request([episode])
    channel = grpc.insecure_channel(server.address)
    insert = channel.stream_unary(f"/{wire.SERVICE}/InsertEpisodes", request_serializer=None,
                                  response_deserializer=replay_pb2.InsertEpisodesResponse.FromString)
    bad_id = wire._length_prefixed(2, 5) + b"job-\xff"
    refused(lambda: insert(iter([bad_id + body]), timeout=10), grpc.StatusCode.INVALID_ARGUMENT,
            "UTF-8")
    with server.client() as client:
        assert client.info()["num_episodes"] == 0


def test_the_call_limit_leaves_health_answering(start_server):
    server = start_server("--min-steps", "50", "--max-concurrent-rpcs", "8", capacity=1000)
    stub = stub_for(server)
    request = replay_pb2.SampleSequencesRequest(batch_size=2, sequence_length=4, num_batches=1)
    waiting = [stub.SampleSequences(request, timeout=30) for _ in range(8)]
    time.sleep(1.0)
    health = health_pb2_grpc.HealthStub(grpc.insecure_channel(server.address))
    assert health.Check(health_pb2.HealthCheckRequest(), timeout=3).status == \
        health_pb2.HealthCheckResponse.SERVING
    refused(lambda: stub.GetInfo(replay_pb2.GetInfoRequest(), timeout=3),
            grpc.StatusCode.RESOURCE_EXHAUSTED, "--max-concurrent-rpcs", "8")
    for stream in waiting:
        stream.cancel()


def test_a_client_that_stops_reading_loses_its_stream_and_its_files(start_server):
    server = start_server("--stall-seconds", "1", "--cache-mb", "0", capacity=10_000)  # files, not memory
    with server.client() as client:
        client.insert([{"obs": np.full((100, 4096), i, np.uint8)} for i in range(20)])
    stub = stub_for(server)
    stub.GetInfo(replay_pb2.GetInfoRequest())
    fds = open_fds(server)
    stream = stub.SampleSequences(replay_pb2.SampleSequencesRequest(
        batch_size=64, sequence_length=64, num_batches=0))
    next(stream)  # then never read again: gRPC's flow-control window fills
    deadline = time.monotonic() + 10
    while open_fds(server) > fds and time.monotonic() < deadline:
        time.sleep(0.1)
    assert open_fds(server) == fds
    with pytest.raises(grpc.RpcError) as error:
        for _ in stream:
            pass
    assert error.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "--stall-seconds" in error.value.details()
