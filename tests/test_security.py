"""Bearer-token auth and TLS."""

import os
import subprocess
import sys

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from replay_server.client import ReplayClient
from tests.conftest import make_episode


def every_rpc(client):
    """One call of each ReplayService RPC."""
    return {
        "InsertEpisodes": lambda: client.insert([make_episode(10)]),
        "SampleSequences": lambda: next(iter(client.sample(1, 5, num_batches=1))),
        "GetInfo": client.info,
        "Checkpoint": client.checkpoint,
    }


def test_auth_token_is_required_on_every_rpc(start_server):
    server = start_server("--auth-token", "s3cret", capacity=500)
    with server.client(token="s3cret") as good:
        for name, call in every_rpc(good).items():
            call()
        stored = good.info()["num_episodes"]
    for token in (None, "wrong"):
        with server.client(token=token, retries=0) as bad:
            for name, call in every_rpc(bad).items():
                with pytest.raises(grpc.RpcError) as error:
                    call()
                assert error.value.code() == grpc.StatusCode.UNAUTHENTICATED, (token, name)
    with server.client(token="s3cret") as good:
        assert good.info()["num_episodes"] == stored  # the refused inserts stored nothing
    # Health probes carry no credentials, so they stay open.
    health = health_pb2_grpc.HealthStub(grpc.insecure_channel(server.address))
    assert health.Check(health_pb2.HealthCheckRequest()).status == \
        health_pb2.HealthCheckResponse.SERVING


def test_the_token_can_come_from_the_environment(start_server):
    server = start_server(capacity=500, env={"REPLAY_AUTH_TOKEN": "from-env"})
    with server.client(retries=0) as bad, pytest.raises(grpc.RpcError) as error:
        bad.info()
    assert error.value.code() == grpc.StatusCode.UNAUTHENTICATED
    with server.client(token="from-env") as good:
        assert good.info()["num_episodes"] == 0


@pytest.mark.parametrize("how", ["env", "flag", "file"])
def test_an_empty_token_is_refused_instead_of_turning_auth_off(tmp_path, how):
    """REPLAY_AUTH_TOKEN="" used to start a server with no authentication at all."""
    empty = tmp_path / "token"
    empty.write_text("  \n")
    flags = {"env": [], "flag": ["--auth-token", ""], "file": ["--auth-token-file", str(empty)]}
    env = {k: v for k, v in os.environ.items() if k != "REPLAY_AUTH_TOKEN"}
    result = subprocess.run(
        [sys.executable, "-m", "replay_server", "--port", "0", "--data-dir", str(tmp_path / "d"),
         "--capacity-steps", "10", *flags[how]], capture_output=True, text=True, timeout=60,
        env={**env, **({"REPLAY_AUTH_TOKEN": ""} if how == "env" else {})})
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert "token is empty" in lines[-1] and "Traceback" not in result.stderr


def test_the_token_can_come_from_a_file(start_server, tmp_path):
    token = tmp_path / "token"
    token.write_text("from-file\n")
    server = start_server("--auth-token-file", str(token), capacity=500)
    assert "from-file" not in " ".join(server.proc.args)
    with server.client(retries=0) as bad, pytest.raises(grpc.RpcError) as error:
        bad.info()
    assert error.value.code() == grpc.StatusCode.UNAUTHENTICATED
    with server.client(token="from-file") as good:
        assert good.info()["num_episodes"] == 0


@pytest.fixture
def certificate(tmp_path):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost",
                    "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True)
    return cert, key


def test_tls(start_server, certificate):
    cert, key = certificate
    server = start_server("--tls-cert", str(cert), "--tls-key", str(key), capacity=500)
    port = server.address.rsplit(":", 1)[1]
    with ReplayClient(f"localhost:{port}", tls=cert) as client:
        client.wait_ready()
        client.insert([make_episode(10, np.random.default_rng(0))])
        assert client.info()["num_episodes"] == 1
    with ReplayClient(f"localhost:{port}", retries=0) as plain:
        with pytest.raises(grpc.RpcError) as error:
            plain.info()
        assert error.value.code() == grpc.StatusCode.UNAVAILABLE
