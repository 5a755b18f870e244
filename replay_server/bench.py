"""`python -m replay_server.bench [--quick] [--out docs/bench/replay_server.json]`,
`python -m replay_server.bench --soak MINUTES [--out docs/bench/replay_server_soak.json]`.

Measures the real server (a subprocess on a free port, temp data dir) against its limits,
measured in the same run since the machine is shared and noisy. The headline figures are three
ratios of pixel MB/s (`headline_ratios`), each on a fresh server filled to capacity:

- insert, `--no-fsync`, 2 writers x 8 episodes per call, over plain grpcio streaming 1 MiB
  `bytes` messages client->server over loopback (`measure_raw`'s stream); target >= 0.70;
- sample, 16x64 batches read by one prefetching client, over the same stream server->client;
  target >= 0.70;
- insert, fsync (durable), 2 writers x 8 episodes per call, over the disk's rate of writing
  the same 1.2 MB files with an fdatasync each (`disk_limit`: the better of one by one and
  overlapped as the server does); target >= 0.85.

Each ratio takes ROUNDS (3) rounds of a fresh measurement of its limit and, right after it, of
the figure (`interleave`; each measurement begins with os.sync(), so the write-back of earlier
--no-fsync inserts does not compete with it). The round's ratio is figure / limit; the report
gives the three rounds' values and ratios and their median, the headline ratio.

Everything else is measured once and given as is: the insert grid (pixel 1, 8 and 32 episodes
per call, symbolic 1; 1 and 2 writers; fsync on and off), sampling of each kind, each raw
grpcio mode and raw disk mode, admission, eviction and sample latency under inserts.

Settings: FIFO admission, uniform sampling, capacity 50k steps (500 episodes)
for pixels and 200k steps (2000 episodes) for symbolic observations; each
server is filled to capacity before timing, so every timed insert evicts.
MB = 1e6 bytes of array payload. Sample latency: the wait for each next batch of a
stream whose reader does nothing else.

The soak is described in `soak`'s docstring; `replay_server.bench_cpu` measures what an
insert's MB costs in CPU beside raw gRPC's (the no-fsync insert's limit on a 2-core machine).
"""

import argparse
import contextlib
import datetime
import itertools
import json
import math
import multiprocessing as mp
import os
import platform
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import google.protobuf
import grpc
import numpy as np
from tqdm import tqdm

from replay_server.admission import ADMISSIONS
from replay_server.buffer import ReplayBuffer
from replay_server.config import TableConfig
from replay_server.client import ReplayClient
from replay_server.embedding import EpisodeEmbedder
from replay_server.index import Entry, Index
from replay_server.proto import replay_pb2, replay_pb2_grpc
from replay_server.syncer import FileSyncer

T = 100
OBS_SHAPES = {"pixel": (64, 64, 3), "symbolic": (7, 7, 3)}
CAPACITY = {"pixel": 50_000, "symbolic": 200_000}
BATCH, LENGTH = 16, 64
MESSAGE_LIMIT = 16 << 20
RAW_MESSAGE = 1 << 20
TARGET = 0.70  # headline pixel insert and sample, of raw gRPC
DURABLE_TARGET = 0.85  # headline durable insert, of the disk's fdatasync'd write rate
ROUNDS = 3  # of (baseline, figure) per headline ratio
HEADLINE_WRITERS, HEADLINE_PER_CALL = 2, 8
MB = 1e6
EVICTION_CAPACITY = 20_000
WRITERS_UNDER_LOAD = 2
_CTX = mp.get_context("spawn")  # grpc does not survive fork


def make_episode(kind: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {"obs": rng.integers(0, 256, (T, *OBS_SHAPES[kind]), np.uint8),
            "action": rng.standard_normal((T, 7), np.float32),
            "reward": rng.standard_normal(T, np.float32),
            **{k: rng.random(T) < 0.01 for k in ("is_first", "is_last", "is_terminal")}}


def nbytes(arrays: dict[str, np.ndarray]) -> int:
    return sum(a.nbytes for a in arrays.values())


# ----- the replay server

@contextlib.contextmanager
def replay_server(kind: str, fsync: bool):
    """Yields the address of a fresh server process; SIGTERM and rm -r afterwards."""
    flags = ["--admission", "fifo", "--sampling", "uniform"] + ([] if fsync else ["--no-fsync"])
    with server_process(CAPACITY[kind], *flags) as server:
        yield server.address


@dataclass
class ServerProcess:
    proc: subprocess.Popen
    address: str
    data_dir: Path

    def stop(self) -> int:
        """SIGTERM; the exit status."""
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=60)


@contextlib.contextmanager
def server_process(capacity: int, *flags: str):
    """A fresh server on a temp data dir (stopped, if still running, and removed after)."""
    data_dir = Path(tempfile.mkdtemp(prefix="replay-bench-"))
    cmd = [sys.executable, "-m", "replay_server", "--port", "0", "--data-dir", str(data_dir),
           "--capacity-steps", str(capacity), "--log-level", "WARNING", *flags]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        if "listening on" not in line:
            raise RuntimeError(f"server did not start: {line!r}")
        server = ServerProcess(proc, line.split()[-1], data_dir)
        with ReplayClient(server.address) as client:
            client.wait_ready()
        yield server
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
        shutil.rmtree(data_dir, ignore_errors=True)


