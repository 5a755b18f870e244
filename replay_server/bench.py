"""`python -m replay_server.bench [--quick] [--out docs/bench/replay_server.json]`.

Measures the real server (a subprocess on a free port, temp data dir) against
plain grpcio over loopback in the same run, since the machine is shared and
noisy: the headline figures are the pixel ratios insert/raw and sample/raw,
against the mean of raw runs at the start and at the end.

Settings: FIFO admission, uniform sampling, capacity 50k steps (500 episodes)
for pixels and 200k steps (2000 episodes) for symbolic observations; each
server is filled to capacity before timing, so every timed insert evicts.
MB = 1e6 bytes of array payload.
"""

import argparse
import contextlib
import datetime
import json
import multiprocessing as mp
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import google.protobuf
import grpc
import numpy as np
from tqdm import tqdm

from replay_server.admission import ADMISSIONS
from replay_server.client import ReplayClient
from replay_server.embedding import EpisodeEmbedder
from replay_server.index import Entry, Index

T = 100
OBS_SHAPES = {"pixel": (64, 64, 3), "symbolic": (7, 7, 3)}
CAPACITY = {"pixel": 50_000, "symbolic": 200_000}
BATCH, LENGTH = 16, 64
MESSAGE_LIMIT = 16 << 20
RAW_MESSAGE = 1 << 20
TARGET = 0.70
MB = 1e6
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
    data_dir = tempfile.mkdtemp(prefix="replay-bench-")
    cmd = [sys.executable, "-m", "replay_server", "--port", "0", "--data-dir", data_dir,
           "--capacity-steps", str(CAPACITY[kind]), "--admission", "fifo",
           "--sampling", "uniform", "--log-level", "WARNING"] + ([] if fsync else ["--no-fsync"])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        if "listening on" not in line:
            raise RuntimeError(f"server did not start: {line!r}")
        address = line.split()[-1]
        with ReplayClient(address) as client:
            client.wait_ready()
        yield address
    finally:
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


def run_writers(address: str, kind: str, writers: int, per_call: int, duration: float) -> dict:
    barrier, results = _CTX.Barrier(writers), _CTX.Queue()
    procs = [_CTX.Process(target=_writer, args=(address, kind, per_call, duration, seed,
                                                barrier, results)) for seed in range(writers)]
    for p in procs:
        p.start()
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


def measure_sample(address: str, duration: float) -> dict:
    os.sync()  # else the kernel's write-back of the no-fsync inserts competes for the 2 cores
    with ReplayClient(address, max_message_bytes=MESSAGE_LIMIT) as client:
        stored = client.info()["num_episodes"]
        with client.sample(BATCH, LENGTH, prefetch=4) as batches:
            batch_bytes = nbytes(next(batches))  # stream open and warm
            count, start = 0, time.monotonic()
            while time.monotonic() < start + duration:
                next(batches)
                count += 1
            elapsed = time.monotonic() - start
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


def measure_raw(duration: float) -> dict:
    """MB/s of 1 MiB messages on one stream each way, and with one message per upload call."""
    ports, stop = _CTX.Queue(), _CTX.Event()
    proc = _CTX.Process(target=_raw_server, args=(ports, stop))
    proc.start()
    try:
        channel = grpc.insecure_channel(f"127.0.0.1:{ports.get(timeout=60)}", _limits())
        upload = channel.stream_unary("/raw.Raw/Upload")
        download = channel.unary_stream("/raw.Raw/Download")
        payload = os.urandom(RAW_MESSAGE)
        upload(iter([payload]))  # connect
        start = time.monotonic()
        up = int(upload(_until(start + duration, payload))) / (time.monotonic() - start) / MB
        start, calls = time.monotonic(), 0
        while time.monotonic() < start + duration / 2:
            upload(iter([payload]))
            calls += 1
        per_call = calls * RAW_MESSAGE / (time.monotonic() - start) / MB
        start = time.monotonic()
        received = sum(len(m) for m in download(str(duration).encode()))
        down = received / (time.monotonic() - start) / MB
        channel.close()
    finally:
        stop.set()
        proc.join()
    return {"client_to_server_MBps": up, "server_to_client_MBps": down,
            "client_to_server_one_message_per_call_MBps": per_call}


# ----- the disk: the other limit of a durable insert

def measure_disk(duration: float, fsync: bool) -> float:
    """MB/s of writing 1.2 MB pixel-episode files as the server does (writev, optional
    fdatasync, rename), keeping CAPACITY of them, in a temp dir like the server's."""
    payload = os.urandom(nbytes(make_episode("pixel", np.random.default_rng(0))))
    data_dir = Path(tempfile.mkdtemp(prefix="replay-bench-disk-"))
    keep = CAPACITY["pixel"] // T
    try:
        written, start = 0, time.monotonic()
        while time.monotonic() < start + duration:
            path = data_dir / f"{written}.tmp"
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.writev(fd, [payload])
            if fsync:
                os.fdatasync(fd)
            os.close(fd)
            os.rename(path, data_dir / f"{written}.ep")
            if written >= keep:
                (data_dir / f"{written - keep}.ep").unlink()
            written += 1
        return written * len(payload) / (time.monotonic() - start) / MB
    finally:
        shutil.rmtree(data_dir, ignore_errors=True)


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


# ----- the run and the report

