"""Running the server: CLI validation, health, reflection, shutdown, status lines, rate limiting."""

import ctypes
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase)

from replay_server.proto import replay_pb2, replay_pb2_grpc
from replay_server.tensors import to_tensor
from replay_server.process import wait_listening
from tests.conftest import make_episode, wait_until

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "replay_server", *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("args,names", [
    (["--capacity-steps", "0"], "--capacity-steps"),
    (["--capacity-steps", "ten"], "--capacity-steps"),
    (["--capacity-steps", "100", "--admission", "lifo"], "--admission"),
    (["--capacity-steps", "100", "--recent-fraction", "1.5"], "--recent-fraction"),
    (["--capacity-steps", "100", "--min-steps", "101"], "--min-steps"),
    (["--capacity-steps", "100", "--reward-temperature", "0"], "--reward-temperature"),
    (["--capacity-steps", "100", "--port", "70000"], "--port"),
    (["--capacity-steps", "100", "--field", "obs:uint9:3"], "obs:uint9:3"),
    (["--capacity-steps", "100", "--tls-cert", "c.pem"], "--tls-key"),
    (["--capacity-steps", "100", "--field", "valid:bool:"], "--field"),
    (["--capacity-steps", "100", "--field", "obs:uint8:3", "--admission", "coverage",
      "--coverage-field", "image"], "--coverage-field"),
    (["--capacity-steps", "100", "--field", "obs:uint8:3", "--sampling", "reward"],
     "--reward-field"),
])
def test_bad_flags_get_one_clear_message(tmp_path, args, names):
    result = run_cli("--port", "0", "--data-dir", str(tmp_path / "d"), *args)
    assert result.returncode == 2
    assert one_line(result.stderr) and names in result.stderr, result.stderr


def one_line(stderr: str) -> bool:
    """The README's promise: one line naming the problem, no usage, no traceback."""
    lines = stderr.strip().splitlines()
    return len(lines) == 1 and lines[0].startswith("replay-server: error: ") \
        and "usage:" not in stderr


def test_help_shows_every_default():
    help_text = run_cli("--help").stdout
    for flag, default in (("--port", "50051"), ("--max-sample-rows", "4096"),
                          ("--stall-seconds", "60.0"), ("--admission", "fifo")):
        entry = re.search(rf"^  {flag}\b.*?(?=^  -)", help_text, re.M | re.S)[0]
        assert f"(default: {default})" in " ".join(entry.split()), entry
    assert "--stop-with-parent" in help_text and "--table" in help_text


def test_rejected_requests_are_logged_at_most_once_per_status_interval(start_server):
    server = start_server(capacity=100)
    with server.client(retries=0) as client:
        for _ in range(50):
            with pytest.raises(grpc.RpcError):
                client.insert([{"valid": np.zeros(3, bool)}])
        with pytest.raises(grpc.RpcError):
            client.info(table="nope")
    assert server.stop() == 0
    log = server.proc.stderr.read()
    refused = [line for line in log.splitlines() if "refused" in line]
    assert len(refused) == 2, refused  # one INVALID_ARGUMENT line (49 more counted later), one NOT_FOUND
    assert "INVALID_ARGUMENT" in refused[0] and "episodes[0]" in refused[0]
    assert "NOT_FOUND" in refused[1] and "table" in refused[1]


def test_a_data_dir_refuses_settings_it_was_not_created_with(tmp_path, start_server):
    server = start_server("--admission", "reservoir", capacity=500)
    assert server.stop() == 0
    result = run_cli("--port", "0", "--data-dir", str(server.data_dir), "--capacity-steps", "500",
                     "--admission", "fifo")
    assert result.returncode == 2 and "--admission" in result.stderr and "reservoir" in result.stderr
    assert one_line(result.stderr), result.stderr


