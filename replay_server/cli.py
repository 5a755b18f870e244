"""`python -m replay_server` / `cdreamer replay-server`: run the replay service."""

import argparse
import ctypes
import logging
import os
import resource
import select
import signal
import socket
import sys
import threading
import time
from pathlib import Path

from replay_server.admission import ADMISSIONS
from replay_server.batches import FileBudget, cache_budget
from replay_server.buffer import ReplayBuffer, check_stored_config
from replay_server.config import (MAX_TABLES, load_tables_file, parse_table_flag, table_config,
                                  table_dir)
from replay_server.errors import ReplayError
from replay_server.sampling import SAMPLINGS
from replay_server.service import ReplayServer, ServerOptions, close_tables
from replay_server.syncer import FileSyncer
from replay_server.tensors import parse_field_spec

log = logging.getLogger("replay_server")
TOKEN_ENV = "REPLAY_AUTH_TOKEN"


def build_parser() -> argparse.ArgumentParser:
    p = OneLineErrorParser(
        prog="replay-server", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="The continual-dreamer replay service: admission, sampling and rate "
        "limiting over gRPC, for one or more named tables.")
    p.add_argument("--data-dir", required=True, type=Path, help="where episodes and state live")
    p.add_argument("--capacity-steps", required=True, type=int,
                   help="the default table's capacity, in rows (an episode of n transitions "
                   "is n + 1 rows)")
    p.add_argument("--admission", default="fifo", choices=sorted(ADMISSIONS),
                   help="which episodes stay when the table is full")
    p.add_argument("--sampling", default="uniform", choices=sorted(SAMPLINGS),
                   help="which episodes sampled sequences come from")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--port", type=int, default=50051, help="0 picks a free port (printed)")
    p.add_argument("--seed", type=int, default=0, help="seeds admission and sampling")
    p.add_argument("--recent-fraction", type=float, default=0.5,
                   help="recent sampling: share of draws from the triangular distribution")
    p.add_argument("--reward-temperature", type=float, default=1.0, help="reward sampling")
    p.add_argument("--reward-field", default="reward", help="field summed into episode return")
    p.add_argument("--coverage-field", default="obs", help="field coverage admission embeds")
    p.add_argument("--samples-per-insert", type=float, default=0.0,
                   help="rate limit: sampled steps per inserted step (0: none)")
    p.add_argument("--min-steps", type=int, default=0, help="rate limit: steps before sampling")
    p.add_argument("--field", action="append", default=[], metavar="NAME:DTYPE:SHAPE",
                   help="fix the signature up front, e.g. obs:uint8:64x64x3 (repeat per field)")
    p.add_argument("--no-fsync", dest="fsync", action="store_false",
                   help="acknowledge inserts once written to the OS, not synced to disk")
    p.add_argument("--allow-nonfinite", action="store_true", help="accept NaN/inf in floats")
    p.add_argument("--snapshot-every", type=int, default=1000,
                   help="inserts between automatic snapshots")
    p.add_argument("--auth-token", help="require 'authorization: Bearer TOKEN' (None: the "
                   f"value of ${TOKEN_ENV}, if set); without TLS it travels in plaintext")
    p.add_argument("--auth-token-file", type=Path,
                   help="read the token from this file (keeps it out of the command line)")
    p.add_argument("--tls-cert", type=Path, help="PEM certificate chain (with --tls-key)")
    p.add_argument("--tls-key", type=Path, help="PEM private key (with --tls-cert)")
    p.add_argument("--max-message-mb", type=float, default=16.0,
                   help="largest gRPC message either way")
    p.add_argument("--workers", type=int, default=8,
                   help="threads for blocking work, per pool (inserts; samples)")
    p.add_argument("--max-concurrent-rpcs", type=int, default=1024,
                   help="ReplayService calls in progress at once (health aside); more get "
                   "RESOURCE_EXHAUSTED")
    p.add_argument("--stall-seconds", type=float, default=60.0,
                   help="a sample stream whose client takes no message this long is ended")
    p.add_argument("--max-sample-rows", type=int, default=4096, help="largest batch_size")
    p.add_argument("--max-batch-mb", type=float, default=1024.0,
                   help="largest batch (batch_size x sequence bytes), in MiB")
    p.add_argument("--max-sample-files", type=int, default=4096,
                   help="episode files open at once for batches in flight, over all tables")
    p.add_argument("--cache-mb", type=float, default=256.0,
                   help="stored episodes also held in memory, newest first, over all tables: "
                   "sampling reads them without opening files (0: none)")
    p.add_argument("--max-metadata-keys", type=int, default=32, help="metadata keys per episode")
    p.add_argument("--max-metadata-bytes", type=int, default=4096,
                   help="metadata bytes (keys and values) per episode")
    p.add_argument("--stage-factor", type=float, default=2.0,
                   help="a stream stages at most this x the capacity in bytes (+ one episode)")
    p.add_argument("--max-staged-mb", type=float, default=4096.0,
                   help="all open insert streams together stage at most this, in MiB")
    p.add_argument("--dedup-window", type=int, default=10_000,
                   help="insert ids remembered for exactly-once retries")
    p.add_argument("--table", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                   help="another table, with the top-level settings but for those given, e.g. "
                   "impala:capacity_steps=20000,sampling=queue (repeat per table)")
    p.add_argument("--tables-file", type=Path,
                   help="more tables from a TOML file of [tables.NAME] sections")
    p.add_argument("--grace", type=float, default=10.0, help="seconds to drain on SIGTERM")
    p.add_argument("--stop-with-parent", action="store_true",
                   help="stop (draining as on SIGTERM) when the process that started it exits")
    p.add_argument("--status-interval", type=float, default=60.0, help="seconds between status lines")
    p.add_argument("--log-level", default="INFO", type=str.upper,
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="log to stderr from this level")
    return p