def _writer(address, kind, per_call, duration, seed, barrier, results):
    """One actor process: pre-generates episodes, then inserts for `duration` seconds."""
    rng = np.random.default_rng(seed)
    pool = [make_episode(kind, rng) for _ in range(max(16, 2 * per_call))]  # 20 MB: cache-cold
    calls = [pool[i:i + per_call] for i in range(0, len(pool), per_call)]
    with ReplayClient(address, max_message_bytes=MESSAGE_LIMIT) as client:
        client.insert(calls[0])  # connect before the clock starts
        barrier.wait()
        latencies, start = [], time.monotonic()
        while (now := time.monotonic()) < start + duration:
            client.insert(calls[len(latencies) % len(calls)], metadata={"actor": str(seed)})
            latencies.append(time.monotonic() - now)
        results.put((start, time.monotonic(), latencies, len(latencies) * per_call,
                     nbytes(pool[0])))


def run_writers(address: str, kind: str, writers: int, per_call: int, duration: float,
                during: Callable[[], None] | None = None) -> dict:
    """`writers` processes inserting for `duration` s; `during` runs here once they start."""
    barrier, results = _CTX.Barrier(writers + 1), _CTX.Queue()
    procs = [_CTX.Process(target=_writer, args=(address, kind, per_call, duration, seed,
                                                barrier, results)) for seed in range(writers)]
    for p in procs:
        p.start()
    barrier.wait(timeout=120)
    if during is not None:
        during()
    out = [results.get(timeout=duration + 120) for _ in procs]
    for p in procs:
        p.join()
    elapsed = max(o[1] for o in out) - min(o[0] for o in out)
    episodes = sum(o[3] for o in out)
    latencies = np.concatenate([o[2] for o in out]) * 1e3
    return {"episodes_per_s": episodes / elapsed, "MBps": episodes * out[0][4] / elapsed / MB,
            "calls": len(latencies), "p50_ms": float(np.percentile(latencies, 50)),
            "p99_ms": float(np.percentile(latencies, 99))}


def fill(address: str, kind: str) -> None:
    """Inserts one buffer's worth of episodes, so timed inserts all evict."""
    episodes = [make_episode(kind, np.random.default_rng(99)) for _ in range(8)]
    with ReplayClient(address) as client:
        while client.info()["num_steps"] < CAPACITY[kind]:
            client.insert(episodes)


@contextlib.contextmanager
def full_server(kind: str, fsync: bool, bar: tqdm):
    """`replay_server`'s address once `fill`ed, the bar saying so meanwhile."""
    with replay_server(kind, fsync) as address:
        bar.set_postfix_str(f"fill {kind}")
        fill(address, kind)
        yield address


def measure_sample(address: str, duration: float, window=None) -> dict:
    """`window` (bench_cpu.Window): started and stopped around the timed batches."""
    os.sync()  # else the kernel's write-back of the no-fsync inserts competes for the 2 cores
    with ReplayClient(address, max_message_bytes=MESSAGE_LIMIT) as client:
        stored = client.info()["num_episodes"]
        with client.sample(BATCH, LENGTH, prefetch=4) as batches:
            batch_bytes = nbytes(next(batches))  # stream open and warm
            if window is not None:
                window.start()
            count, start = 0, time.monotonic()
            while time.monotonic() < start + duration:
                next(batches)
                count += 1
            elapsed = time.monotonic() - start
            if window is not None:
                window.stop()
    return {"batches_per_s": count / elapsed, "MBps": count * batch_bytes / elapsed / MB,
            "batch_MB": batch_bytes / MB, "episodes_stored": stored}


# ----- plain grpcio: the raw limit

def _raw_server(port_queue, stop):
    payload = os.urandom(RAW_MESSAGE)

    def upload(requests, context):
        return str(sum(len(r) for r in requests)).encode()

    def download(request, context):
        return _until(time.monotonic() + float(request), payload)

    handlers = {"Upload": grpc.stream_unary_rpc_method_handler(upload),  # None: bytes as is
                "Download": grpc.unary_stream_rpc_method_handler(download)}
    server = grpc.server(ThreadPoolExecutor(4), options=_limits())
    server.add_generic_rpc_handlers([grpc.method_handlers_generic_handler("raw.Raw", handlers)])
    port_queue.put(server.add_insecure_port("127.0.0.1:0"))
    server.start()
    stop.wait()
    server.stop(0)


def _limits():
    return [("grpc.max_receive_message_length", MESSAGE_LIMIT),
            ("grpc.max_send_message_length", MESSAGE_LIMIT)]


def _until(end: float, payload: bytes):
    while time.monotonic() < end:
        yield payload


@contextlib.contextmanager
def raw_grpc():
    """A fresh plain-grpcio server process; yields its Upload (stream-unary) and Download
    (unary-stream) calls on a connected channel."""
    ports, stop = _CTX.Queue(), _CTX.Event()
    proc = _CTX.Process(target=_raw_server, args=(ports, stop))
    proc.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{ports.get(timeout=60)}", _limits()) as channel:
            upload = channel.stream_unary("/raw.Raw/Upload")
            upload(iter([os.urandom(RAW_MESSAGE)]))  # connect
            yield upload, channel.unary_stream("/raw.Raw/Download")
    finally:
        stop.set()
        proc.join()


