"""Another team's client: stubs generated from protos/replay/v1/replay.proto alone, run in a
process where nothing of this project can be imported, against a real server process."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import grpc
import numpy as np
from google import protobuf
from grpc_tools import protoc

PROTOS = Path(__file__).resolve().parents[1] / "protos"

CLIENT = textwrap.dedent('''
    import queue
    import sys

    import grpc
    import numpy as np

    try:
        import replay_server  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("replay_server is importable: this is not an outsider's process")

    from replay.v1 import replay_pb2, replay_pb2_grpc

    def tensor(array):
        array = np.ascontiguousarray(array)
        little = array.astype(array.dtype.newbyteorder("<"))
        return replay_pb2.Tensor(dtype=array.dtype.name, shape=array.shape, data=little.tobytes())

    def decode(t):
        return np.frombuffer(t.data, np.dtype(t.dtype).newbyteorder("<")).reshape(tuple(t.shape))

    stub = replay_pb2_grpc.ReplayServiceStub(grpc.insecure_channel(sys.argv[1]))
    rng = np.random.default_rng(0)
    lengths = [5, 8, 12, 3]
    episodes = [{"obs": rng.standard_normal((n, 4)).astype(np.float32),
                 "action": np.arange(n, dtype=np.int64)} for n in lengths]  # action = step

    # InsertEpisodes: one stream of two messages; ids are consecutive, in stream order.
    def insert_requests():
        for i, pair in enumerate((episodes[:2], episodes[2:])):
            yield replay_pb2.InsertEpisodesRequest(
                episodes=[replay_pb2.Episode(fields={k: tensor(v) for k, v in e.items()},
                                             metadata={"team": "outsiders"}) for e in pair],
                insert_id="outsider-1" if i == 0 else "")
    response = stub.InsertEpisodes(insert_requests(), timeout=10)
    assert (response.episodes_received, response.episodes_admitted) == (4, 4), response
    ids = list(response.episode_ids)
    assert len(ids) == 4 and ids == list(range(ids[0], ids[0] + 4)), ids
    stored = dict(zip(ids, episodes))

    # GetInfo: the signature the first episode fixed, and the tables.
    info = stub.GetInfo(replay_pb2.GetInfoRequest(group_by="team"), timeout=10)
    assert (info.num_episodes, info.num_steps) == (4, sum(lengths)), info
    assert {s.name: (s.dtype, tuple(s.shape)) for s in info.signature} == {
        "obs": ("float32", (4,)), "action": ("int64", ())}, info.signature
    assert "" in info.tables and info.table == "", info.tables
    assert dict(info.episodes_by_group) == {"outsiders": 4}

    # SampleStream: the request, then an acknowledgement per batch taken.
    acks = queue.Queue()
    def stream_requests():
        yield replay_pb2.SampleStreamRequest(request=replay_pb2.SampleSequencesRequest(
            batch_size=4, sequence_length=2, windows=replay_pb2.WINDOWS_INSIDE, num_batches=3))
        while (taken := acks.get()) is not None:
            yield replay_pb2.SampleStreamRequest(batches_taken=taken)
    batches = []
    try:
        for message in stub.SampleStream(stream_requests(), timeout=20):
            assert message.row_start == 0 and message.last_chunk  # small: one message each
            assert message.batch_index == len(batches)
            batches.append(message)
            acks.put(1)
    finally:
        acks.put(None)
    assert len(batches) == 3
    sampled = set()
    for message in batches:
        fields = {name: decode(t) for name, t in message.fields.items()}
        assert set(fields) == {"obs", "action", "valid"}, set(fields)
        assert fields["obs"].shape == (4, 2, 4) and fields["obs"].dtype == np.float32
        assert fields["action"].shape == (4, 2) and fields["valid"].dtype == bool
        assert fields["valid"].all()
        assert len(message.episode_ids) == len(message.starts) == 4
        for row, (episode_id, start) in enumerate(zip(message.episode_ids, message.starts)):
            episode = stored[episode_id]
            assert 0 <= start and start + 2 <= len(episode["action"]), (episode_id, start)
            assert list(fields["action"][row]) == [start, start + 1]
            assert np.array_equal(fields["obs"][row], episode["obs"][start:start + 2])
            sampled.add(episode_id)

    # UpdatePriorities of the sampled episodes; RemoveEpisodes of one.
    update = stub.UpdatePriorities(replay_pb2.UpdatePrioritiesRequest(
        episode_ids=sorted(sampled), scores=[1.5] * len(sampled)), timeout=10)
    assert (update.updated, update.missing) == (len(sampled), 0), update
    removed = stub.RemoveEpisodes(replay_pb2.RemoveEpisodesRequest(episode_ids=[ids[0]]), timeout=10)
    assert (removed.removed, removed.missing) == (1, 0), removed
    again = stub.RemoveEpisodes(replay_pb2.RemoveEpisodesRequest(episode_ids=[ids[0]]), timeout=10)
    assert (again.removed, again.missing) == (0, 1), again
    info = stub.GetInfo(replay_pb2.GetInfoRequest(), timeout=10)
    assert (info.num_episodes, info.num_steps) == (3, sum(lengths) - lengths[0]), info
    print("OK", len(sampled), "episodes sampled")
''')


def _library_dirs() -> list[str]:
    """The directories grpc, protobuf and numpy are installed in (no .pth files run there, so
    an editable install of this project is not importable through them)."""
    dirs = {str(Path(grpc.__file__).parents[1]), str(Path(np.__file__).parents[1]),
            str(Path(protobuf.__file__).parents[2])}
    repo = str(PROTOS.parent)
    assert repo not in dirs
    return sorted(dirs)


def test_outsider_with_only_generated_stubs(start_server, tmp_path):
    stubs = tmp_path / "stubs"
    stubs.mkdir()
    assert protoc.main(["grpc_tools.protoc", f"-I{PROTOS}", f"--python_out={stubs}",
                        f"--grpc_python_out={stubs}", "replay/v1/replay.proto"]) == 0
    for package in (stubs / "replay", stubs / "replay" / "v1"):
        (package / "__init__.py").touch()  # so no other `replay` on the path shadows them
    assert (stubs / "replay" / "v1" / "replay_pb2_grpc.py").exists()
    script = stubs / "outsider.py"
    script.write_text(CLIENT)

    server = start_server(capacity=1000)
    # -S: no site module, so no .pth file (the editable install's import hook) runs; the
    # script's own directory (the stubs) and the libraries are all there is on sys.path.
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PYTHONPATH"] = os.pathsep.join(_library_dirs())
    result = subprocess.run([sys.executable, "-S", str(script), server.address], cwd=stubs,
                            env=env, capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.startswith("OK"), result.stdout