class OneLineErrorParser(argparse.ArgumentParser):
    """A bad flag prints one line naming it (not the usage first) and exits 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _flag(message: str) -> str:
    """Names the flag in a config error: 'capacity_steps: ...' -> '--capacity-steps: ...'."""
    name, sep, rest = message.partition(":")
    return f"--{name.replace('_', '-')}:{rest}" if sep and name.isidentifier() else message


def main(argv: list[str] | None = None) -> None:
    _limit_malloc_arenas()
    parser = build_parser()
    args = parser.parse_args(argv)
    stop = StopSignal()  # set up first: a SIGTERM during start-up still stops cleanly
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if bool(args.tls_cert) != bool(args.tls_key):
        parser.error("--tls-cert and --tls-key go together")
    for flag, value in (("--port", 0 <= args.port <= 65535), ("--workers", args.workers > 0),
                        ("--max-message-mb", 0 < args.max_message_mb <= 2047),
                        ("--max-batch-mb", args.max_batch_mb > 0),
                        ("--max-concurrent-rpcs", args.max_concurrent_rpcs > 0),
                        ("--stall-seconds", args.stall_seconds > 0),
                        ("--status-interval", args.status_interval > 0)):
        if not value:
            parser.error(f"{flag}: invalid value")
    tables, syncer = {}, FileSyncer()  # one for all tables, as the budgets
    try:
        token = _auth_token(args)
        tls = [path.read_bytes() for path in (args.tls_cert, args.tls_key)] if args.tls_cert else [None, None]
        configs = _table_configs(args)
        _check_port_free(args.host, args.port)
        _raise_open_files_limit(args.max_sample_files)
        files, cache = FileBudget(args.max_sample_files), cache_budget(args.cache_mb)
        for name, config in configs.items():  # every table's, before opening any
            check_stored_config(config, table_dir(args.data_dir, name), name)
        for name, config in configs.items():
            tables[name] = ReplayBuffer(config, table_dir(args.data_dir, name), name, files, cache,
                                        syncer)
        server = ReplayServer(tables, ServerOptions(
            host=args.host, port=args.port, max_message_bytes=int(args.max_message_mb * 2**20),
            workers=args.workers, max_concurrent_rpcs=args.max_concurrent_rpcs,
            stall_seconds=args.stall_seconds, auth_token=token,
            tls_cert=tls[0], tls_key=tls[1], seed=args.seed))
    except (ValueError, OSError) as e:
        _close_quietly(tables)
        syncer.close()
        parser.error(_flag(str(e)))
    if args.stop_with_parent:
        threading.Thread(target=_watch_parent, args=(os.getppid(), stop), daemon=True).start()
    print(f"replay server listening on {args.host}:{server.port}", flush=True)
    for name, table in tables.items():
        info = table.info()
        log.info("table %r: admission %s, sampling %s, capacity %d steps, %d episodes (%d "
                 "steps) restored from %s", name, table.config.admission, table.config.sampling,
                 table.config.capacity_steps, info["num_episodes"], info["num_steps"],
                 table.dir.root)
    _report_until(stop, tables, args.status_interval)
    log.info("shutting down: draining for up to %.0f s", args.grace)
    try:
        server.stop(args.grace)
    except ReplayError as e:
        log.error("the final snapshot failed (%s); the journal holds every acknowledged "
                  "episode and the next start replays it", e)
        sys.exit(1)
    finally:
        syncer.close()
    log.info("stopped cleanly")


def _table_configs(args) -> dict:
    """The default table from the top-level flags, then those of --table and --tables-file."""
    base = dict(
        capacity_steps=args.capacity_steps, admission=args.admission, sampling=args.sampling,
        seed=args.seed, recent_fraction=args.recent_fraction,
        reward_temperature=args.reward_temperature, reward_field=args.reward_field,
        coverage_field=args.coverage_field, samples_per_insert=args.samples_per_insert,
        min_steps=args.min_steps, fsync=args.fsync, allow_nonfinite=args.allow_nonfinite,
        snapshot_every=args.snapshot_every, max_sample_rows=args.max_sample_rows,
        max_batch_bytes=int(args.max_batch_mb * 2**20),
        max_metadata_keys=args.max_metadata_keys, max_metadata_bytes=args.max_metadata_bytes,
        stage_factor=args.stage_factor, dedup_window=args.dedup_window,
        max_staged_bytes=int(args.max_staged_mb * 2**20),
        signature=dict(parse_field_spec(s) for s in args.field) or None)
    named = [parse_table_flag(text) for text in args.table]
    if args.tables_file:
        named += list(load_tables_file(args.tables_file).items())
    configs = {"": table_config(base, {}, "")}
    for name, settings in named:
        if name in configs:
            raise ValueError(f"table: {name!r} is given twice (--table, --tables-file)")
        configs[name] = table_config(base, settings, name)
    if len(configs) > MAX_TABLES:
        raise ValueError(f"table: {len(configs)} tables, at most {MAX_TABLES}")
    return configs


def _check_port_free(host: str, port: int) -> None:
    """Binds the address once before gRPC does: gRPC's own refusal also prints a C-level log
    line, and the promise is one line."""
    if port == 0:
        return
    shown = f"[{host.strip('[]')}]" if ":" in host else host
    try:
        for family, kind, proto, _, address in set(socket.getaddrinfo(
                host.strip("[]"), port, type=socket.SOCK_STREAM)):
            with socket.socket(family, kind, proto) as probe:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                probe.bind(address)
    except OSError as e:
        raise ValueError(f"port: cannot bind {shown}:{port} ({e.strerror or e})") from None


def _close_quietly(tables: dict) -> None:
    """Closes the tables opened before a start-up failure."""
    try:
        close_tables(tables)
    except ReplayError as e:
        log.error("closing the tables opened so far: %s", e)


def _limit_malloc_arenas(arenas: int = 2) -> None:
    """glibc gives each thread that allocates its own malloc arena (up to 8 per core), where
    the pool threads' message buffers fragment: in 10-minute soaks RSS rose 6.9 % after the
    first minute without this, 3.9 % with it (both within swings of +-3 MB). Set before any
    thread starts; a no-op where the C library has no mallopt."""
    try:
        ctypes.CDLL(None).mallopt(-8, arenas)  # M_ARENA_MAX
    except (AttributeError, OSError):
        pass


def _auth_token(args) -> str | None:
    """The token from --auth-token-file or --auth-token/$REPLAY_AUTH_TOKEN; an empty one is
    refused (it would silently turn authentication off)."""
    given = args.auth_token if args.auth_token is not None else os.environ.get(TOKEN_ENV)
    if args.auth_token_file and given is not None:
        raise ValueError(f"auth_token_file: give either it or --auth-token/${TOKEN_ENV}, not both")
    if args.auth_token_file:
        token, source = args.auth_token_file.read_text().strip(), "auth_token_file"
    else:
        token, source = given, "auth_token"
    if token is not None and not token.strip():
        raise ValueError(f"{source}: the token is empty (unset {TOKEN_ENV} to run without "
                         "authentication)")
    return token


def _raise_open_files_limit(sample_files: int) -> None:
    """Lifts the soft open-files limit to the hard one; refuses a --max-sample-files that would
    leave too few for inserts, journals and sockets."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < hard:
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
        soft = hard
    if sample_files > soft // 2:
        raise ValueError(f"max_sample_files: {sample_files} is over half the open-files limit "
                         f"({soft}); lower it or raise the limit (ulimit -n)")


