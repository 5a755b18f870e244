"""`python -m replay_server.bench_cpu [--seconds 6] [--out docs/bench/replay_server_cpu.json]`

Where the CPU of a `--no-fsync` pixel insert goes, beside plain grpcio streaming the same
bytes: for each, the machine's busy cores (/proc/stat, over a window inside the timed run),
the MB/s, and so the CPU milliseconds one MB costs over every process (client and server),
plus the replay server process's own share. On a machine whose cores the clients share with
the server (the 2-core machines here) MB/s can reach at most cores / CPU-per-MB, which says
how far the insert's ratio to raw gRPC (`bench`'s headline) can go without costing less CPU.
Same setting as the headline: FIFO server filled to capacity, 2 writer processes x 8 episodes
per call; raw: one stream of 1 MiB messages. Busy cores are machine-wide, so run it on a quiet
machine; the report records the load average before it.
"""

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

from tqdm import tqdm

from replay_server.bench import (CAPACITY, HEADLINE_PER_CALL, HEADLINE_WRITERS, fill, machine,
                                 publish, raw_grpc, raw_stream_up, run_writers, server_process,
                                 table)

_TICK = os.sysconf("SC_CLK_TCK")


def machine_busy_seconds() -> float:
    """CPU seconds all cores have spent not idle since boot."""
    user, nice, system, idle, iowait, irq, softirq, steal = map(
        int, Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9])
    return (user + nice + system + irq + softirq + steal) / _TICK


def process_seconds(pid: int) -> float:
    """User + system CPU seconds of process `pid` (all its threads)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


class Window:
    """Busy cores of the machine (and of one process, if given) from `start` to `stop`."""

    def __init__(self, pid: int | None = None):
        self.pid = pid

    def start(self) -> None:
        self._t, self._busy = time.monotonic(), machine_busy_seconds()
        self._proc = process_seconds(self.pid) if self.pid else 0.0

    def stop(self) -> dict:
        elapsed = time.monotonic() - self._t
        out = {"window_s": elapsed, "busy_cores": (machine_busy_seconds() - self._busy) / elapsed}
        if self.pid:
            out["server_cores"] = (process_seconds(self.pid) - self._proc) / elapsed
        return out


def with_cpu(MBps: float, window: dict) -> dict:
    out = {"MBps": MBps, **window, "cpu_ms_per_MB": window["busy_cores"] / MBps * 1e3}
    if "server_cores" in window:
        out["server_cpu_ms_per_MB"] = window["server_cores"] / MBps * 1e3
    return out


def measure_raw(seconds: float) -> dict:
    with raw_grpc() as calls:
        window = Window()
        window.start()
        MBps = raw_stream_up(*calls, seconds)
        return with_cpu(MBps, window.stop())


def measure_insert(seconds: float) -> dict:
    """The writers' MB/s; the CPU from half a second after they start to half a second
    before they stop."""
    flags = ("--admission", "fifo", "--sampling", "uniform", "--no-fsync")
    with server_process(CAPACITY["pixel"], *flags) as server:
        fill(server.address, "pixel")
        window, stopped = Window(server.proc.pid), {}

        def during():
            time.sleep(0.5)
            window.start()
            time.sleep(seconds - 1.0)
            stopped.update(window.stop())

        MBps = run_writers(server.address, "pixel", HEADLINE_WRITERS, HEADLINE_PER_CALL,
                           seconds, during)["MBps"]
        return with_cpu(MBps, stopped)


def run(seconds: float, rounds: int) -> dict:
    load_before = os.getloadavg()
    cases = {"raw gRPC client->server": [], "insert pixel no-fsync": []}
    with tqdm(total=2 * rounds, desc="bench_cpu", file=sys.stderr) as bar:
        for _ in range(rounds):
            for case, measure in zip(cases, (measure_raw, measure_insert)):
                bar.set_postfix_str(case)
                os.sync()
                cases[case].append(measure(seconds))
                bar.update()

    def median(case: str, key: str) -> float:
        return statistics.median(r[key] for r in cases[case])

    cores = len(os.sched_getaffinity(0))
    ceiling = cores / median("insert pixel no-fsync", "cpu_ms_per_MB") * 1e3
    return {"cases": cases, "cores": cores, "insert_ceiling_MBps": ceiling,
            "insert_ceiling_over_raw": ceiling / median("raw gRPC client->server", "MBps"),
            "settings": {"seconds": seconds, "rounds": rounds, "writers": HEADLINE_WRITERS,
                         "episodes_per_call": HEADLINE_PER_CALL},
            "machine": {**machine(), "load_before": load_before}}


def render(report: dict) -> str:
    rows = [[case, i + 1, r["MBps"], f"{r['busy_cores']:.2f}", f"{r['cpu_ms_per_MB']:.2f}",
             f"{r['server_cpu_ms_per_MB']:.2f}" if "server_cpu_ms_per_MB" in r else "-"]
            for case, rs in report["cases"].items() for i, r in enumerate(rs)]
    return table("CPU per MB (machine-wide busy cores / MB/s)", ["case", "round", "MB/s",
                 "busy cores", "CPU ms/MB", "server CPU ms/MB"], rows) + (
        f"\n\nat {report['cores']} cores the insert's median CPU per MB allows at most "
        f"{report['insert_ceiling_MBps']:.0f} MB/s: {report['insert_ceiling_over_raw']:.2f} of "
        "the raw stream's median MB/s")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m replay_server.bench_cpu", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=6.0, help="per measurement (>= 2)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("docs/bench/replay_server_cpu.json"))
    args = parser.parse_args(argv)
    if args.seconds < 2 or args.rounds < 1:
        parser.error("--seconds must be >= 2 and --rounds >= 1")
    report = run(args.seconds, args.rounds)
    publish(render(report), report, args.out)


if __name__ == "__main__":
    main()
