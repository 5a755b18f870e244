"""Every kind of bad request gets a status naming the field and leaves the store unchanged."""

import threading
import time

import grpc
import numpy as np
import pytest

from replay_server.proto import replay_pb2, replay_pb2_grpc
from replay_server.tensors import to_tensor
from tests.conftest import make_episode


def episode_message(fields, score=0.0):
    return replay_pb2.Episode(fields={k: to_tensor(v) for k, v in fields.items()}, score=score)


def with_field(name, value, steps=10):
    episode = make_episode(steps)
    episode[name] = value
    return episode_message(episode)


def raw_tensor(dtype, shape, data):
    episode = episode_message(make_episode(10))
    episode.fields["action"].CopyFrom(replay_pb2.Tensor(dtype=dtype, shape=shape, data=data))
    return episode


def without(name):
    episode = make_episode(10)
    del episode[name]
    return episode_message(episode)


BAD_EPISODES = {
    "unknown dtype": (raw_tensor("complex64", [10, 3], b"\0" * 240), "fields['action'].dtype"),
    "object dtype": (raw_tensor("object", [10, 3], b"\0" * 240), "fields['action'].dtype"),
    "data length": (raw_tensor("float32", [10, 3], b"\0" * 100), "fields['action'].data"),
    "missing field": (without("reward"), "missing ['reward']"),
    "extra field": (with_field("extra", np.zeros(10, np.float32)), "unexpected ['extra']"),
    "mismatched T": (with_field("reward", np.zeros(9, np.float32)), "time dimensions differ"),
    "dtype vs signature": (with_field("reward", np.zeros(10, np.float64)), "fields['reward']"),
    "shape vs signature": (with_field("action", np.zeros((10, 4), np.float32)), "fields['action']"),
    "NaN": (with_field("reward", np.array([0] * 9 + [np.nan], np.float32)), "fields['reward'].data"),
    "inf": (with_field("action", np.full((10, 3), np.inf, np.float32)), "fields['action'].data"),
    "no time dim": (raw_tensor("float32", [], b"\0" * 4), "fields['action'].shape"),
    "reserved name": (with_field("valid", np.ones(10, bool)), "fields['valid']"),
    "NaN score": (episode_message(make_episode(10), score=float("nan")), "score"),
    "longer than capacity": (episode_message(make_episode(501)), "capacity_steps"),
    "T = 0": (episode_message({k: v[:0] for k, v in make_episode(10).items()}), "T = 0"),
}


@pytest.fixture
def seeded_server(start_server):
    server = start_server("--max-message-mb", "1", capacity=500)
    client = server.client()
    client.insert([make_episode(10, np.random.default_rng(i)) for i in range(3)])
    stub = replay_pb2_grpc.ReplayServiceStub(grpc.insecure_channel(server.address))
    yield server, client, stub
    client.close()


def stored(client):
    info = client.info()
    return {k: info[k] for k in ("num_episodes", "num_steps", "episodes_received", "steps_received")}


def test_every_bad_episode_is_refused_by_name_and_changes_nothing(seeded_server):
    server, client, stub = seeded_server
    before = stored(client)
    for case, (bad, names) in BAD_EPISODES.items():
        # A good episode first: the stream is all-or-nothing, so it must not be stored either.
        good = episode_message(make_episode(10))
        requests = iter([replay_pb2.InsertEpisodesRequest(episodes=[good]),
                         replay_pb2.InsertEpisodesRequest(episodes=[bad])])
        with pytest.raises(grpc.RpcError) as error:
            stub.InsertEpisodes(requests)
        assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT, case
        assert "episodes[1]" in error.value.details() and names in error.value.details(), \
            (case, error.value.details())
        assert stored(client) == before, case
    assert list((server.data_dir / "incoming").iterdir()) == []
    assert len(list((server.data_dir / "episodes").iterdir())) == before["num_episodes"]
    batch = next(iter(client.sample(2, 5, num_batches=1)))  # still serving
    assert batch["valid"].all()


def test_the_first_episode_fixes_the_signature_unless_flags_do(start_server):
    server = start_server("--field", "obs:uint8:7x7x3", "--field", "reward:float32:", capacity=500)
    with server.client() as client:
        with pytest.raises(grpc.RpcError) as error:
            client.insert([make_episode(10)])  # carries more fields than the flags allow
        assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "unexpected ['action'" in error.value.details()
        episode = make_episode(10)
        client.insert([{"obs": episode["obs"], "reward": episode["reward"]}])
        assert client.info()["num_episodes"] == 1