def raw_stream_up(upload, download, duration: float) -> float:
    payload, start = os.urandom(RAW_MESSAGE), time.monotonic()
    return int(upload(_until(start + duration, payload))) / (time.monotonic() - start) / MB


def raw_calls_up(upload, download, duration: float) -> float:
    """One message per call, for half the duration."""
    payload, start, calls = os.urandom(RAW_MESSAGE), time.monotonic(), 0
    while time.monotonic() < start + duration / 2:
        upload(iter([payload]))
        calls += 1
    return calls * RAW_MESSAGE / (time.monotonic() - start) / MB


def raw_stream_down(upload, download, duration: float) -> float:
    start = time.monotonic()
    received = sum(len(m) for m in download(str(duration).encode()))
    return received / (time.monotonic() - start) / MB


RAW = {"client_to_server_MBps": raw_stream_up,
       "client_to_server_one_message_per_call_MBps": raw_calls_up,
       "server_to_client_MBps": raw_stream_down}


def measure_raw(duration: float) -> dict:
    """MB/s of 1 MiB messages on one stream each way, and with one message per upload call."""
    with raw_grpc() as calls:
        return {key: measure(*calls, duration) for key, measure in RAW.items()}


def raw_MBps(key: str, duration: float) -> float:
    """One of `measure_raw`'s figures alone, on a fresh raw server."""
    with raw_grpc() as calls:
        return RAW[key](*calls, duration)


# ----- the disk: the other limit of a durable insert

def measure_disk(duration: float, fsync: bool, overlapped: bool = False) -> float:
    """MB/s of writing 1.2 MB pixel-episode files as the server does (writev, optional
    fdatasync, rename), keeping CAPACITY of them, in a temp dir like the server's.
    `overlapped` (with fsync): as a durable stream does since issue 18, each file handed to
    a FileSyncer's threads while the next is written, renamed once its call's 8 are synced."""
    payload = os.urandom(nbytes(make_episode("pixel", np.random.default_rng(0))))
    data_dir = Path(tempfile.mkdtemp(prefix="replay-bench-disk-"))
    keep = CAPACITY["pixel"] // T
    syncer = FileSyncer() if overlapped else None
    try:
        written, start = 0, time.monotonic()
        while time.monotonic() < start + duration:
            call = []
            for _ in range(HEADLINE_PER_CALL if overlapped else 1):
                path = data_dir / f"{written + len(call)}.tmp"
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                os.writev(fd, [payload])
                if syncer is not None:
                    call.append((path, syncer.sync_and_close(fd, discarded=lambda: False)))
                    continue
                if fsync:
                    os.fdatasync(fd)
                os.close(fd)
                call.append((path, None))
            for path, synced in call:
                if synced is not None:
                    synced.result()
                os.rename(path, data_dir / f"{written}.ep")
                if written >= keep:
                    (data_dir / f"{written - keep}.ep").unlink()
                written += 1
        return written * len(payload) / (time.monotonic() - start) / MB
    finally:
        if syncer is not None:
            syncer.close()
        shutil.rmtree(data_dir, ignore_errors=True)


def disk_limit(duration: float) -> float:
    """The durable insert's limit: the better of writing the files one by one and overlapped."""
    return max(measure_disk(duration, fsync=True), measure_disk(duration, True, overlapped=True))


# ----- admission, in process

def measure_admission(kind: str, episodes: int, stored: int = 2000) -> dict:
    """Microseconds per offered episode against a full buffer of `stored` episodes."""
    rng = np.random.default_rng(0)
    embedder = EpisodeEmbedder(OBS_SHAPES[kind], seed=0)
    obs = [make_episode(kind, rng)["obs"] for _ in range(episodes)]
    result = {}
    for name in ("reservoir", "coverage"):
        rule, index = ADMISSIONS[name](stored * T, seed=0), Index()
        for i in range(stored):
            vector = rng.standard_normal(embedder.dim).astype(np.float32)
            rule.offer(Entry(i, T, {}, 0.0, 0.0, embedding=vector / np.linalg.norm(vector)),
                       index)
        embed_s = 0.0
        start = time.perf_counter()
        for i, o in enumerate(obs):
            embedding = None
            if name == "coverage":
                t0 = time.perf_counter()
                embedding = embedder(o)
                embed_s += time.perf_counter() - t0
            rule.offer(Entry(stored + i, T, {}, 0.0, 0.0, embedding=embedding), index)
        total_us = (time.perf_counter() - start) / episodes * 1e6
        result[name] = {"total_us": total_us, "embed_us": embed_s / episodes * 1e6,
                        "offer_us": total_us - embed_s / episodes * 1e6}
    return result


