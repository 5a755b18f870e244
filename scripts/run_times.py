"""How long whole runs took, from their raw logs: `python scripts/run_times.py RUN_DIR_OR_LOG...`.

One markdown row per run: its method and seed, wall minutes from its first record to its last
(a resumed run's downtime included, so it says whether it was resumed), env steps, learner
updates and their rate over the run, and the final evaluation's mean success over the tasks.
A run dir's metrics.jsonl or an archived metrics.jsonl.gz.
"""

import argparse
import sys
from pathlib import Path

from cdreamer.records import read_records

HEADER = ("| run | method | seed | resumed | wall min | env steps | updates | updates/s | "
          "final mean success |\n|---|---|---|---|---|---|---|---|---|")


def log_of(path: Path) -> Path:
    if path.is_file():
        return path
    for name in ("metrics.jsonl", "metrics.jsonl.gz"):
        if (path / name).is_file():
            return path / name
    raise FileNotFoundError(f"{path}: no metrics.jsonl(.gz)")


def row(path: Path) -> str:
    records = read_records(log_of(path))
    if not records or records[0].get("kind") != "run":
        raise ValueError(f"{path}: its first record is not the run record")
    run, times = records[0], [r["time"] for r in records if "time" in r]
    if not any(r.get("event") == "finished" for r in records):
        raise ValueError(f"{path}: the run has not finished")
    train = [r for r in records if r.get("kind") == "train"]
    evals = [r for r in records if r.get("kind") == "eval"]
    last = max(r["env_step"] for r in evals)
    final = [r["success"] for r in evals if r["env_step"] == last]
    minutes = (times[-1] - times[0]) / 60
    updates = train[-1]["updates"] if train else 0
    resumed = sum(r.get("event") == "resumed" for r in records)
    return (f"| {path} | {run['method']} | {run['seed']} | {resumed} | {minutes:.1f} | "
            f"{last} | {updates} | {updates / (minutes * 60):.1f} | "
            f"{sum(final) / len(final):.3f} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    args = parser.parse_args(argv)
    try:
        rows = [row(path) for path in args.runs]
    except (OSError, ValueError) as e:
        print(f"run_times: {e}", file=sys.stderr)
        return 1
    print("\n".join([HEADER, *rows]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
