"""Real replay server processes on free ports, and episode makers."""

import contextlib
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from replay_server.client import ReplayClient
from replay_server.process import launch, wait_listening

@dataclass
class ServerProcess:
    proc: subprocess.Popen
    address: str
    data_dir: Path
    flags: list[str] = field(default_factory=list)

    def client(self, **kwargs) -> ReplayClient:
        return ReplayClient(self.address, **kwargs)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30) -> int:
        self.proc.send_signal(sig)
        return self.proc.wait(timeout)

    def stderr(self) -> str:
        return self.proc.stderr.read() if self.proc.poll() is not None else ""


@contextlib.contextmanager
def running_servers(tmp_path, launch_process):
    """Yields start(*flags, data_dir=None, capacity=10_000, env=None, **options) -> a running
    ServerProcess, for launch_process(data_dir, flags, env, **options) -> (Popen, attributes to
    set on the ServerProcess); kills what is still running at the end."""
    started = []

    def start(*flags, data_dir=None, capacity=10_000, env=None, **options):
        data_dir = Path(data_dir or tmp_path / "replay")
        flags = ["--capacity-steps", str(capacity), *flags]
        proc, attributes = launch_process(data_dir, flags, env, **options)
        started.append(proc)
        server = ServerProcess(proc, wait_listening(proc), data_dir, flags)
        for name, value in attributes.items():
            setattr(server, name, value)
        if not any(f.startswith("--tls") for f in flags):
            with server.client() as client:
                client.wait_ready()
        return server

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture
def start_server(tmp_path):
    """start_server(*flags, data_dir=None, capacity=10_000, env=None) -> a running ServerProcess."""
    with running_servers(tmp_path, lambda data_dir, flags, env: (
            launch(data_dir, *flags, env=env), {})) as start:
        yield start


def make_episode(steps: int, rng: np.random.Generator | None = None, obs_shape=(7, 7, 3),
                 reward: float = 0.0, tag: int = 0) -> dict[str, np.ndarray]:
    """A Dreamer-style episode; `step` counts 0..T-1 and `tag` is constant, so a sampled row
    shows which episode and which steps it came from."""
    rng = rng or np.random.default_rng(0)
    is_first = np.zeros(steps, bool)
    is_first[0] = True
    is_last = np.zeros(steps, bool)
    is_last[-1] = True
    return {
        "obs": rng.integers(0, 255, (steps, *obs_shape), dtype=np.uint8),
        "action": rng.standard_normal((steps, 3)).astype(np.float32),
        "reward": np.full(steps, reward, np.float32),
        "is_first": is_first, "is_last": is_last, "is_terminal": np.zeros(steps, bool),
        "step": np.arange(steps, dtype=np.int64),
        "tag": np.full(steps, tag, np.int64),
    }


def wait_until(predicate, timeout=10.0) -> bool:
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        time.sleep(0.05)
    return predicate()