def measure_eviction(capacity: int = EVICTION_CAPACITY) -> dict:
    """Seconds to offer one capacity-step episode to a rule whose buffer is full of one-step
    episodes (so it evicts all or most of them); coverage with 8-float embeddings."""
    rng = np.random.default_rng(0)
    result = {}
    for name in ("fifo", "reservoir", "random-evict", "coverage"):
        vectors = rng.standard_normal((capacity + 1, 8)).astype(np.float32)
        embeddings = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
        if name != "coverage":
            embeddings = [None] * (capacity + 1)
        rule, index = ADMISSIONS[name](capacity, seed=0), Index()
        start = time.perf_counter()
        for i in range(capacity):
            rule.offer(Entry(i, 1, {}, 0.0, 0.0, embedding=embeddings[i]), index)
        filled = time.perf_counter()
        evicted = rule.offer(Entry(capacity, capacity, {}, 0.0, 0.0,
                                   embedding=embeddings[capacity]), index)
        result[name] = {"seconds": time.perf_counter() - filled, "evicted": len(evicted),
                        "fill_seconds": filled - start}
    for row in result.values():
        row["vs_fifo"] = row["seconds"] / result["fifo"]["seconds"]
    return result


def stream_latencies_ms(address: str, duration: float) -> np.ndarray:
    with ReplayClient(address, max_message_bytes=MESSAGE_LIMIT) as client:
        with client.sample(BATCH, LENGTH, prefetch=1) as batches:
            next(batches)
            latencies, end = [], time.monotonic() + duration
            while (start := time.monotonic()) < end:
                next(batches)
                latencies.append(time.monotonic() - start)
    return np.array(latencies) * 1e3


def percentiles(latencies_ms) -> dict:
    """count, p50_ms and p99_ms (None when there is none)."""
    if not len(latencies_ms):
        return {"count": 0, "p50_ms": None, "p99_ms": None}
    return {"count": len(latencies_ms), "p50_ms": float(np.percentile(latencies_ms, 50)),
            "p99_ms": float(np.percentile(latencies_ms, 99))}


def measure_sample_under_inserts(duration: float) -> dict:
    """Pixel sample latency on a full durable server, alone and while WRITERS_UNDER_LOAD
    processes insert 32 pixel episodes (39 MB) per call: large commits."""
    writers, per_call = WRITERS_UNDER_LOAD, 32
    flags = ("--admission", "fifo", "--sampling", "uniform")
    with server_process(CAPACITY["pixel"], *flags) as server:
        fill(server.address, "pixel")
        idle = stream_latencies_ms(server.address, duration)
        with ThreadPoolExecutor(1) as pool, ReplayClient(server.address) as client:
            received = client.info()["episodes_received"]
            inserts = pool.submit(run_writers, server.address, "pixel", writers, per_call,
                                  duration + 2)
            while client.info()["episodes_received"] == received:  # the writers' start-up
                time.sleep(0.05)
            busy = stream_latencies_ms(server.address, duration)
            insert = inserts.result()
    result = {"idle": percentiles(idle), "inserting": percentiles(busy),
              "writers": writers, "episodes_per_call": per_call, "insert_p50_ms": insert["p50_ms"]}
    for key in ("p50_ms", "p99_ms"):
        result[f"ratio_{key[:3]}"] = result["inserting"][key] / result["idle"][key]
    return result


# ----- the headline ratios: each figure right after a fresh measurement of its limit

def headline_ratios(duration: float, bar: tqdm) -> list[dict]:
    """The pixel figures the server is judged by, each against its limit (`headline`): inserts
    of HEADLINE_WRITERS x HEADLINE_PER_CALL episodes per call, without fsync against raw
    gRPC client->server and with fsync against the disk's fdatasync'd writes, and one
    prefetching client's sampling against raw gRPC server->client; on full servers."""
    calls = f"x{HEADLINE_WRITERS} b{HEADLINE_PER_CALL}"

    def insert_MBps(address: str) -> float:
        return run_writers(address, "pixel", HEADLINE_WRITERS, HEADLINE_PER_CALL, duration)["MBps"]

    with full_server("pixel", False, bar) as address:
        rows = [headline(f"insert pixel no-fsync {calls}", "raw gRPC client->server", TARGET,
                         lambda: raw_MBps("client_to_server_MBps", duration),
                         lambda: insert_MBps(address), bar),
                headline(f"sample pixel {BATCH}x{LENGTH}", "raw gRPC server->client", TARGET,
                         lambda: raw_MBps("server_to_client_MBps", duration),
                         lambda: measure_sample(address, duration)["MBps"], bar)]
    with full_server("pixel", True, bar) as address:
        rows.append(headline(f"insert pixel fsync {calls}", "disk writev + fdatasync",
                             DURABLE_TARGET, lambda: disk_limit(duration),
                             lambda: insert_MBps(address), bar))
    return rows


def headline(case: str, against: str, target: float, baseline: Callable[[], float],
             figure: Callable[[], float], bar: tqdm) -> dict:
    """One row of the report's ratios: `interleave` of two MB/s measurements, each one a step
    of the bar, and the verdict on the median ratio."""
    result = interleave(bar_step(bar, f"{case}: {against}", baseline), bar_step(bar, case, figure))
    return {"case": case, "against": against, "target": target, **result,
            "verdict": "PASS" if result["ratio"] >= target else "MISS"}


def bar_step(bar: tqdm, label: str, measure: Callable[[], float]) -> Callable[[], float]:
    """`measure`, with `label` on the bar while it runs and one step more after it; first
    os.sync(), so that the write-back of earlier --no-fsync inserts does not compete."""
    def step() -> float:
        bar.set_postfix_str(label)
        os.sync()
        value = measure()
        bar.update()
        return value
    return step