def test_a_busy_port_or_data_dir_is_refused_by_name(start_server, tmp_path):
    server = start_server(capacity=100)
    port = server.address.rsplit(":", 1)[1]
    result = run_cli("--port", port, "--data-dir", str(tmp_path / "other"), "--capacity-steps", "100")
    assert result.returncode == 2 and "--port" in result.stderr and one_line(result.stderr), result.stderr
    result = run_cli("--port", "0", "--data-dir", str(server.data_dir), "--capacity-steps", "100")
    assert result.returncode == 2 and "--data-dir" in result.stderr and "in use" in result.stderr
    assert one_line(result.stderr), result.stderr


def test_cdreamer_runs_the_server_and_stubs_are_current(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "cdreamer", "replay-server", "--port", "0",
                             "--data-dir", str(tmp_path), "--capacity-steps", "10"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_listening(proc).startswith("127.0.0.1:")
    finally:
        proc.terminate()
        assert proc.wait(30) == 0
    check = subprocess.run([sys.executable, str(ROOT / "scripts" / "gen_protos.py"), "--check"],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


def test_sigterm_stops_the_server_whichever_thread_the_kernel_hands_it_to(tmp_path):
    """A process-directed signal may land on one of gRPC's threads; Python runs its handler only
    when the main thread next wakes, so a main thread asleep for a whole status interval (60 s)
    would not notice. Here a thread other than the main one gets it."""
    libc = ctypes.CDLL(None)
    proc = subprocess.Popen([sys.executable, "-m", "replay_server", "--port", "0", "--data-dir",
                             str(tmp_path), "--capacity-steps", "10"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_listening(proc)
        thread = max(int(t) for t in os.listdir(f"/proc/{proc.pid}/task"))  # never the main one
        assert thread != proc.pid and libc.tgkill(proc.pid, thread, signal.SIGTERM) == 0
        assert proc.wait(10) == 0
        assert "stopped cleanly" in proc.stderr.read()
    finally:
        proc.kill()


def test_health_and_reflection(start_server):
    server = start_server(capacity=100)
    channel = grpc.insecure_channel(server.address)
    health = health_pb2_grpc.HealthStub(channel)
    check = health.Check(health_pb2.HealthCheckRequest(service="replay.v1.ReplayService"))
    assert check.status == health_pb2.HealthCheckResponse.SERVING
    services = ProtoReflectionDescriptorDatabase(channel).get_services()
    assert {"replay.v1.ReplayService", "grpc.health.v1.Health"} <= set(services)


def test_sigterm_drains_in_flight_inserts_and_restarts_exactly(start_server):
    server = start_server("--admission", "reservoir", "--grace", "20", capacity=400)
    rng = np.random.default_rng(0)
    with server.client() as client:
        client.insert([make_episode(30, rng) for _ in range(20)])
        next(iter(client.sample(2, 10, num_batches=1)))
    channel = grpc.insecure_channel(server.address)
    watch = health_pb2_grpc.HealthStub(channel).Watch(health_pb2.HealthCheckRequest())
    assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
    stub = replay_pb2_grpc.ReplayServiceStub(channel)
    sent_first = threading.Event()

    def slow_stream():  # an insert in flight when SIGTERM arrives
        for _ in range(2):
            yield replay_pb2.InsertEpisodesRequest(episodes=[replay_pb2.Episode(
                fields={k: to_tensor(v) for k, v in make_episode(30, rng).items()})])
            sent_first.set()
            time.sleep(1.0)

    response = stub.InsertEpisodes.future(slow_stream())
    sent_first.wait(10)
    with server.client() as client:
        assert wait_until(lambda: client.info()["staged_bytes"] > 0)  # the first is staged
    server.proc.send_signal(signal.SIGTERM)
    assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
    watch.cancel()  # a watch never ends by itself, so it would hold the drain for --grace
    assert response.result(timeout=30).episodes_received == 2
    assert server.proc.wait(30) == 0
    channel.close()
    restarted = start_server(*server.flags, data_dir=server.data_dir, capacity=400)
    with restarted.client() as client:
        info = client.info()
    assert info["episodes_received"] == 22 and info["steps_received"] == 660
    assert info["batches_sampled"] == 1


def test_restart_restores_get_info_exactly(start_server):
    server = start_server("--admission", "coverage", capacity=300)
    rng = np.random.default_rng(1)
    with server.client() as client:
        for i in range(15):
            client.insert([make_episode(int(rng.integers(10, 40)), rng)], metadata={"i": str(i)})
        list(client.sample(3, 8, num_batches=4))
        before = client.info(group_by="i")
    assert server.stop() == 0
    restarted = start_server(*server.flags, data_dir=server.data_dir, capacity=300)
    with restarted.client() as client:
        assert client.info(group_by="i") == before


def test_status_lines(start_server):
    server = start_server("--status-interval", "0.3", capacity=100)
    with server.client() as client:
        client.insert([make_episode(10)])
    time.sleep(1.0)
    assert server.stop() == 0
    log = server.proc.stderr.read()
    assert "status: 1 episodes, 10/100 steps" in log and "episodes/s" in log and "batches/s" in log


def test_rate_limiter_paces_sampling_against_inserts(start_server):
    server = start_server("--samples-per-insert", "1", capacity=5000)
    rng = np.random.default_rng(2)
    with server.client() as client:
        client.insert([make_episode(100, rng) for _ in range(10)])  # 1000 steps received
        # Batches of 4 x 50 = 200 steps; the k-th may go while 200 k <= 1000: k = 0..5.
        with pytest.raises(grpc.RpcError) as error:
            for _ in client.sample(4, 50, num_batches=10, timeout_seconds=1.0):
                pass
        assert error.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "rate limiter" in error.value.details()
        assert client.info()["batches_sampled"] == 6
        # A waiting sampler goes on as soon as enough is inserted.
        inserted_at = []

        def insert_later():
            time.sleep(0.5)
            inserted_at.append(time.monotonic())
            client.insert([make_episode(100, rng) for _ in range(2)])

        thread = threading.Thread(target=insert_later)
        thread.start()
        batch = next(iter(client.sample(4, 50, num_batches=1, timeout_seconds=20)))
        received_at = time.monotonic()
        thread.join()
        assert batch["valid"].all() and received_at >= inserted_at[0]
        assert client.info()["batches_sampled"] == 7


def test_min_steps_holds_sampling_until_the_buffer_has_them(start_server):
    server = start_server("--min-steps", "500", capacity=5000)
    with server.client() as client:
        client.insert([make_episode(100, np.random.default_rng(i)) for i in range(3)])
        with pytest.raises(grpc.RpcError) as error:
            next(iter(client.sample(2, 10, num_batches=1, timeout_seconds=0.5)))
        assert error.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "300 steps, sampling needs 500" in error.value.details()
        client.insert([make_episode(100, np.random.default_rng(i)) for i in range(3, 5)])
        assert next(iter(client.sample(2, 10, num_batches=1, timeout_seconds=5)))["valid"].all()


def test_a_sampler_waiting_on_an_empty_buffer_gets_the_first_episodes(start_server):
    server = start_server("--min-steps", "10", capacity=1000)
    got = []
    with server.client() as client:
        thread = threading.Thread(target=lambda: got.append(
            next(iter(client.sample(2, 4, num_batches=1, timeout_seconds=20)))))
        thread.start()
        time.sleep(0.5)
        client.insert([make_episode(10)])
        thread.join(30)
    assert got and got[0]["obs"].shape == (2, 4, 7, 7, 3) and got[0]["valid"].all()


def test_a_failed_sample_stream_keeps_raising_instead_of_hanging(start_server):
    server = start_server(capacity=100)
    codes = []
    with server.client(retries=0) as client, client.sample(2, 4) as batches:
        def consume_twice():
            for _ in range(2):
                try:
                    next(batches)
                except grpc.RpcError as e:
                    codes.append(e.code())

        thread = threading.Thread(target=consume_twice, daemon=True)
        thread.start()
        thread.join(10)
    assert codes == [grpc.StatusCode.FAILED_PRECONDITION] * 2
