"""How long whole runs took, from their raw logs:
`python scripts/run_times.py [--curve] RUN_DIR_OR_LOG...`.

One markdown row per run: its method and seed, how often it was resumed, its wall minutes (what
was timed: `span`; a resumed run's downtime included), env steps, learner updates and their
rate over the train records, and the final evaluation's mean success over the tasks;
`--curve` adds the mean success over the tasks at every evaluation; `--entropy-below H` the first
logged update whose mean actor entropy (`task_actor_entropy`) was below H, when the policy left
near-uniform ("never" if it did not). A run dir's metrics.jsonl or an archived metrics.jsonl.gz.
"""

import argparse
import sys
from pathlib import Path

from cdreamer.records import read_records

HEADER = ("| run | method | seed | resumed | timed | minutes | env steps | updates | updates/s | "
          "final mean success |")


def log_of(path: Path) -> Path:
    if path.is_file():
        return path
    for name in ("metrics.jsonl", "metrics.jsonl.gz"):
        if (path / name).is_file():
            return path / name
    raise FileNotFoundError(f"{path}: no metrics.jsonl(.gz)")


def span(records: list[dict], path: Path) -> tuple[str, float]:
    """(what was timed, minutes): from the start to the finish where the status records carry
    their time (since issue 18), else from the first train record to the last (older logs:
    start-up, prefill, the first updates and the last evaluation left out)."""
    status = [r for r in records if r.get("kind") == "status" and "time" in r]
    if status and status[-1].get("event") == "finished":
        return "start to finish", (status[-1]["time"] - status[0]["time"]) / 60
    train = [r for r in records if r.get("kind") == "train"]
    if len(train) < 2:
        raise ValueError(f"{path}: fewer than two timed records")
    return (f"train records (updates {train[0]['updates']}-{train[-1]['updates']})",
            (train[-1]["time"] - train[0]["time"]) / 60)


def row(path: Path, curve: bool = False, entropy_below: float | None = None) -> str:
    try:
        records = read_records(log_of(path))
    except EOFError:
        raise ValueError(f"{path}: cut off (an incomplete gzip file)") from None
    if not records or records[0].get("kind") != "run":
        raise ValueError(f"{path}: its first record is not the run record")
    run = records[0]
    if not any(r.get("event") == "finished" for r in records):
        raise ValueError(f"{path}: the run has not finished")
    evals = [r for r in records if r.get("kind") == "eval"]
    if not evals:
        raise ValueError(f"{path}: no evaluation")
    points = {}
    for r in evals:
        points.setdefault(r["env_step"], []).append(float(r["success"]))
    mean = {step: sum(s) / len(s) for step, s in sorted(points.items())}
    last = max(mean)
    timed, minutes = span(records, path)
    train = [r for r in records if r.get("kind") == "train"]
    updates = train[-1]["updates"] if train else 0
    # the rate over the train records' own span, which every log has
    rate = ((train[-1]["updates"] - train[0]["updates"]) / (train[-1]["time"] - train[0]["time"])
            if len(train) > 1 and train[-1]["time"] > train[0]["time"] else float("nan"))
    resumed = sum(r.get("event") == "resumed" for r in records)
    cells = [str(path), run["method"], str(run["seed"]), str(resumed), timed, f"{minutes:.1f}",
             str(last), str(updates), f"{rate:.1f}", f"{mean[last]:.3f}"]
    if curve:
        cells.append(" ".join(f"{v:.2f}" for v in mean.values()))
    if entropy_below is not None:
        logged = [r for r in train if "task_actor_entropy" in r]  # Dreamer's; IMPALA logs none
        below = [r["updates"] for r in logged if r["task_actor_entropy"] < entropy_below]
        cells.append(str(below[0]) if below else "never" if logged else "-")
    return "| " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--curve", action="store_true",
                        help="add the mean success at every evaluation, in order")
    parser.add_argument("--entropy-below", type=float, metavar="H",
                        help="add the first update whose actor entropy was below H")
    args = parser.parse_args(argv)
    rows = []
    for path in args.runs:
        try:
            rows.append(row(path, args.curve, args.entropy_below))
        except (OSError, ValueError) as e:
            print(f"run_times: {e}", file=sys.stderr)
            return 1
        except (KeyError, TypeError) as e:
            print(f"run_times: {path}: a malformed record ({type(e).__name__}: {e})",
                  file=sys.stderr)
            return 1
    header = (HEADER + (" mean success at each evaluation |" if args.curve else "")
              + (f" first update with actor entropy < {args.entropy_below:g} |"
                 if args.entropy_below is not None else ""))
    print("\n".join([header, "|" + "---|" * (header.count("|") - 1), *rows]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