def interleave(baseline: Callable[[], float], figure: Callable[[], float],
               rounds: int = ROUNDS) -> dict:
    """`rounds` rounds of (the baseline, then at once the figure): each round's values and its
    ratio figure / baseline, and the median of those ratios."""
    values = [(baseline(), figure()) for _ in range(rounds)]
    per_round = [{"baseline_MBps": b, "MBps": f, "ratio": f / b} for b, f in values]
    return {"rounds": per_round, "ratio": statistics.median(r["ratio"] for r in per_round)}


# ----- soak: many writers and samplers on one durable server for minutes

SOAK_WRITERS, SOAK_SAMPLERS = 32, 4
SOAK_CAPACITY = 5000 * T  # symbolic episodes: full within the first minute
SOAK_SAMPLES_PER_INSERT = 0.5
SOAK_BATCH = (16, 32)
SOAK_WAIT_S = 0.5
RSS_TARGET = 0.05


@dataclass
class SoakLog:
    """What the worker threads record (appends from many threads are atomic under the GIL)."""
    stop: threading.Event = field(default_factory=threading.Event)
    sent: set = field(default_factory=set)
    acked: dict = field(default_factory=dict)  # uid -> (sent, acknowledged), monotonic s
    insert_ms: list = field(default_factory=list)
    sample_ms: list = field(default_factory=list)
    waiting_ms: list = field(default_factory=list)
    limiter_timeouts: list = field(default_factory=list)
    errors: list = field(default_factory=list)
    streams: list = field(default_factory=list)  # the samplers' calls, cancelled at the end

    def error(self, where: str, e: Exception) -> None:
        if not (self.stop.is_set() and isinstance(e, grpc.RpcError)
                and e.code() == grpc.StatusCode.CANCELLED):
            detail = f"{e.code().name}: {e.details()}" if isinstance(e, grpc.RpcError) else repr(e)
            self.errors.append(f"{where}: {detail}")


def _soak_writer(address: str, number: int, log: SoakLog) -> None:
    rng = np.random.default_rng(number)
    pool = [make_episode("symbolic", rng) for _ in range(4)]
    with ReplayClient(address, retries=0) as client:
        for n in itertools.count():
            if log.stop.is_set():
                return
            uid = f"w{number:02d}-{n:07d}"
            log.sent.add(uid)
            sent = time.monotonic()
            try:
                client.insert([pool[n % len(pool)]], metadata={"uid": uid}, timeout=60)
            except Exception as e:
                log.error(f"insert {uid}", e)
                continue
            log.acked[uid] = (sent, time.monotonic())
            log.insert_ms.append((log.acked[uid][1] - sent) * 1e3)


def _soak_sampler(stub, log: SoakLog) -> None:
    """Streams batches until cancelled, waiting on the rate limiter as long as it takes."""
    batch, length = SOAK_BATCH
    stream = stub.SampleSequences(replay_pb2.SampleSequencesRequest(
        batch_size=batch, sequence_length=length))
    log.streams.append(stream)
    try:
        start = time.monotonic()
        for _ in stream:
            log.sample_ms.append((time.monotonic() - start) * 1e3)
            start = time.monotonic()
    except Exception as e:
        log.error("sampler", e)


def _waiting_sampler(stub, log: SoakLog) -> None:
    """One batch per call, each waiting at most SOAK_WAIT_S for the rate limiter."""
    batch, length = SOAK_BATCH
    request = replay_pb2.SampleSequencesRequest(batch_size=batch, sequence_length=length,
                                                num_batches=1, timeout_seconds=SOAK_WAIT_S)
    while not log.stop.is_set():
        start = time.monotonic()
        try:
            list(stub.SampleSequences(request, timeout=60))
            log.waiting_ms.append((time.monotonic() - start) * 1e3)
        except grpc.RpcError as e:
            if e.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                log.limiter_timeouts.append(time.monotonic() - start)
            else:
                log.error("waiting sampler", e)


def _usage(pid: int, elapsed: float, log: SoakLog) -> dict:
    status = Path(f"/proc/{pid}/status").read_text().splitlines()
    rss_kb = int(next(line for line in status if line.startswith("VmRSS:")).split()[1])
    return {"minute": elapsed / 60, "rss_MB": rss_kb / 1024,
            "fds": len(os.listdir(f"/proc/{pid}/fd")), "acknowledged": len(log.acked),
            "batches": len(log.sample_ms), "errors": len(log.errors)}


