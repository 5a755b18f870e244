"""How long whole runs took, from their raw logs:
`python scripts/run_times.py [--curve] RUN_DIR_OR_LOG...`.

One markdown row per run: its method and seed, wall minutes from its first record to its last
(a resumed run's downtime included, so it says whether it was resumed), env steps, learner
updates and their rate over the run, and the final evaluation's mean success over the tasks;
`--curve` adds the mean success over the tasks at every evaluation. A run dir's metrics.jsonl
or an archived metrics.jsonl.gz.
"""

import argparse
import sys
from pathlib import Path

from cdreamer.records import read_records

HEADER = ("| run | method | seed | resumed | wall min | env steps | updates | updates/s | "
          "final mean success |")


def log_of(path: Path) -> Path:
    if path.is_file():
        return path
    for name in ("metrics.jsonl", "metrics.jsonl.gz"):
        if (path / name).is_file():
            return path / name
    raise FileNotFoundError(f"{path}: no metrics.jsonl(.gz)")


def row(path: Path, curve: bool = False) -> str:
    records = read_records(log_of(path))
    if not records or records[0].get("kind") != "run":
        raise ValueError(f"{path}: its first record is not the run record")
    run, times = records[0], [r["time"] for r in records if "time" in r]
    if not any(r.get("event") == "finished" for r in records):
        raise ValueError(f"{path}: the run has not finished")
    train = [r for r in records if r.get("kind") == "train"]
    evals = [r for r in records if r.get("kind") == "eval"]
    if not evals or not times:
        raise ValueError(f"{path}: no evaluation or no timed record")
    points = {}
    for r in evals:
        points.setdefault(r["env_step"], []).append(r["success"])
    mean = {step: sum(s) / len(s) for step, s in sorted(points.items())}
    last = max(mean)
    minutes = (times[-1] - times[0]) / 60
    updates = train[-1]["updates"] if train else 0
    resumed = sum(r.get("event") == "resumed" for r in records)
    rate = f"{updates / (minutes * 60):.1f}" if minutes > 0 else "-"
    cells = [str(path), run["method"], str(run["seed"]), str(resumed), f"{minutes:.1f}",
             str(last), str(updates), rate, f"{mean[last]:.3f}"]
    if curve:
        cells.append(" ".join(f"{v:.2f}" for v in mean.values()))
    return "| " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--curve", action="store_true",
                        help="add the mean success at every evaluation, in order")
    args = parser.parse_args(argv)
    rows = []
    for path in args.runs:
        try:
            rows.append(row(path, args.curve))
        except (OSError, ValueError) as e:
            print(f"run_times: {e}", file=sys.stderr)
            return 1
        except KeyError as e:
            print(f"run_times: {path}: a record lacks {e}", file=sys.stderr)
            return 1
    header = HEADER + (" mean success at each evaluation |" if args.curve else "")
    print("\n".join([header, "|" + "---|" * (header.count("|") - 1), *rows]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
