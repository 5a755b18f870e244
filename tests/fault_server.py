"""The replay server with faults injected into its os-level file calls.

    python -m tests.fault_server --control CONTROL.json -- --data-dir D --capacity-steps N ...

(`python tests/fault_server.py ...` works too.) Before the server is imported, the os
functions in OPS are replaced by wrappers that look like the originals (name, docstring,
membership of os.supports_fd and the like) and, on each call, stat CONTROL.json: whenever its
inode, mtime or size changes it is re-read, and every rule's counts restart. It holds a list
of rules; a call that a rule matches may be delayed, fail with an errno, or kill the process:

    {"op": "fdatasync",   one of OPS; os.remove counts as "unlink"
     "path": "journal-",  a substring of the call's path: for fd calls the path the fd was
                          opened with (else /proc/self/fd's), for rename/replace either one
     "after": 0,          let the first N matching calls through
     "times": 1,          then act on this many (-1: on every later one)
     "delay": 0.0,        seconds to sleep before the call goes on or fails
     "errno": "ENOSPC",   fail with OSError(errno, strerror[, path[, None, path2]]) as the
                          real call would (fd calls carry no path); none: only the delay
     "crash": false,      SIGKILL the process instead (writes it made still reach the disk:
                          a crash, not a power cut)
     "fired": "/tmp/f"}   a file created the first time the rule acts, before its delay

Rules act in order on a call (each one matching counts it); the first that fails or crashes
ends it. A failing close first really closes the fd, as Linux does.
"""

import errno as errnos
import functools
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

FD_OPS = ("close", "write", "writev", "pwrite", "pread", "preadv", "fsync", "fdatasync",
          "ftruncate")
PATH_OPS = ("open", "unlink", "mkdir")
TWO_PATH_OPS = ("rename", "replace")
OPS = FD_OPS + PATH_OPS + TWO_PATH_OPS
WRAPPED = {**{op: op for op in OPS}, "remove": "unlink"}  # os attribute -> rule op
_SUPPORT_SETS = ("supports_fd", "supports_dir_fd", "supports_follow_symlinks",
                 "supports_effective_ids")
_REAL_OPEN, _REAL_CLOSE = os.open, os.close


@dataclass
class Rule:
    op: str
    path: str = ""
    after: int = 0
    times: int = 1
    delay: float = 0.0
    errno: int | None = None
    crash: bool = False
    fired: str | None = None
    seen: int = 0  # matching calls so far

    def take(self) -> int:
        """Counts one matching call: the how-manieth time the rule acts on it (0: it does not)."""
        self.seen += 1
        turn = self.seen - self.after
        return turn if turn >= 1 and (self.times < 0 or turn <= self.times) else 0


def parse_rules(data: list) -> list[Rule]:
    """Rules from the control file's JSON; ValueError naming what is wrong."""
    if not isinstance(data, list):
        raise ValueError(f"fault rules: expected a list, got {type(data).__name__}")
    rules = []
    for number, item in enumerate(data):
        where = f"fault rule {number}"
        if not isinstance(item, dict):
            raise ValueError(f"{where}: expected an object, got {item!r}")
        if unknown := set(item) - (set(Rule.__dataclass_fields__) - {"seen"}):
            raise ValueError(f"{where}: unknown keys {sorted(unknown)}")
        if item.get("op") not in OPS:
            raise ValueError(f"{where}: op {item.get('op')!r} is not one of {OPS}")
        code = item.get("errno")
        if isinstance(code, str):
            if not hasattr(errnos, code):
                raise ValueError(f"{where}: unknown errno {code!r}")
            code = getattr(errnos, code)
        rule = Rule(**{**item, "errno": code})
        if rule.after < 0 or rule.times < -1 or rule.delay < 0:
            raise ValueError(f"{where}: after and delay must be >= 0, times >= -1")
        rules.append(rule)
    return rules