def soak(minutes: float) -> dict:
    """SOAK_WRITERS threads each insert one symbolic T-step episode per call, tagged with
    metadata uid, no retries; SOAK_SAMPLERS threads stream 16x32 batches with no timeout;
    one more sampler asks for one batch per call, waiting at most SOAK_WAIT_S (its
    DEADLINE_EXCEEDEDs are counted as limiter timeouts, not errors). The server: durable
    (fsync), FIFO, uniform, --samples-per-insert SOAK_SAMPLES_PER_INSERT, which the samplers
    together outrun, so they wait on the rate limiter; capacity SOAK_CAPACITY steps, full
    within the first minute, after which FIFO evicts and the index keeps its size, so RSS
    growth after the first minute is a leak (target < RSS_TARGET).

    Threads, not processes: the server is the bottleneck (2 cores here; 32 threads gave 308-330
    episodes/s, 4 processes x 8 threads 322-352, within noise), and processes would cost
    ~100 MB each. At the end the server gets SIGTERM (it must exit 0) and its data dir is opened
    in-process; every acknowledged episode FIFO must keep is checked by uid (`verify_soak`)."""
    seconds = minutes * 60
    log = SoakLog()
    flags = ("--admission", "fifo", "--sampling", "uniform",
             "--samples-per-insert", str(SOAK_SAMPLES_PER_INSERT))
    with server_process(SOAK_CAPACITY, *flags) as server:
        channel = grpc.insecure_channel(server.address, _limits())
        stub = replay_pb2_grpc.ReplayServiceStub(channel)
        threads = ([threading.Thread(target=_soak_writer, args=(server.address, n, log))
                    for n in range(SOAK_WRITERS)]
                   + [threading.Thread(target=_soak_sampler, args=(stub, log))
                      for _ in range(SOAK_SAMPLERS)]
                   + [threading.Thread(target=_waiting_sampler, args=(stub, log))])
        usage = [_usage(server.proc.pid, 0.0, log)]
        start = time.monotonic()
        for thread in threads:
            thread.start()
        _soak_progress(server.proc.pid, start, seconds, log, usage)
        log.stop.set()
        for stream in log.streams:
            stream.cancel()
        for thread in threads:
            thread.join(timeout=120)
        info = stub.GetInfo(replay_pb2.GetInfoRequest(), timeout=30)
        channel.close()
        exit_code = server.stop()
        verify = verify_soak(log, server.data_dir)
    after_first = [u for u in usage if u["minute"] >= 1]
    measured = len(after_first) >= 2
    return {
        "minutes": minutes, "errors": len(log.errors), "exit_code": exit_code,
        "error_examples": sorted(set(log.errors))[:20], "acknowledged": len(log.acked),
        "insert": percentiles(log.insert_ms), "sample": percentiles(log.sample_ms),
        "waiting_sampler": {**percentiles(log.waiting_ms),
                            "limiter_timeouts": len(log.limiter_timeouts)},
        "samples_per_insert_achieved": info.steps_sampled / max(1, info.steps_received),
        "usage": usage, "verify": verify,
        "rss_growth_after_first_minute":
            after_first[-1]["rss_MB"] / after_first[0]["rss_MB"] - 1 if measured else None,
        "fds_growth_after_first_minute":
            after_first[-1]["fds"] - after_first[0]["fds"] if measured else None,
        "settings": {"writers": SOAK_WRITERS, "samplers": SOAK_SAMPLERS, "waiting_samplers": 1,
                     "T": T, "kind": "symbolic", "capacity_steps": SOAK_CAPACITY,
                     "samples_per_insert": SOAK_SAMPLES_PER_INSERT, "batch": SOAK_BATCH,
                     "waiting_timeout_s": SOAK_WAIT_S, "admission": "fifo", "fsync": True},
        "machine": machine()}


def _soak_progress(pid: int, start: float, seconds: float, log: SoakLog, usage: list) -> None:
    """A progress bar with rates; a usage row each minute and at the end."""
    with tqdm(total=round(seconds), unit="s", desc="soak", file=sys.stderr) as bar:
        last = (0, 0)
        while (elapsed := time.monotonic() - start) < seconds:
            time.sleep(min(1.0, seconds - elapsed))
            elapsed = time.monotonic() - start
            now = _usage(pid, elapsed, log)
            if elapsed // 60 >= len(usage) or elapsed >= seconds:
                usage.append(now)
            bar.set_postfix_str(f"{now['acknowledged'] - last[0]} ins/s, "
                                f"{now['batches'] - last[1]} batches/s, {now['errors']} errors, "
                                f"{now['rss_MB']:.0f} MB RSS, {now['fds']} fds")
            bar.update(round(elapsed) - bar.n)
            last = (now["acknowledged"], now["batches"])


def verify_soak(log: SoakLog, data_dir: Path) -> dict:
    """Checks the stored uids against what FIFO must keep: every acknowledged episode while the
    buffer is not full; once it is, every one sent after some stored episode had been
    acknowledged (so committed after it; FIFO evicts in commit order)."""
    buffer = ReplayBuffer(TableConfig(capacity_steps=SOAK_CAPACITY, admission="fifo"), data_dir)
    try:
        stored = {e.metadata.get("uid") for e in buffer.index.entries.values()}
        full = buffer.index.num_steps > SOAK_CAPACITY - T
    finally:
        buffer.close()
    kept_acks = [log.acked[uid][1] for uid in stored if uid in log.acked]
    oldest_kept_ack = min(kept_acks, default=math.inf)
    must_keep = [uid for uid, (sent, _) in log.acked.items() if not full or sent > oldest_kept_ack]
    lost = sorted(uid for uid in must_keep if uid not in stored)
    return {"stored": len(stored), "buffer_full": full, "must_keep": len(must_keep),
            "evicted_by_fifo": sum(uid not in stored for uid in log.acked), "lost": len(lost),
            "lost_examples": lost[:10], "phantom": len(stored - log.sent)}


