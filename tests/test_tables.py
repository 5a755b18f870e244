"""Several named tables in one server: flags and a TOML file, isolation, restart, an old data
dir as the default table, and queue sampling."""

import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import grpc
import numpy as np
import pytest

from replay_server.proto import replay_pb2, replay_pb2_grpc
from tests.conftest import make_episode
from tests.faults import start_faulty_server  # noqa: F401 (a fixture)

OLD_DATA_DIR = Path(__file__).parent / "data" / "datadir_before_tables"
TABLES_TOML = """
[tables.queue]
capacity_steps = 50
sampling = "queue"

[tables.prio]
capacity-steps = 200
admission = "reservoir"
sampling = "uncertainty"
field = ["obs:uint8:7x7x3", "action:float32:3", "reward:float32:", "is_first:bool:",
         "is_last:bool:", "is_terminal:bool:", "step:int64:", "tag:int64:"]
"""


def code_of(call) -> grpc.StatusCode:
    with pytest.raises(grpc.RpcError) as error:
        call()
    return error.value.code(), error.value.details()


def test_tables_from_flags_and_a_file_are_separate_and_survive_a_restart(start_server, tmp_path):
    (tmp_path / "tables.toml").write_text(TABLES_TOML)
    flags = ("--table", "side:capacity_steps=30,admission=fifo,sampling=recent",
             "--tables-file", str(tmp_path / "tables.toml"))
    server = start_server(*flags, capacity=100)
    with server.client() as client:
        info = {name: client.info(table=name) for name in ("", "side", "queue", "prio")}
        assert info[""]["tables"] == ["", "prio", "queue", "side"]
        assert [(i["capacity_steps"], i["admission"], i["sampling"]) for i in info.values()] == [
            (100, "fifo", "uniform"), (30, "fifo", "recent"), (50, "fifo", "queue"),
            (200, "reservoir", "uncertainty")]
        assert set(info["prio"]["signature"]) == set(make_episode(1)) and not info[""]["signature"]
        for tag in range(4):  # 40 steps: over side's 30, under the default's 100
            client.insert([make_episode(10, tag=tag)], table="side")
        client.insert([make_episode(10, tag=9)])
        assert client.info(table="side")["num_steps"] == 30
        assert client.info()["num_episodes"] == 1 and client.info(table="prio")["num_episodes"] == 0
        side = next(iter(client.sample(8, 5, num_batches=1, table="side")))
        assert set(np.unique(side["tag"])) <= {1, 2, 3}
        assert np.all(next(iter(client.sample(8, 5, num_batches=1)))["tag"] == 9)
    assert server.stop() == 0
    assert (server.data_dir / "tables" / "side" / "snapshot.json").exists()
    restarted = start_server(*flags, data_dir=server.data_dir, capacity=100)
    with restarted.client() as client:
        assert client.info(table="side")["num_steps"] == 30 and client.info()["num_steps"] == 10
    assert restarted.stop() == 0


def test_an_unknown_table_is_not_found_and_changes_nothing(start_server):
    server = start_server("--table", "side:capacity_steps=30")
    with server.client(retries=0) as client:
        client.insert([make_episode(5)])
        before = client.info()
        for call in (lambda: client.insert([make_episode(5)], table="nope"),
                     lambda: next(iter(client.sample(2, 2, num_batches=1, table="nope"))),
                     lambda: client.info(table="nope"), lambda: client.checkpoint(table="nope"),
                     lambda: client.update_priorities([0], [1.0], table="nope"),
                     lambda: client.remove([0], table="nope"), lambda: client.reset(table="nope")):
            code, details = code_of(call)
            assert code == grpc.StatusCode.NOT_FOUND and "table" in details and "side" in details
        assert client.info() == before
    assert list((server.data_dir / "incoming").iterdir()) == []


def test_a_stream_may_not_switch_tables(start_server):
    from replay_server import wire
    server = start_server("--table", "side:capacity_steps=30")
    channel = grpc.insecure_channel(server.address)
    insert = channel.stream_unary(f"/{wire.SERVICE}/InsertEpisodes", request_serializer=None,
                                  response_deserializer=replay_pb2.InsertEpisodesResponse.FromString)
    episode = wire.encode_episode(make_episode(3), {}, 0.0)
    requests = [wire.encode_insert_request([episode], "", table) for table in ("side", "side", "")]
    requests.append(wire.encode_insert_request([episode], "", "other"))
    with pytest.raises(grpc.RpcError) as error:
        insert(iter(requests))
    assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "table" in error.value.details()
    with server.client() as client:
        assert client.info(table="side")["num_episodes"] == 0