def run(quick: bool) -> dict:
    duration = 1.0 if quick else 6.0
    per_calls = {"pixel": (1, 8, 32), "symbolic": (1,)}
    steps = 2 * sum(2 * len(p) + 1 for p in per_calls.values()) + 2 + 2 + 1  # raw, adm., disk
    report = {"insert": [], "sample": [], "raw_runs": []}
    with tqdm(total=steps, desc="bench", file=sys.stderr) as bar:
        bar.set_postfix_str("raw grpc")
        report["raw_runs"].append(measure_raw(duration))
        bar.update()
        for kind, fsync in [(k, f) for k in per_calls for f in (True, False)]:
            with replay_server(kind, fsync) as address:
                bar.set_postfix_str(f"fill {kind}")
                fill(address, kind)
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
        bar.set_postfix_str("raw disk")
        report["disk"] = {"write_MBps": measure_disk(duration, fsync=False),
                          "write_fdatasync_MBps": measure_disk(duration, fsync=True)}
        bar.update()
        bar.set_postfix_str("raw grpc")
        report["raw_runs"].append(measure_raw(duration))
        bar.update()
    report["raw"] = {k: float(np.mean([r[k] for r in report["raw_runs"]]))
                     for k in report["raw_runs"][0]}
    report["ratios"] = ratios(report)
    report["settings"] = {"duration_s": duration, "T": T, "obs_shapes": OBS_SHAPES,
                          "capacity_steps": CAPACITY, "admission": "fifo", "sampling": "uniform",
                          "sample_batch": [BATCH, LENGTH], "raw_message_bytes": RAW_MESSAGE,
                          "message_limit_bytes": MESSAGE_LIMIT, "quick": quick}
    report["machine"] = {"cpu_count": os.cpu_count(), "cpus_usable": len(os.sched_getaffinity(0)),
                         "platform": platform.platform(), "python": platform.python_version(),
                         "grpcio": grpc.__version__, "protobuf": google.protobuf.__version__,
                         "numpy": np.__version__,
                         "date": datetime.datetime.now(datetime.timezone.utc).isoformat()}
    return report


def ratios(report: dict) -> list[dict]:
    """Each pixel figure against raw gRPC streaming; fsync'd inserts also against the lower of
    that and the disk's own fdatasync'd write rate (the limit a durable insert cannot pass)."""
    raw, disk = report["raw"], report["disk"]
    rows = []
    for r in (r for r in report["insert"] if r["kind"] == "pixel"):
        case = f"insert pixel {'fsync' if r['fsync'] else 'no-fsync'} x{r['writers']} " \
               f"b{r['episodes_per_call']}"
        rows.append({"case": case, "ratio": r["MBps"] / raw["client_to_server_MBps"]})
        if r["fsync"]:
            limit = min(raw["client_to_server_MBps"], disk["write_fdatasync_MBps"])
            rows.append({"case": case + " vs disk", "ratio": r["MBps"] / limit})
    rows += [{"case": "sample pixel 16x64", "ratio": r["MBps"] / raw["server_to_client_MBps"]}
             for r in report["sample"] if r["kind"] == "pixel"]
    for row in rows:
        row["verdict"] = "PASS" if row["ratio"] >= TARGET else "MISS"
    return rows


def table(title: str, header: list[str], rows: list[list]) -> str:
    cells = [header] + [[f"{c:.1f}" if isinstance(c, float) else str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells]
    return "\n".join([f"\n{title}", lines[0], "-" * len(lines[0]), *lines[1:]])


def render(report: dict) -> str:
    raw, adm = report["raw"], report["admission"]
    return "\n".join([
        table("raw grpcio, 1 MiB bytes messages (start of run, end of run, mean)",
              ["direction", "start", "end", "mean MB/s"],
              [[label, *(r[key] for r in report["raw_runs"]), raw[key]] for label, key in (
                  ("client->server stream", "client_to_server_MBps"),
                  ("server->client stream", "server_to_client_MBps"),
                  ("client->server 1 msg/call", "client_to_server_one_message_per_call_MBps"))]),
        table("insert (one insert() call = episodes_per_call episodes)",
              ["kind", "fsync", "writers", "ep/call", "episodes/s", "MB/s", "p50 ms", "p99 ms"],
              [[r["kind"], "on" if r["fsync"] else "off", r["writers"], r["episodes_per_call"],
                r["episodes_per_s"], r["MBps"], r["p50_ms"], r["p99_ms"]]
               for r in report["insert"]]),
        table("raw disk, 1.2 MB files as the server writes them", ["mode", "MB/s"],
              [["writev", report["disk"]["write_MBps"]],
               ["writev + fdatasync", report["disk"]["write_fdatasync_MBps"]]]),
        table(f"sample {BATCH}x{LENGTH}, prefetch 4", ["kind", "batches/s", "MB/s", "MB/batch"],
              [[r["kind"], r["batches_per_s"], r["MBps"], r["batch_MB"]]
               for r in report["sample"]]),
        table("admission, us per episode (2000 stored)", ["rule", "kind", "embed", "offer", "total"],
              [[rule, kind, adm[kind][rule]["embed_us"], adm[kind][rule]["offer_us"],
                adm[kind][rule]["total_us"]] for rule in ("reservoir", "coverage")
               for kind in adm]),
        table(f"ratios against mean raw grpcio stream (target >= {TARGET:.2f})", ["case", "ratio", ""],
              [[r["case"], f"{r['ratio']:.2f}", r["verdict"]] for r in report["ratios"]]),
    ])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m replay_server.bench", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a few seconds per phase")
    parser.add_argument("--out", type=Path, default=Path("docs/bench/replay_server.json"))
    args = parser.parse_args(argv)
    report = run(args.quick)
    print(render(report))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
