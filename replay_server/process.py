"""Starts the replay server as its own process and waits for the address it listens on.

    proc = launch(Path("run/replay"), "--capacity-steps", "100000")
    address = wait_listening(proc)  # "127.0.0.1:40123"
"""

import os
import re
import select
import subprocess
import sys
import time
from pathlib import Path

LISTENING = re.compile(r"listening on (\S+):(\d+)")


def launch(data_dir: Path, *flags: str, env: dict | None = None, stderr=subprocess.PIPE,
           new_session: bool = False) -> subprocess.Popen:
    """`python -m replay_server --port 0 --data-dir DATA_DIR FLAGS...` (port 0: a free one).
    `new_session`: a terminal's Ctrl-C does not reach it; its owner stops it (SIGTERM), and it
    stops by itself when its owner dies (`--stop-with-parent`), so it never outlives the owner
    holding the data dir's lock."""
    command = [sys.executable, "-m", "replay_server", "--port", "0", "--data-dir", str(data_dir),
               *(["--stop-with-parent"] if new_session else []), *flags]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=stderr, text=True,
                            env={**os.environ, **(env or {})}, start_new_session=new_session)


def wait_listening(proc: subprocess.Popen, timeout: float = 30) -> str:
    """HOST:PORT from the server's one stdout line; raises with its stderr if it exits first."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        ready, _, _ = select.select([proc.stdout], [], [], 0.1)
        if ready:
            line = proc.stdout.readline()
            if match := LISTENING.search(line):
                return f"{match[1]}:{match[2]}"
        if proc.poll() is not None:
            err = proc.stderr.read() if proc.stderr else ""
            raise RuntimeError(f"replay server exited with {proc.returncode}: {err.strip()}")
    raise TimeoutError("replay server did not print its address in time")
