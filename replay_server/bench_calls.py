"""`python -m replay_server.bench_calls [--calls 300] [--out docs/bench/replay_server_calls.json]`

What one call costs a small agent (CartPole-sized episodes: 200 rows of obs float32 [4],
action int64, reward float32, terminated bool; batches of 128 x 2), against a plain grpcio
stream-unary call of one tiny message in the same run (the transport's own round trip):

    insert            one `insert()` of one episode (fsync'd, and --no-fsync)
    writer.insert     one `writer.insert()` (returns at once), and with the closing flush
                      spread over the episodes
    GetInfo           a unary call that does next to nothing on the server
    sample call       one SampleSequences call for one batch (a call per batch)
    stream next()     `next()` on one open `client.sample` stream whose reader does nothing
                      else (the server's batch rate), and whose reader trains 2 ms per batch
                      (what prefetch hides)

Sampling is measured twice: episodes held in memory (the default --cache-mb) and read from
their files (--cache-mb 0).
"""

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import grpc
import numpy as np
from tqdm import tqdm

from replay_server.bench import _CTX, _raw_server, machine, publish, server_process, table
from replay_server.client import ReplayClient
from replay_server.proto import replay_pb2, replay_pb2_grpc

ROWS, BATCH, LENGTH = 200, 128, 2
TRAIN_SECONDS = 0.002
MODES = ("fsync", "no-fsync", "no cache")


def cartpole_episode(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {"obs": rng.standard_normal((ROWS, 4), np.float32),
            "action": rng.integers(0, 2, ROWS), "reward": np.ones(ROWS, np.float32),
            "terminated": np.arange(ROWS) == ROWS - 1}


def timed(call, count: int, bar: tqdm) -> list[float]:
    """Milliseconds per call."""
    times = []
    for _ in range(count):
        start = time.perf_counter()
        call()
        times.append((time.perf_counter() - start) * 1e3)
        bar.update()
    return times


def summary(times_ms: list[float]) -> dict:
    return {"calls": len(times_ms), "median_ms": statistics.median(times_ms),
            "p90_ms": float(np.percentile(times_ms, 90)), "mean_ms": statistics.fmean(times_ms)}


def raw_round_trip(count: int, bar: tqdm) -> dict:
    ports, stop = _CTX.Queue(), _CTX.Event()
    proc = _CTX.Process(target=_raw_server, args=(ports, stop))
    proc.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{ports.get(timeout=60)}") as channel:
            upload = channel.stream_unary("/raw.Raw/Upload")
            upload(iter([b"x"]))
            return summary(timed(lambda: upload(iter([b"x" * 64])), count, bar))
    finally:
        stop.set()
        proc.join()


def server_calls(count: int, bar: tqdm, *flags: str, inserts: bool = True,
                 samples: bool = True) -> dict:
    rng = np.random.default_rng(0)
    episodes = [cartpole_episode(rng) for _ in range(count)]
    results = {}
    with server_process(count * ROWS * 4, "--admission", "fifo", *flags) as server, \
            ReplayClient(server.address) as client:
        it = iter(episodes)
        if inserts:
            results["insert"] = summary(timed(lambda: client.insert([next(it)]), count, bar))
        writer, it = client.writer(), iter(episodes)
        start = time.perf_counter()
        results["writer.insert"] = summary(timed(lambda: writer.insert(next(it)), count, bar))
        writer.close()
        results["writer.insert incl. flush"] = {
            "calls": count, "mean_ms": (time.perf_counter() - start) * 1e3 / count}
        if not samples:
            return results
        stub = replay_pb2_grpc.ReplayServiceStub(grpc.insecure_channel(server.address))
        results["GetInfo"] = summary(timed(lambda: stub.GetInfo(replay_pb2.GetInfoRequest()),
                                           count, bar))
        request = replay_pb2.SampleSequencesRequest(batch_size=BATCH, sequence_length=LENGTH,
                                                    num_batches=1)
        results["sample call"] = summary(timed(lambda: list(stub.SampleSequences(request)),
                                               count, bar))
        for label, work in (("stream next()", 0.0), ("stream next(), 2 ms training", TRAIN_SECONDS)):
            with client.sample(BATCH, LENGTH, windows="inside") as batches:
                next(batches)

                def take():
                    batch = next(batches)
                    if work:  # the training step, outside the timed call next time
                        end = time.perf_counter() + work
                        while time.perf_counter() < end:
                            pass
                    return batch

                results[label] = summary([t - work * 1e3 for t in timed(take, count, bar)])
    return results


def run(count: int) -> dict:
    load_before = os.getloadavg()
    with tqdm(total=count * 14, desc="calls", unit="call", file=sys.stderr) as bar:
        report = {"raw_round_trip": raw_round_trip(count, bar),
                  "fsync": server_calls(count, bar),
                  "no-fsync": server_calls(count, bar, "--no-fsync", samples=False),
                  "no cache": server_calls(count, bar, "--cache-mb", "0", inserts=False)}
    report.update(machine=machine(), load_before=load_before, load_after=os.getloadavg(),
                  episode_rows=ROWS, batch=[BATCH, LENGTH])
    raw = report["raw_round_trip"]["mean_ms"]
    report["vs_raw"] = {f"{name} ({mode})": r["mean_ms"] / raw for mode in MODES
                        for name, r in report[mode].items()}
    return report


def render(report: dict) -> str:
    raw = report["raw_round_trip"]
    rows = [["raw grpcio round trip", f"{raw['median_ms']:.3f}", f"{raw['mean_ms']:.3f}", "1.0"]]
    for mode in MODES:
        for name, r in report[mode].items():
            rows.append([f"{name} ({mode})", f"{r['median_ms']:.3f}" if "median_ms" in r else "",
                         f"{r['mean_ms']:.3f}", f"{report['vs_raw'][f'{name} ({mode})']:.1f}"])
    return table(f"per call, CartPole episodes of {ROWS} rows, batches {BATCH}x{LENGTH} "
                 f"(load {report['load_before'][0]:.2f} -> {report['load_after'][0]:.2f})",
                 ["call", "median ms", "mean ms", "x raw"], rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m replay_server.bench_calls",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=300, help="calls timed per case")
    parser.add_argument("--out", type=Path, default=Path("docs/bench/replay_server_calls.json"))
    parser.add_argument("--show", type=Path, metavar="JSON", help="print a report's table")
    args = parser.parse_args(argv)
    if args.show:
        print(render(json.loads(args.show.read_text())))
        return
    if args.calls < 1:
        parser.error("--calls: must be >= 1")
    report = run(args.calls)
    publish(render(report), report, args.out)


if __name__ == "__main__":
    main()