class Injector:
    """The rules of one control file, and the fd -> path map the wrappers keep."""

    def __init__(self, control: Path):
        self.control = Path(control).absolute()
        self.rules: list[Rule] = []
        self._stamp = None
        self._lock = threading.Lock()
        self._paths: dict[int, str] = {}

    def _reload(self) -> None:
        try:
            st = os.stat(self.control)
            stamp = (st.st_ino, st.st_mtime_ns, st.st_size)
        except FileNotFoundError:
            stamp = None
        if stamp == self._stamp:
            return
        try:
            self.rules = parse_rules(json.loads(self.control.read_text())) if stamp else []
        except (OSError, ValueError) as e:  # keep the old rules; the next change may be good
            print(f"fault_server: control file {self.control}: {e}", file=sys.stderr, flush=True)
        self._stamp = stamp

    def path_of(self, fd: int) -> str:
        if (path := self._paths.get(fd)) is not None:
            return path
        try:  # opened by other means (open(), socket)
            return os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            return ""

    def match(self, op: str, paths) -> tuple[list[tuple[Rule, int]], tuple[str, ...]]:
        """The rules acting on this call with their turns, and the call's path(s) (`paths()`,
        looked up only when a rule names the op)."""
        with self._lock:
            self._reload()
            candidates = [r for r in self.rules if r.op == op]
            if not candidates:
                return [], ()
            names = paths()
            turns = [(r, r.take()) for r in candidates if any(r.path in p for p in names)]
            return [(r, turn) for r, turn in turns if turn], names

    @staticmethod
    def act(acting: list[tuple[Rule, int]], op: str, names: tuple[str, ...]) -> None:
        for rule, turn in acting:
            if rule.fired and turn == 1:
                _REAL_CLOSE(_REAL_OPEN(rule.fired, os.O_WRONLY | os.O_CREAT, 0o644))
        for rule, _ in acting:
            time.sleep(rule.delay)
            if rule.crash:
                os.kill(os.getpid(), signal.SIGKILL)
            if rule.errno is not None:
                raise _error(rule.errno, op, names)

    def wrap(self, name: str, original):
        op = WRAPPED[name]
        paths = _PATHS[op if op in TWO_PATH_OPS else "fd" if op in FD_OPS else "path"]

        def names(args, kwargs):
            return paths(args, kwargs, self.path_of)

        @functools.wraps(original)
        def wrapper(*args, **kwargs):
            acting, called = self.match(op, lambda: names(args, kwargs))
            self.act(acting, op, called)
            result = original(*args, **kwargs)
            if op == "open":
                self._paths[result] = names(args, kwargs)[0]
            return result

        @functools.wraps(original)
        def close(*args, **kwargs):  # Linux frees the fd even when close fails
            acting, called = self.match(op, lambda: names(args, kwargs))
            self._paths.pop(_arg(args, kwargs, "fd"), None)
            original(*args, **kwargs)
            self.act(acting, op, called)

        return close if op == "close" else wrapper


def _fd_path(args, kwargs, path_of) -> tuple[str]:
    fd = _arg(args, kwargs, "fd")
    return (path_of(fd if isinstance(fd, int) else fd.fileno()),)


_PATHS = {
    "fd": _fd_path,
    "path": lambda args, kwargs, _: (os.fsdecode(_arg(args, kwargs, "path")),),
    "rename": lambda args, kwargs, _: (os.fsdecode(_arg(args, kwargs, "src")),
                                       os.fsdecode(_arg(args, kwargs, "dst", 1))),
}
_PATHS["replace"] = _PATHS["rename"]


def _arg(args: tuple, kwargs: dict, name: str, position: int = 0):
    return args[position] if len(args) > position else kwargs[name]


def _error(code: int, op: str, paths: tuple[str, ...]) -> OSError:
    if op in FD_OPS:
        return OSError(code, os.strerror(code))
    if op in TWO_PATH_OPS:
        return OSError(code, os.strerror(code), paths[0], None, paths[1])
    return OSError(code, os.strerror(code), paths[0])


def install(control: Path) -> Injector:
    """Replaces the os functions in WRAPPED for the rest of this process."""
    injector = Injector(control)
    for name in WRAPPED:
        original = getattr(os, name)
        wrapper = injector.wrap(name, original)
        for support in _SUPPORT_SETS:
            if original in getattr(os, support):
                getattr(os, support).add(wrapper)
        setattr(os, name, wrapper)
    return injector


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 3 or argv[0] != "--control" or argv[2] != "--":
        sys.exit("usage: python -m tests.fault_server --control CONTROL.json -- SERVER_FLAGS...")
    install(Path(argv[1]))
    from replay_server import cli  # after install: nothing may hold the real functions
    cli.main(argv[3:])


if __name__ == "__main__":
    main()
