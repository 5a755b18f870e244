"""The fault-injection harness itself, on a trivial target: a Python process that runs the
statements it is sent after tests/fault_server.py's `install`, reporting each one's outcome."""

import errno
import json
import os
import signal
import subprocess
import sys

import pytest

from tests.faults import REPO_ROOT, Faults, start_faulty_server  # noqa: F401 (a fixture)

TARGET = r"""
import json, os, sys, time
from pathlib import Path
from tests.fault_server import install
install(Path(sys.argv[1]))
scope = {"os": os, "Path": Path}
for line in sys.stdin:
    start = time.monotonic()
    try:
        exec(line, scope)
        outcome = {"errno": None}
    except OSError as e:
        outcome = {"errno": e.errno, "type": type(e).__name__, "strerror": e.strerror,
                   "filename": e.filename, "filename2": e.filename2}
    print(json.dumps({**outcome, "seconds": time.monotonic() - start}), flush=True)
"""


class Target:
    def __init__(self, tmp_path):
        self.dir = tmp_path
        self.faults = Faults(tmp_path / "control.json")
        self.proc = subprocess.Popen([sys.executable, "-c", TARGET, str(self.faults.control)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     cwd=REPO_ROOT)

    def run(self, statement: str) -> dict:
        self.proc.stdin.write(statement.replace("DIR", repr(str(self.dir))) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def errnos(self, statement: str, times: int) -> list[int | None]:
        return [self.run(statement)["errno"] for _ in range(times)]


@pytest.fixture
def target(tmp_path):
    target = Target(tmp_path)
    target.run("fd = os.open(DIR + '/a.dat', os.O_RDWR | os.O_CREAT)")
    yield target
    target.proc.kill()
    target.proc.wait()


def test_a_rule_fails_the_fd_call_on_its_path_like_the_real_call(target):
    target.run("other = os.open(DIR + '/b.dat', os.O_RDWR | os.O_CREAT)")
    target.faults.set({"op": "fdatasync", "path": "a.dat", "errno": "ENOSPC", "times": -1})
    failed = target.run("os.fdatasync(fd)")
    assert failed["errno"] == errno.ENOSPC and failed["type"] == "OSError"
    assert failed["strerror"] == os.strerror(errno.ENOSPC) and failed["filename"] is None
    assert target.run("os.fdatasync(other)")["errno"] is None
    assert target.run("os.fsync(fd)")["errno"] is None  # another op


def test_path_calls_carry_their_paths_and_pathlib_goes_through_the_wrappers(target):
    target.faults.set({"op": "unlink", "path": "gone", "errno": "ENOENT", "times": -1},
                      {"op": "rename", "path": "new", "errno": "EXDEV"})
    unlinked = target.run("Path(DIR, 'gone').unlink()")
    assert unlinked["type"] == "FileNotFoundError"
    assert unlinked["filename"] == str(target.dir / "gone")
    assert target.run("os.remove(DIR + '/gone')")["errno"] == errno.ENOENT
    renamed = target.run("Path(DIR, 'a.dat').rename(DIR + '/new')")
    assert renamed["errno"] == errno.EXDEV
    assert (renamed["filename"], renamed["filename2"]) == (str(target.dir / "a.dat"),
                                                           str(target.dir / "new"))


def test_after_skips_calls_and_times_limits_them(target):
    target.faults.set({"op": "write", "path": "a.dat", "errno": "EIO", "after": 2, "times": 2})
    assert target.errnos("os.write(fd, b'x')", 6) == [None, None, errno.EIO, errno.EIO, None, None]
    target.faults.set({"op": "write", "errno": "EIO", "after": 1, "times": -1})
    assert target.errnos("os.write(fd, b'x')", 4) == [None, errno.EIO, errno.EIO, errno.EIO]


def test_a_new_control_file_restarts_the_counts(target):
    rule = {"op": "ftruncate", "errno": "EFBIG", "after": 1}
    target.faults.set(rule)
    assert target.errnos("os.ftruncate(fd, 1)", 2) == [None, errno.EFBIG]
    target.faults.set(rule)
    assert target.errnos("os.ftruncate(fd, 1)", 2) == [None, errno.EFBIG]
    target.faults.clear()
    assert target.errnos("os.ftruncate(fd, 1)", 2) == [None, None]


def test_a_delay_without_errno_only_slows_the_call_and_fired_marks_its_start(target):
    target.faults.set({"op": "preadv", "delay": 0.3, "after": 1, "fired": "slow"})
    assert target.run("os.preadv(fd, [bytearray(1)], 0)")["seconds"] < 0.3
    assert not target.faults.has_fired("slow")
    slow = target.run("os.preadv(fd, [bytearray(1)], 0)")
    assert slow["errno"] is None and slow["seconds"] >= 0.3
    target.faults.wait_fired("slow", timeout=1)
    assert target.run("os.preadv(fd, [bytearray(1)], 0)")["seconds"] < 0.3  # times: 1


def test_an_fd_opened_by_open_is_matched_by_its_path(target):
    target.run("f = open(DIR + '/journal-000001.log', 'ab')")
    target.faults.set({"op": "fsync", "path": "journal-", "errno": "EIO"})
    assert target.errnos("os.fsync(f.fileno())", 2) == [errno.EIO, None]


def test_a_failing_close_still_frees_the_fd(target):
    target.faults.set({"op": "close", "path": "a.dat", "errno": "EIO"})
    assert target.run("os.close(fd)")["errno"] == errno.EIO
    assert target.run("os.fstat(fd)")["errno"] == errno.EBADF


def test_the_wrappers_look_like_the_originals(target):
    checks = ("assert os.open.__name__ == 'open' and os.open.__doc__",
              "assert os.open in os.supports_dir_fd and os.unlink in os.supports_dir_fd",
              "assert os.writev(fd, [b'ab', b'c']) == 3 and os.pwrite(fd, b'z', 0) == 1",
              "assert os.pread(fd, 3, 0) == b'zbc'",
              "os.mkdir(DIR + '/d'); os.replace(DIR + '/d', DIR + '/e')")
    assert [target.run(check)["errno"] for check in checks] == [None] * len(checks)


def test_a_crash_rule_kills_the_process(target):
    target.faults.set({"op": "fdatasync", "crash": True})
    target.proc.stdin.write("os.fdatasync(fd)\n")
    target.proc.stdin.flush()
    assert target.proc.wait(10) == -signal.SIGKILL


def test_a_malformed_rule_is_refused_before_it_reaches_the_process(tmp_path):
    faults = Faults(tmp_path / "control.json")
    for rule in ({"op": "chmod"}, {"op": "open", "errno": "ENOPE"}, {"op": "open", "when": 1},
                 {"op": "open", "times": -2}):
        with pytest.raises(ValueError, match="fault rule 0"):
            faults.set(rule)


def test_the_replay_server_runs_under_the_harness(start_faulty_server):
    # Only the wiring: a start-up rule acts, a rule set later reaches the running server.
    server = start_faulty_server(rules=[{"op": "mkdir", "path": "episodes", "fired": "mkdir"}],
                                 capacity=100)
    assert server.faults.has_fired("mkdir")
    server.faults.set({"op": "open", "fired": "open", "times": -1})
    with server.client() as client:
        client.checkpoint()
    server.faults.wait_fired("open", timeout=5)
    assert server.stop() == 0