def render_soak(report: dict) -> str:
    verify, growth = report["verify"], report["rss_growth_after_first_minute"]

    def ms(latency: dict) -> str:
        return "n/a" if latency["count"] == 0 else \
            f"{latency['p50_ms']:.1f} / {latency['p99_ms']:.1f}"

    waiting = report["waiting_sampler"]
    checks = [
        ["errors", report["errors"], report["errors"] == 0],
        ["SIGTERM exit code", report["exit_code"], report["exit_code"] == 0],
        ["acknowledged episodes", report["acknowledged"], None],
        ["stored at the end", verify["stored"], None],
        ["evicted by FIFO (full buffer)", verify["evicted_by_fifo"], None],
        ["acknowledged that FIFO must keep", verify["must_keep"], None],
        ["... of them lost", verify["lost"], verify["lost"] == 0],
        ["stored but never sent", verify["phantom"], verify["phantom"] == 0],
        ["insert p50 / p99 ms", ms(report["insert"]), None],
        ["sample p50 / p99 ms (streams)", ms(report["sample"]), None],
        ["waiting sampler: batches, limiter timeouts",
         f"{waiting['count']}, {waiting['limiter_timeouts']}", None],
        ["samples per insert achieved", f"{report['samples_per_insert_achieved']:.2f}", None],
        [f"RSS growth after minute 1 (< {RSS_TARGET:.0%})",
         "n/a (< 2 minutes)" if growth is None else f"{growth:+.1%}",
         None if growth is None else growth < RSS_TARGET],
        ["open fds growth after minute 1", "n/a (< 2 minutes)" if growth is None
         else report["fds_growth_after_first_minute"], None]]
    verdict = {True: "PASS", False: "FAIL", None: ""}
    lines = [table(f"soak, {report['minutes']:g} min: {SOAK_WRITERS} writers, {SOAK_SAMPLERS} "
                   "samplers + 1 waiting, durable FIFO server", ["check", "value", ""],
                   [[name, value, verdict[ok]] for name, value, ok in checks]),
             table("server each minute", ["minute", "RSS MB", "open fds", "acknowledged",
                                          "batches", "errors"],
                   [[f"{u['minute']:.1f}", u["rss_MB"], u["fds"], u["acknowledged"],
                     u["batches"], u["errors"]] for u in report["usage"]])]
    if report["error_examples"]:
        lines.append("\nerrors (distinct, first 20):\n  " + "\n  ".join(report["error_examples"]))
    return "\n".join(lines)


# ----- the run and the report

def run(quick: bool) -> dict:
    load_at_start = os.getloadavg()
    duration = 1.0 if quick else 6.0
    per_calls = {"pixel": (1, 8, 32), "symbolic": (1,)}
    # raw, each kind's servers, admission x2, sample under inserts, eviction, disk, then
    # ROUNDS x (baseline, figure) for each of the 3 headline ratios
    steps = (1 + 2 * sum(2 * len(p) + 1 for p in per_calls.values()) + 2 + 1 + 1 + 1
             + 3 * ROUNDS * 2)
    report = {"insert": [], "sample": []}
    with tqdm(total=steps, desc="bench", file=sys.stderr) as bar:
        bar.set_postfix_str("raw grpc")
        report["raw"] = measure_raw(duration)
        bar.update()
        for kind, fsync in [(k, f) for k in per_calls for f in (True, False)]:
            with full_server(kind, fsync, bar) as address:
                for per_call, writers in [(p, w) for p in per_calls[kind] for w in (1, 2)]:
                    bar.set_postfix_str(f"insert {kind} x{writers} b{per_call}")
                    report["insert"].append({
                        "kind": kind, "fsync": fsync, "writers": writers,
                        "episodes_per_call": per_call,
                        **run_writers(address, kind, writers, per_call, duration)})
                    bar.update()
                if not fsync:  # the buffer is full by now; fsync plays no part in sampling
                    bar.set_postfix_str(f"sample {kind}")
                    report["sample"].append({"kind": kind, **measure_sample(address, duration)})
                bar.update()
        for kind in ("pixel", "symbolic"):
            bar.set_postfix_str(f"admission {kind}")
            report.setdefault("admission", {})[kind] = measure_admission(
                kind, episodes=10 if quick else (60 if kind == "pixel" else 500))
            bar.update()
        bar.set_postfix_str("sample under inserts")
        report["sample_under_inserts"] = measure_sample_under_inserts(duration)
        bar.update()
        bar.set_postfix_str("eviction")
        report["eviction"] = measure_eviction()
        bar.update()
        bar.set_postfix_str("raw disk")
        report["disk"] = {"write_MBps": measure_disk(duration, fsync=False),
                          "write_fdatasync_MBps": measure_disk(duration, fsync=True),
                          "write_fdatasync_overlapped_MBps": measure_disk(duration, True, True)}
        bar.update()
        report["ratios"] = headline_ratios(duration, bar)
    report["settings"] = {"duration_s": duration, "T": T, "obs_shapes": OBS_SHAPES,
                          "capacity_steps": CAPACITY, "admission": "fifo", "sampling": "uniform",
                          "sample_batch": [BATCH, LENGTH], "raw_message_bytes": RAW_MESSAGE,
                          "message_limit_bytes": MESSAGE_LIMIT, "rounds": ROUNDS,
                          "headline_writers": HEADLINE_WRITERS,
                          "headline_episodes_per_call": HEADLINE_PER_CALL, "quick": quick}
    report["machine"] = {**machine(), "load_average_at_start": load_at_start}
    return report