@pytest.mark.parametrize("request_fields,code,names", [
    ({"batch_size": 0, "sequence_length": 5}, "INVALID_ARGUMENT", "batch_size"),
    ({"batch_size": -2, "sequence_length": 5}, "INVALID_ARGUMENT", "batch_size"),
    ({"batch_size": 2, "sequence_length": 0}, "INVALID_ARGUMENT", "sequence_length"),
    ({"batch_size": 2, "sequence_length": 5, "num_batches": -1}, "INVALID_ARGUMENT", "num_batches"),
    ({"batch_size": 2, "sequence_length": 5, "timeout_seconds": -1}, "INVALID_ARGUMENT",
     "timeout_seconds"),
    ({"batch_size": 1, "sequence_length": 100_000}, "INVALID_ARGUMENT", "sequence_length"),
    ({"batch_size": 1, "sequence_length": 100, "max_message_bytes": 10_000}, "RESOURCE_EXHAUSTED",
     "--max-message-mb"),
])
def test_bad_sample_requests(seeded_server, request_fields, code, names):
    _, client, stub = seeded_server
    before = client.info()
    with pytest.raises(grpc.RpcError) as error:
        list(stub.SampleSequences(replay_pb2.SampleSequencesRequest(**{"num_batches": 1, **request_fields})))
    assert error.value.code() == getattr(grpc.StatusCode, code)
    assert names in error.value.details()
    assert client.info()["steps_sampled"] == before["steps_sampled"]


def test_sampling_an_empty_buffer_is_a_failed_precondition(start_server):
    server = start_server(capacity=100)
    stub = replay_pb2_grpc.ReplayServiceStub(grpc.insecure_channel(server.address))
    with pytest.raises(grpc.RpcError) as error:
        list(stub.SampleSequences(replay_pb2.SampleSequencesRequest(batch_size=1, sequence_length=1)))
    assert error.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "empty" in error.value.details()


@pytest.mark.parametrize("flags,missing,option", [
    (("--sampling", "reward"), "reward", "--reward-field"),
    (("--admission", "coverage", "--coverage-field", "image"), "image", "--coverage-field"),
])
def test_an_episode_without_the_field_a_rule_reads_is_refused(start_server, flags, missing,
                                                              option):
    server = start_server(*flags, capacity=1000)
    with server.client() as client:
        before = stored(client)
        episode = make_episode(10)
        episode.pop("reward")
        with pytest.raises(grpc.RpcError) as error:
            client.insert([episode])
        assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert option in error.value.details() and repr(missing) in error.value.details()
        assert stored(client) == before


def test_a_sequence_over_the_limit_is_refused_after_waiting_for_the_first_episode(start_server):
    server = start_server("--min-steps", "10", capacity=1000)
    stub = replay_pb2_grpc.ReplayServiceStub(grpc.insecure_channel(server.address))
    request = replay_pb2.SampleSequencesRequest(batch_size=1, sequence_length=100,
                                                num_batches=1, timeout_seconds=20,
                                                max_message_bytes=10_000)
    errors = []

    def sample():
        try:
            list(stub.SampleSequences(request))
        except grpc.RpcError as e:
            errors.append(e)

    thread = threading.Thread(target=sample)
    thread.start()
    time.sleep(0.5)  # waiting on the empty buffer, whose signature is not known yet
    with server.client() as client:
        client.insert([make_episode(10)])
        thread.join(30)
        assert errors and errors[0].code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "--max-message-mb" in errors[0].details()
        assert client.info()["steps_sampled"] == 0


def test_a_message_over_the_limit_is_resource_exhausted(seeded_server):
    _, client, stub = seeded_server
    before = stored(client)
    big = episode_message(make_episode(400, obs_shape=(64, 64, 3)))  # ~5 MB, limit 1 MiB
    with pytest.raises(grpc.RpcError) as error:
        stub.InsertEpisodes(iter([replay_pb2.InsertEpisodesRequest(episodes=[big])]))
    assert error.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert stored(client) == before


def test_malformed_protobuf_is_invalid_argument(seeded_server):
    server, client, _ = seeded_server
    before = stored(client)
    channel = grpc.insecure_channel(server.address)
    insert = channel.stream_unary("/replay.v1.ReplayService/InsertEpisodes")  # raw bytes
    with pytest.raises(grpc.RpcError) as error:
        insert(iter([b"\x0a\x05ab"]))
    assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "malformed protobuf" in error.value.details()
    assert stored(client) == before
    channel.close()
