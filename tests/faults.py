"""Replay servers whose file calls fail on cue (tests/fault_server.py has the rule format).

    from tests.faults import start_faulty_server  # the fixture, imported into the test module

    def test_a_failed_sync_is_refused(start_faulty_server):
        server = start_faulty_server(capacity=1000)
        server.faults.set({"op": "fdatasync", "path": "journal-", "errno": "EIO", "fired": "sync"})
        with pytest.raises(grpc.RpcError):
            server.client().insert([make_episode(10)])
        server.faults.wait_fired("sync")
        server.faults.clear()
        server.client().insert([make_episode(10)])
        assert server.stop() == 0

`rules=` on start applies them from the first call (start-up faults). `fired` names without a
slash are files in the server's own faults dir; `set` removes them first, so a name can be
waited on again.
"""

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from tests.conftest import running_servers
from tests.fault_server import parse_rules

REPO_ROOT = Path(__file__).absolute().parent.parent


class Faults:
    """The control file of one faulty process; every change applies from its next file call."""

    def __init__(self, control: Path):
        self.control = Path(control)
        self.set()

    def fired_path(self, name: str) -> Path:
        return Path(name) if "/" in name else self.control.parent / name

    def set(self, *rules: dict) -> None:
        """Replaces all rules (their counts restart); ValueError for a malformed one."""
        rules = [{**r, **({"fired": str(self.fired_path(r["fired"]))} if r.get("fired") else {})}
                 for r in rules]
        parse_rules(rules)
        for rule in rules:
            if rule.get("fired"):
                Path(rule["fired"]).unlink(missing_ok=True)
        tmp = self.control.with_suffix(".tmp")
        tmp.write_text(json.dumps(rules))
        os.replace(tmp, self.control)  # a new inode: the server always sees the change

    def clear(self) -> None:
        self.set()

    def has_fired(self, name: str) -> bool:
        return self.fired_path(name).exists()

    def wait_fired(self, name: str, timeout: float = 10.0) -> None:
        end = time.monotonic() + timeout
        while not self.has_fired(name):
            if time.monotonic() > end:
                raise TimeoutError(f"fault rule {name!r} did not act within {timeout} s")
            time.sleep(0.01)


def launch_faulty(control: Path, data_dir: Path, *flags: str,
                  env: dict | None = None) -> subprocess.Popen:
    """Like replay_server.process.launch, under tests/fault_server.py."""
    command = [sys.executable, "-m", "tests.fault_server", "--control", str(control), "--",
               "--port", "0", "--data-dir", str(data_dir), *flags]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO_ROOT, env={**os.environ, **(env or {})})


@pytest.fixture
def start_faulty_server(tmp_path):
    """start_faulty_server(*flags, data_dir=None, capacity=10_000, env=None, rules=()) ->
    a running ServerProcess with `.faults` (a Faults)."""
    def launch_process(data_dir, flags, env, rules=()):
        faults = Faults(Path(tempfile.mkdtemp(prefix="faults-", dir=tmp_path)) / "control.json")
        faults.set(*rules)
        return launch_faulty(faults.control, data_dir, *flags, env=env), {"faults": faults}

    with running_servers(tmp_path, launch_process) as start:
        yield start
