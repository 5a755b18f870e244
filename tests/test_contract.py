"""The wire contract over real gRPC, against a real server process."""

import grpc
import numpy as np

from replay_server.proto import replay_pb2, replay_pb2_grpc
from replay_server.tensors import FieldSpec
from tests.conftest import make_episode


def test_insert_sample_info_checkpoint_round_trip(start_server):
    server = start_server("--admission", "fifo", capacity=1000)
    rng = np.random.default_rng(0)
    with server.client() as client:
        result = client.insert([make_episode(100, rng, tag=i) for i in range(12)],
                               metadata=[{"task": "a" if i < 6 else "b"} for i in range(12)])
        assert (result.received, result.admitted) == (12, 10)  # 0 and 1 evicted by FIFO
        info = client.info(group_by="task")
        assert info["num_episodes"] == 10 and info["num_steps"] == 1000  # FIFO dropped 0 and 1
        assert info["episodes_received"] == 12 and info["steps_received"] == 1200
        assert info["capacity_steps"] == 1000
        assert (info["admission"], info["sampling"]) == ("fifo", "uniform")
        assert info["signature"]["obs"] == FieldSpec("uint8", (7, 7, 3))
        assert info["signature"]["reward"] == FieldSpec("float32", ())
        assert info["episodes_by_group"] == {"a": 4, "b": 6}
        assert info["steps_by_group"] == {"a": 400, "b": 600}

        with client.sample(8, 32, num_batches=5) as batches:
            batches = list(batches)
        assert len(batches) == 5
        for batch in batches:
            assert batch["obs"].shape == (8, 32, 7, 7, 3) and batch["obs"].dtype == np.uint8
            assert batch["action"].shape == (8, 32, 3) and batch["reward"].shape == (8, 32)
            assert batch["valid"].all()
            # Every row is 32 consecutive steps of one stored episode.
            assert np.all(np.diff(batch["step"], axis=1) == 1)
            assert np.all(batch["tag"] == batch["tag"][:, :1])
            assert set(batch["tag"][:, 0]) <= set(range(2, 12))
            assert np.all(batch["is_first"] == (batch["step"] == 0))
        info = client.info()
        assert info["batches_sampled"] == 5 and info["steps_sampled"] == 5 * 8 * 32
        path = client.checkpoint()
        assert path.endswith("snapshot.json")
        assert (server.data_dir / "snapshot.json").exists()


def test_sampled_steps_match_the_inserted_data(start_server):
    server = start_server(capacity=1000)
    episode = make_episode(40, np.random.default_rng(1))
    with server.client() as client:
        client.insert([episode])
        batch = next(iter(client.sample(4, 10, num_batches=1)))
    for row in range(4):
        start = batch["step"][row, 0]
        for name in ("obs", "action", "reward", "is_last"):
            np.testing.assert_array_equal(batch[name][row], episode[name][start:start + 10])


def test_short_episodes_are_padded_and_marked_invalid(start_server):
    server = start_server(capacity=1000)
    with server.client() as client:
        client.insert([make_episode(5, tag=7)])
        batch = next(iter(client.sample(3, 8, num_batches=1)))
    assert batch["obs"].shape == (3, 8, 7, 7, 3)
    np.testing.assert_array_equal(batch["valid"], np.tile([True] * 5 + [False] * 3, (3, 1)))
    assert np.all(batch["tag"][:, :5] == 7) and np.all(batch["tag"][:, 5:] == 0)
    assert np.all(batch["obs"][:, 5:] == 0) and not batch["is_first"][:, 5:].any()
    assert batch["is_first"][:, 0].all()


def test_large_batches_are_split_into_messages_of_about_a_megabyte(start_server):
    server = start_server(capacity=10_000)
    rng = np.random.default_rng(2)
    with server.client() as client:
        client.insert([make_episode(100, rng, obs_shape=(64, 64, 3), tag=i) for i in range(3)])
    channel = grpc.insecure_channel(server.address,
                                    [("grpc.max_receive_message_length", 16 << 20)])
    stub = replay_pb2_grpc.ReplayServiceStub(channel)
    messages = list(stub.SampleSequences(replay_pb2.SampleSequencesRequest(
        batch_size=16, sequence_length=64, num_batches=2)))
    assert all(m.ByteSize() <= (1 << 20) + 4096 for m in messages)
    assert len(messages) == 32  # a 64-step 64x64x3 sequence is 0.8 MB: one row per message
    assert [m.batch_index for m in messages] == [0] * 16 + [1] * 16
    assert [m.row_start for m in messages[:16]] == list(range(16))
    assert [m.last_chunk for m in messages[:16]] == [False] * 15 + [True]
    # A client that asks for bigger messages gets the whole batch in one.
    whole = list(stub.SampleSequences(replay_pb2.SampleSequencesRequest(
        batch_size=16, sequence_length=64, num_batches=1, max_message_bytes=15 << 20)))
    assert len(whole) == 1 and list(whole[0].fields["obs"].shape) == [16, 64, 64, 64, 3]
    channel.close()
    with server.client() as client:  # the client reassembles split batches
        batch = next(iter(client.sample(16, 64, num_batches=1)))
    assert batch["obs"].shape == (16, 64, 64, 64, 3)
    assert np.all(np.diff(batch["step"], axis=1) == 1)
    assert np.all(batch["tag"] == batch["tag"][:, :1])


def test_metadata_never_steers_admission(start_server):
    a = start_server("--admission", "reservoir", "--seed", "3", capacity=300)
    rng = np.random.default_rng(3)
    episodes = [make_episode(30, rng, tag=i) for i in range(40)]
    with a.client() as client:
        for i, episode in enumerate(episodes):
            client.insert([episode], metadata={"task": str(i % 3), "note": "x" * i})
        kept_a = client.info(group_by="task")
    b = start_server("--admission", "reservoir", "--seed", "3", capacity=300,
                     data_dir=a.data_dir.parent / "other")
    with b.client() as client:
        for episode in episodes:
            client.insert([episode])
        kept_b = client.info()
    assert kept_a["num_episodes"] == kept_b["num_episodes"]
    assert kept_a["num_steps"] == kept_b["num_steps"]
    assert sum(kept_a["episodes_by_group"].values()) == kept_a["num_episodes"]