@pytest.mark.parametrize("flags,names", [
    (["--table", "bad name:capacity_steps=5"], "table"),
    (["--table", ":capacity_steps=5"], "table"),
    (["--table", "side:capacity_steps=five"], "capacity_steps"),
    (["--table", "side:capacity_steps=0"], "capacity_steps"),
    (["--table", "side:colour=red"], "colour"),
    (["--table", "side:sampling=sometimes"], "sampling"),
    (["--table", "side", "--table", "side"], "twice"),
    (["--table", "side:field=obs:uint99:3"], "uint99"),
    (["--tables-file", "/nonexistent/tables.toml"], "--tables-file"),
    (["--table", "side:capacity_steps=99999999999999999999"], "capacity_steps"),
])
def test_bad_table_settings_print_one_line_naming_them_and_exit_2(tmp_path, flags, names):
    proc = subprocess.run([sys.executable, "-m", "replay_server", "--data-dir", str(tmp_path / "d"),
                           "--capacity-steps", "100", "--port", "0", *flags],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and names in lines[0] and "usage" not in lines[0], proc.stderr


def test_a_bad_tables_file_names_the_table_and_key(tmp_path):
    path = tmp_path / "t.toml"
    for text, names in (("[tables.q]\ncapacity_steps = 'ten'\n", "table 'q': capacity_steps"),
                        ("[tables.q]\ncapacity_steps = 10\nmin_steps = 20\n", "min_steps"),
                        ("[other]\nx = 1\n", "[tables.NAME]"), ("[tables.q\n", "cannot read"),
                        ("[tables.q]\nsamples_per_insert = true\n", "samples_per_insert")):
        path.write_text(text)
        proc = subprocess.run([sys.executable, "-m", "replay_server", "--data-dir",
                               str(tmp_path / "d"), "--capacity-steps", "100", "--port", "0",
                               "--tables-file", str(path)], capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode == 2 and names in proc.stderr, (text, proc.stderr)


def test_a_data_dir_from_before_tables_opens_as_the_default_table(start_server, tmp_path):
    data_dir = tmp_path / "old"
    shutil.copytree(OLD_DATA_DIR, data_dir)
    flags = ("--admission", "reservoir", "--seed", "3", "--table", "new:capacity_steps=20")
    server = start_server(*flags, data_dir=data_dir, capacity=40)
    with server.client() as client:
        info = client.info(group_by="task")
        assert (info["num_episodes"], info["num_steps"]) == (6, 30)
        assert info["episodes_by_group"] == {"a": 3, "b": 3}
        batch = next(iter(client.sample(16, 5, num_batches=1)))
        assert np.all(batch["obs"][..., 0] == batch["tag"]) and np.all(batch["step"][:, 0] == 0)
        assert np.all(batch["episode_id"] == batch["tag"][:, 0])  # ids 0-5 were given in order
        retry = client.insert([make_episode(5)], insert_id="old-4")  # deduplicated from the journal
        assert retry.duplicate and retry.ids == []  # the old journal did not record ids
        fresh = client.insert([{"obs": np.zeros((5, 3), np.float32), "step": np.arange(5),
                                "tag": np.full(5, 6)}])
        assert fresh.ids == [6]
        assert client.info(table="new")["num_episodes"] == 0
    assert server.stop() == 0
    assert (data_dir / "tables" / "new").is_dir() and (data_dir / "episodes").is_dir()


def test_queue_hands_out_each_episode_once_in_order_and_waits_while_empty(start_server):
    server = start_server("--sampling", "queue", capacity=1000)
    with server.client() as client:
        got = []
        reader = threading.Thread(target=lambda: got.extend(
            client.sample(2, 4, num_batches=3, timeout_seconds=20)))
        reader.start()  # waits: the queue is empty
        for tag in range(7):
            client.insert([make_episode(3 + tag % 3, tag=tag)])
        reader.join(timeout=30)
        assert [b["tag"][:, 0].tolist() for b in got] == [[0, 1], [2, 3], [4, 5]]
        assert all(np.all(b["episode_start"] == 0) for b in got)
        assert got[0]["valid"].sum(axis=1).tolist() == [3, 4]  # padded past each episode
        assert client.info()["num_episodes"] == 1  # tag 6 waits for a partner
        with pytest.raises(grpc.RpcError) as error:
            next(iter(client.sample(2, 4, num_batches=1, timeout_seconds=0.3)))
        assert error.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "fewer than 2" in error.value.details()
    server.stop(signal.SIGKILL)  # what was handed out must stay handed out
    restarted = start_server("--sampling", "queue", data_dir=server.data_dir, capacity=1000)
    with restarted.client() as client:
        client.insert([make_episode(3, tag=7)])
        assert next(iter(client.sample(2, 3, num_batches=1)))["tag"][:, 0].tolist() == [6, 7]


def test_a_queue_hand_out_that_cannot_be_journaled_hands_out_nothing(start_faulty_server):
    server = start_faulty_server("--sampling", "queue", capacity=1000)
    with server.client(retries=0) as client:
        for tag in range(2):
            client.insert([make_episode(3, tag=tag)])
        server.faults.set({"op": "writev", "path": "journal-", "errno": "EIO", "times": 1,
                           "fired": "hit"})
        with pytest.raises(grpc.RpcError) as error:
            next(iter(client.sample(2, 3, num_batches=1)))
        assert error.value.code() == grpc.StatusCode.UNAVAILABLE and "journal" in error.value.details()
        assert client.info()["num_episodes"] == 2
        assert next(iter(client.sample(2, 3, num_batches=1)))["tag"][:, 0].tolist() == [0, 1]
        assert client.info()["num_episodes"] == 0
    assert server.stop() == 0


def test_get_info_shows_the_signature_fixed_by_flags_before_any_insert(start_server):
    server = start_server("--field", "obs:uint8:7x7x3", "--field", "reward:float32:")
    stub = replay_pb2_grpc.ReplayServiceStub(grpc.insecure_channel(server.address))
    response = stub.GetInfo(replay_pb2.GetInfoRequest())
    assert [(s.name, s.dtype, tuple(s.shape)) for s in response.signature] == [
        ("obs", "uint8", (7, 7, 3)), ("reward", "float32", ())]
    assert response.num_episodes == 0 and list(response.tables) == [""]


def test_a_table_whose_data_dir_has_other_settings_is_named_in_one_line(start_server, tmp_path):
    server = start_server("--table", "side:capacity_steps=20", capacity=100)
    assert server.stop() == 0
    (tmp_path / "blocked").write_text("a file where the data dir would go")
    for data_dir, flags, names in (
            (server.data_dir, ["--table", "side:capacity_steps=30"], "table 'side': capacity_steps"),
            (tmp_path / "blocked", [], "--data-dir")):
        proc = subprocess.run([sys.executable, "-m", "replay_server", "--data-dir", str(data_dir),
                               "--capacity-steps", "100", "--port", "0", *flags],
                              capture_output=True, text=True, timeout=60)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and names in lines[0], proc.stderr


def test_queue_hand_outs_are_counted_durably(start_server):
    server = start_server("--sampling", "queue", capacity=1000)
    with server.client() as client:
        client.insert([make_episode(3, tag=t) for t in range(4)])
        next(iter(client.sample(2, 3, num_batches=1)))
    server.stop(signal.SIGKILL)
    restarted = start_server("--sampling", "queue", data_dir=server.data_dir, capacity=1000)
    with restarted.client() as client:
        info = client.info()
        assert (info["batches_sampled"], info["steps_sampled"], info["num_episodes"]) == (1, 6, 2)


def test_a_disk_fault_in_one_table_rolls_back_there_and_leaves_the_others(start_faulty_server):
    server = start_faulty_server("--table", "side:capacity_steps=30", capacity=100)
    with server.client(retries=0) as client:
        for tag in range(3):
            client.insert([make_episode(10, tag=tag)], table="side")
        before = client.info(table="side")
        server.faults.set({"op": "writev", "path": "tables/side/journal-", "errno": "ENOSPC",
                           "times": 1, "fired": "hit"})
        with pytest.raises(grpc.RpcError) as error:
            client.insert([make_episode(10, tag=3)], table="side")  # would evict tag 0
        assert error.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert client.info(table="side") == before
        assert client.insert([make_episode(10, tag=9)]).admitted == 1  # the default table
        client.insert([make_episode(10, tag=4)], table="side")  # the space is back
    assert server.stop() == 0
    restarted = start_faulty_server("--table", "side:capacity_steps=30", data_dir=server.data_dir,
                                    capacity=100)
    with restarted.client() as client:
        assert client.info(table="side", group_by="")["num_episodes"] == 3
        tags = {int(t) for b in client.sample(16, 2, num_batches=3, table="side")
                for t in b["tag"][:, 0]}
        assert tags == {1, 2, 4} and client.info()["num_episodes"] == 1
