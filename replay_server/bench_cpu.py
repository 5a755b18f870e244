"""`python -m replay_server.bench_cpu [--seconds 6] [--rounds 3] [--out docs/bench/replay_server_cpu.json]`

What a MB of a `--no-fsync` pixel insert, and of sampling pixel batches, costs in CPU beside
plain grpcio streaming 1 MiB messages the same way. For each, over a window inside the timed
run: the cores kept busy by the bench's own processes (itself, its servers, its writers; from
/proc/PID/stat), of them the replay server's, and the machine's (/proc/stat, a check on other
load); the MB/s over the same window; so the CPU milliseconds one MB costs, client and server
together. On a machine whose cores the clients share with the server (the 2-core machines
here) MB/s can reach at most cores / CPU-per-MB even if every core were kept busy: an upper
bound on each ratio to raw gRPC (`bench`'s headlines) short of costing less CPU. Same settings
as the headlines: FIFO servers filled to capacity, 2 writer processes x 8 episodes per call,
one prefetching client sampling 16 x 64 batches; raw: one stream of 1 MiB messages.
"""

import argparse
import collections
import contextlib
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from replay_server.bench import (CAPACITY, HEADLINE_PER_CALL, HEADLINE_WRITERS, fill, machine,
                                 measure_sample, publish, raw_grpc, raw_stream_down,
                                 raw_stream_up, run_writers, server_process, table)

_TICK = os.sysconf("SC_CLK_TCK")


def machine_busy_seconds() -> float:
    """CPU seconds all cores have spent not idle since boot (any process's)."""
    user, nice, system, idle, iowait, irq, softirq, steal = map(
        int, Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9])
    return (user + nice + system + irq + softirq + steal) / _TICK


def _stat(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def process_seconds(pid: int) -> float:
    """User + system CPU seconds of process `pid` (all its threads)."""
    fields = _stat(pid)
    return (int(fields[11]) + int(fields[12])) / _TICK


def tree_seconds(root: int) -> float:
    """CPU seconds of `root` and every living process descended from it: the bench itself,
    its servers and its writer processes, not whatever else runs on the machine."""
    children, seconds = collections.defaultdict(list), {}
    for entry in filter(str.isdigit, os.listdir("/proc")):
        with contextlib.suppress(OSError):  # gone while listed
            fields = _stat(int(entry))
            children[int(fields[1])].append(int(entry))
            seconds[int(entry)] = (int(fields[11]) + int(fields[12])) / _TICK
    total, todo = 0.0, [root]
    while todo:
        pid = todo.pop()
        total += seconds.get(pid, 0.0)
        todo += children.get(pid, [])
    return total


class Window:
    """From `start` to `stop` (which also keeps them as `result`): the cores this bench's
    processes kept busy, of them the server process's (`pid`, if given), and the whole
    machine's (a check on other load)."""

    def __init__(self, pid: int | None = None):
        self.pid = pid

    def start(self) -> None:
        self._t, self._machine = time.monotonic(), machine_busy_seconds()
        self._tree = tree_seconds(os.getpid())
        self._proc = process_seconds(self.pid) if self.pid else 0.0

    def stop(self) -> dict:
        elapsed = time.monotonic() - self._t
        out = {"window_s": elapsed,
               "busy_cores": (tree_seconds(os.getpid()) - self._tree) / elapsed,
               "machine_cores": (machine_busy_seconds() - self._machine) / elapsed}
        if self.pid:
            out["server_cores"] = (process_seconds(self.pid) - self._proc) / elapsed
        self.result = out
        return out


def with_cpu(MBps: float, window: dict) -> dict:
    out = {"MBps": MBps, **window, "cpu_ms_per_MB": window["busy_cores"] / MBps * 1e3}
    if "server_cores" in window:
        out["server_cpu_ms_per_MB"] = window["server_cores"] / MBps * 1e3
    return out


def measure_raw(direction: Callable, seconds: float) -> dict:
    with raw_grpc() as calls:
        window = Window()
        window.start()
        MBps = direction(*calls, seconds)
        return with_cpu(MBps, window.stop())


@contextlib.contextmanager
def full_server():
    flags = ("--admission", "fifo", "--sampling", "uniform", "--no-fsync")
    with server_process(CAPACITY["pixel"], *flags) as server:
        fill(server.address, "pixel")
        yield server


def measure_insert(seconds: float) -> dict:
    """The writers' MB/s; the CPU from half a second after they start to half a second
    before they stop."""
    with full_server() as server:
        window, stopped = Window(server.proc.pid), {}

        def during():
            time.sleep(0.5)
            window.start()
            time.sleep(seconds - 1.0)
            stopped.update(window.stop())

        MBps = run_writers(server.address, "pixel", HEADLINE_WRITERS, HEADLINE_PER_CALL,
                           seconds, during)["MBps"]
        return with_cpu(MBps, stopped)


def measure_sampling(seconds: float) -> dict:
    with full_server() as server:
        window = Window(server.proc.pid)
        MBps = measure_sample(server.address, seconds, window)["MBps"]
        return with_cpu(MBps, window.result)


# figure: (its limit, measure)
PAIRS = {"insert pixel no-fsync": ("raw gRPC client->server",
                                   lambda s: measure_raw(raw_stream_up, s), measure_insert),
         "sample pixel": ("raw gRPC server->client",
                          lambda s: measure_raw(raw_stream_down, s), measure_sampling)}


def run(seconds: float, rounds: int) -> dict:
    load_before = os.getloadavg()
    cases = {name: [] for figure, (limit, _, _) in PAIRS.items() for name in (limit, figure)}
    with tqdm(total=4 * rounds, desc="bench_cpu", file=sys.stderr) as bar:
        for _ in range(rounds):
            for figure, (limit, measure_limit, measure) in PAIRS.items():
                for case, how in ((limit, measure_limit), (figure, measure)):
                    bar.set_postfix_str(case)
                    os.sync()
                    cases[case].append(how(seconds))
                    bar.update()

    def median(case: str, key: str) -> float:
        return statistics.median(r[key] for r in cases[case])

    cores = len(os.sched_getaffinity(0))
    ceilings = {}
    for figure, (limit, _, _) in PAIRS.items():
        MBps = cores / median(figure, "cpu_ms_per_MB") * 1e3
        ceilings[figure] = {"MBps": MBps, "over_limit": MBps / median(limit, "MBps")}
    return {"cases": cases, "cores": cores, "ceilings": ceilings,
            "settings": {"seconds": seconds, "rounds": rounds, "writers": HEADLINE_WRITERS,
                         "episodes_per_call": HEADLINE_PER_CALL},
            "machine": {**machine(), "load_before": load_before}}


def render(report: dict) -> str:
    rows = [[case, i + 1, r["MBps"], f"{r['busy_cores']:.2f}", f"{r['machine_cores']:.2f}",
             f"{r['cpu_ms_per_MB']:.2f}",
             f"{r['server_cpu_ms_per_MB']:.2f}" if "server_cpu_ms_per_MB" in r else "-"]
            for case, rs in report["cases"].items() for i, r in enumerate(rs)]
    lines = [f"at {report['cores']} cores, {figure}'s median CPU per MB allows at most "
             f"{c['MBps']:.0f} MB/s: {c['over_limit']:.2f} of {PAIRS[figure][0]}'s median MB/s"
             for figure, c in report["ceilings"].items()]
    return table("CPU per MB (the bench's busy cores / MB/s)", ["case", "round", "MB/s",
                 "busy cores", "machine's", "CPU ms/MB", "server CPU ms/MB"], rows) + "\n\n" + "\n".join(lines)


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