def machine() -> dict:
    return {"cpu_count": os.cpu_count(), "cpus_usable": len(os.sched_getaffinity(0)),
            "platform": platform.platform(), "python": platform.python_version(),
            "grpcio": grpc.__version__, "protobuf": google.protobuf.__version__,
            "numpy": np.__version__, "load_average": os.getloadavg(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat()}


def table(title: str, header: list[str], rows: list[list]) -> str:
    cells = [header] + [[f"{c:.1f}" if isinstance(c, float) else str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells]
    return "\n".join([f"\n{title}", lines[0], "-" * len(lines[0]), *lines[1:]])


def render(report: dict) -> str:
    raw, adm, under = report["raw"], report["admission"], report["sample_under_inserts"]
    return "\n".join([
        table("raw grpcio, 1 MiB bytes messages (one run, at the start; the ratios below "
              "measure their own)", ["direction", "MB/s"],
              [[label, raw[key]] for label, key in (
                  ("client->server stream", "client_to_server_MBps"),
                  ("server->client stream", "server_to_client_MBps"),
                  ("client->server 1 msg/call", "client_to_server_one_message_per_call_MBps"))]),
        table("insert (one insert() call = episodes_per_call episodes)",
              ["kind", "fsync", "writers", "ep/call", "episodes/s", "MB/s", "p50 ms", "p99 ms"],
              [[r["kind"], "on" if r["fsync"] else "off", r["writers"], r["episodes_per_call"],
                r["episodes_per_s"], r["MBps"], r["p50_ms"], r["p99_ms"]]
               for r in report["insert"]]),
        table("raw disk, 1.2 MB files as the server writes them (one run; the durable "
              "insert's ratio below measures its own)", ["mode", "MB/s"],
              [["writev", report["disk"]["write_MBps"]],
               ["writev + fdatasync", report["disk"]["write_fdatasync_MBps"]],
               ["writev + fdatasync overlapped (8 per call, 2 sync threads)",
                report["disk"]["write_fdatasync_overlapped_MBps"]]]),
        table(f"sample {BATCH}x{LENGTH}, prefetch 4", ["kind", "batches/s", "MB/s", "MB/batch"],
              [[r["kind"], r["batches_per_s"], r["MBps"], r["batch_MB"]]
               for r in report["sample"]]),
        table("admission, us per episode (2000 stored)", ["rule", "kind", "embed", "offer", "total"],
              [[rule, kind, adm[kind][rule]["embed_us"], adm[kind][rule]["offer_us"],
                adm[kind][rule]["total_us"]] for rule in ("reservoir", "coverage")
               for kind in adm]),
        table(f"sample {BATCH}x{LENGTH} pixel latency, durable server at capacity: alone, then "
              f"while {report['sample_under_inserts']['writers']} writers insert "
              f"{report['sample_under_inserts']['episodes_per_call']} episodes per call",
              ["", "batches", "p50 ms", "p99 ms"],
              [[label, under[label]["count"], under[label]["p50_ms"], under[label]["p99_ms"]]
               for label in ("idle", "inserting")]
              + [["ratio", "", f"{under['ratio_p50']:.2f}", f"{under['ratio_p99']:.2f}"]]),
        table(f"eviction: one {EVICTION_CAPACITY}-step episode offered to a buffer full of "
              f"{EVICTION_CAPACITY} one-step episodes", ["rule", "evicted", "seconds", "x fifo",
                                                          "fill s"],
              [[rule, r["evicted"], f"{r['seconds']:.4f}", f"{r['vs_fifo']:.1f}",
                r["fill_seconds"]] for rule, r in report["eviction"].items()]),
        table(f"headline ratios: {ROUNDS} rounds of the limit, then at once the figure; per "
              "round figure / limit MB/s = ratio, and the median ratio",
              ["case", "against", *(f"round {i + 1}" for i in range(ROUNDS)), "median",
               "target", ""],
              [[r["case"], r["against"], *(f"{x['MBps']:.0f} / {x['baseline_MBps']:.0f} = "
                                           f"{x['ratio']:.2f}" for x in r["rounds"]),
                f"{r['ratio']:.2f}", f">= {r['target']:.2f}", r["verdict"]]
               for r in report["ratios"]]),
    ])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m replay_server.bench", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a few seconds per phase")
    parser.add_argument("--soak", type=float, metavar="MINUTES",
                        help="run the soak instead (see `soak` in this module) for MINUTES")
    parser.add_argument("--out", type=Path, help="default: docs/bench/replay_server.json, with "
                        "--soak docs/bench/replay_server_soak.json")
    args = parser.parse_args(argv)
    if args.soak:
        report = soak(args.soak)
        text = render_soak(report)
        args.out = args.out or Path("docs/bench/replay_server_soak.json")
    else:
        report = run(args.quick)
        text = render(report)
        args.out = args.out or Path("docs/bench/replay_server.json")
    publish(text, report, args.out)


def publish(text: str, report: dict, out: Path) -> None:
    """Prints the tables and writes the report's JSON."""
    print(text)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
