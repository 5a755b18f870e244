"""The hand-written codec agrees with the protobuf library in both directions."""

import numpy as np
import pytest

from replay_server import wire
from replay_server.errors import InvalidArgument
from replay_server.proto import replay_pb2
from replay_server.tensors import to_array, to_tensor


def sample_fields(rng):
    return {
        "obs": rng.integers(0, 255, (4, 5, 5, 3), dtype=np.uint8),
        "action": rng.standard_normal((4, 2)).astype(np.float32),
        "reward": rng.standard_normal(4),
        "flag": rng.random(4) < 0.5,
        "count": rng.integers(-5, 5, 4),
        "empty": np.zeros((4, 0), np.float32),
    }


def library_episode(fields, metadata, score):
    return replay_pb2.Episode(fields={k: to_tensor(v) for k, v in fields.items()},
                              metadata=metadata, score=score)


def assert_same_arrays(a, b):
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, name
        np.testing.assert_array_equal(a[name], b[name])


def test_library_encoded_inserts_decode_to_the_same_episodes():
    rng = np.random.default_rng(0)
    episodes = [(sample_fields(rng), {"task": "a", "x": ""}, 0.25), (sample_fields(rng), {}, 0.0)]
    data = replay_pb2.InsertEpisodesRequest(
        episodes=[library_episode(*e) for e in episodes]).SerializeToString()
    decoded = wire.decode_insert_request(data)[0]
    assert len(decoded) == 2
    for view, (fields, metadata, score) in zip(decoded, episodes):
        arrays = {k: to_array(t, k) for k, t in view.fields.items()}
        assert_same_arrays(arrays, fields)
        assert view.metadata == metadata and view.score == score


def test_our_inserts_parse_with_the_library():
    rng = np.random.default_rng(1)
    episodes = [(sample_fields(rng), {"task": "b"}, -1.5), (sample_fields(rng), {}, 0.0)]
    data = wire.encode_insert_request([wire.encode_episode(*e) for e in episodes])
    parsed = replay_pb2.InsertEpisodesRequest.FromString(data)
    for message, (fields, metadata, score) in zip(parsed.episodes, episodes):
        assert_same_arrays({k: to_array(t, k) for k, t in message.fields.items()}, fields)
        assert dict(message.metadata) == metadata and message.score == score


def test_unknown_fields_unpacked_shapes_and_negative_dims_decode_like_the_library():
    tensor = (wire._string(1, "int64") + wire._key(2, wire.VARINT) + wire._varint(2)
              + wire._key(2, wire.VARINT) + wire._varint(-1)  # unpacked, and negative
              + wire._key(9, wire.VARINT) + wire._varint(7)  # unknown
              + wire._length_prefixed(3, 0))
    entry = wire._string(1, "f") + wire._length_prefixed(2, len(tensor)) + tensor
    episode = (wire._length_prefixed(1, len(entry)) + entry
               + wire._key(12, wire.FIXED32) + b"\0\0\0\0")  # unknown fixed32
    data = wire._length_prefixed(1, len(episode)) + episode
    ours = wire.decode_insert_request(data)[0][0].fields["f"]
    library = replay_pb2.InsertEpisodesRequest.FromString(data).episodes[0].fields["f"]
    assert ours.shape == tuple(library.shape) == (2, -1) and ours.dtype == library.dtype


def test_sample_chunks_round_trip_through_the_library():
    rng = np.random.default_rng(2)
    fields = {k: np.stack([v, v]) for k, v in sample_fields(rng).items()}  # [rows=2, L=4, ...]
    specs = {k: (v.dtype.name, v.shape[1:]) for k, v in fields.items()}

    def fill(out):
        for name, view in out.items():
            view[...] = fields[name]

    data = wire.encode_sample_chunk(specs, 2, fill, batch_index=7, row_start=4, last_chunk=True,
                                    episode_ids=[300, 2**40], starts=[0, 17])
    assert len(data) <= wire.sample_message_bytes(specs, 2)
    parsed = replay_pb2.SampleSequencesResponse.FromString(data)
    assert (parsed.batch_index, parsed.row_start, parsed.last_chunk) == (7, 4, True)
    assert list(parsed.episode_ids) == [300, 2**40] and list(parsed.starts) == [0, 17]
    assert_same_arrays({k: to_array(t, k) for k, t in parsed.fields.items()}, fields)
    library = replay_pb2.SampleSequencesResponse(
        fields={k: to_tensor(v) for k, v in fields.items()}, batch_index=3,
        episode_ids=[5, 6], starts=[1, 2]).SerializeToString()
    decoded = wire.decode_sample_response(library)
    assert (decoded.batch_index, decoded.row_start, decoded.last_chunk) == (3, 0, False)
    assert (decoded.episode_ids, decoded.starts) == ([5, 6], [1, 2])
    assert_same_arrays(decoded.fields, fields)


def test_packed_row_keys_encode_like_the_library():
    values = [0, 1, 127, 128, 300, 16383, 16384, 2**35, 2**63 - 1, -1, -300]
    ours = wire._packed(5, values)
    assert ours == replay_pb2.SampleSequencesResponse(episode_ids=values).SerializeToString()


def test_unpacked_row_keys_decode_like_the_library():
    data = b"".join(wire._key(5, wire.VARINT) + wire._varint(i) for i in (8, 9)) \
        + wire._key(6, wire.VARINT) + wire._varint(3)
    decoded = wire.decode_sample_response(data)
    library = replay_pb2.SampleSequencesResponse.FromString(data)
    assert decoded.episode_ids == list(library.episode_ids) == [8, 9]
    assert decoded.starts == list(library.starts) == [3]


@pytest.mark.parametrize("data", [b"\x0a\x05ab", b"\x0a", b"\xff" * 11, b"\x0b"])
def test_malformed_bytes_are_invalid_argument(data):
    with pytest.raises(InvalidArgument, match="malformed protobuf"):
        wire.decode_insert_request(data)