class StopSignal:
    """Set by SIGTERM, SIGINT or `set()` from any thread; `wait` wakes as soon as it is.

    Not a threading.Event set by a signal handler: Python runs handlers in the main thread
    between bytecodes, so one that takes the event's lock can deadlock against a main thread
    inside `Event.wait`, and a signal the kernel hands to one of gRPC's threads reaches Python
    only when the main thread next wakes (up to a status interval later). The C-level handler
    writes to the wakeup fd from whichever thread takes the signal, and that wakes `select`."""

    def __init__(self):
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)
        signal.set_wakeup_fd(self._write)
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: None)

    def set(self) -> None:
        os.write(self._write, b"\0")

    def wait(self, timeout: float) -> bool:
        """True once set (the pipe is never drained), after at most `timeout` seconds."""
        return bool(select.select([self._read], [], [], timeout)[0])


def _watch_parent(parent: int, stop: StopSignal) -> None:
    while not stop.wait(1.0):
        if os.getppid() != parent:  # re-parented: the owner is gone
            log.warning("the process that started this server (pid %d) exited", parent)
            stop.set()


def _report_until(stop: StopSignal, tables: dict[str, ReplayBuffer], interval: float) -> None:
    """Logs a status line per table every `interval` seconds until `stop` is set."""
    last, then = {n: t.info() for n, t in tables.items()}, time.monotonic()
    while not stop.wait(interval):
        now = time.monotonic()
        dt = now - then
        for name, table in tables.items():
            info = table.info()
            rate = {k: (info[k] - last[name][k]) / dt for k in
                    ("episodes_received", "steps_received", "batches_sampled", "steps_sampled")}
            log.info("status%s: %d episodes, %d/%d steps; insert %.1f episodes/s (%.0f steps/s); "
                     "sample %.1f batches/s (%.0f steps/s)", f" (table {name})" if name else "",
                     info["num_episodes"],
                     info["num_steps"], info["capacity_steps"], rate["episodes_received"],
                     rate["steps_received"], rate["batches_sampled"], rate["steps_sampled"])
            last[name] = info
        then = now
