"""`python scripts/random_success.py --tasks A,B --time-limits 100,250 [--obs-mode symbolic]
[--episodes 100] [--seed 0] [--out PATH]`: how often a uniformly random policy succeeds at each
task within each time limit (success as the evaluator counts it: the episode ends by termination
with a positive last reward), its mean return and episode length, on fixed seeds. A measure of
how hard a task is before choosing it for a CPU-scale sequence. Prints a table, writes JSON.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from actors.envs import OBS_MODES, make_env


def measure(task: str, obs_mode: str, time_limit: int, episodes: int, seed: int) -> dict:
    env = make_env(task, obs_mode, time_limit)
    rng = np.random.default_rng(seed)
    successes, returns, lengths = [], [], []
    try:
        for episode in range(episodes):
            step, total, length = env.reset(seed=seed * 100_000 + episode), 0.0, 0
            while not step["is_last"]:
                step = env.step(int(rng.integers(env.native_actions)))
                total, length = total + float(step["reward"]), length + 1
            successes.append(bool(step["is_terminal"] and step["reward"] > 0))
            returns.append(total)
            lengths.append(length)
    finally:
        env.close()
    return {"task": task, "time_limit": time_limit, "episodes": episodes,
            "success": float(np.mean(successes)), "return": float(np.mean(returns)),
            "length": float(np.mean(lengths))}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", required=True, help="comma-separated task ids")
    parser.add_argument("--time-limits", default="100", help="comma-separated step limits")
    parser.add_argument("--obs-mode", choices=OBS_MODES, default="symbolic")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    try:
        limits = [int(x) for x in args.time_limits.split(",")]
    except ValueError:
        parser.error(f"--time-limits: comma-separated integers, got {args.time_limits!r}")
    if any(limit < 1 for limit in limits) or args.episodes < 1:
        parser.error("--time-limits and --episodes must be positive")
    tasks = [t for t in args.tasks.split(",") if t]
    rows, start = [], time.monotonic()
    with tqdm([(t, limit) for t in tasks for limit in limits], unit="setting") as bar:
        for task, limit in bar:
            bar.set_postfix_str(f"{task} @ {limit}")
            try:
                rows.append(measure(task, args.obs_mode, limit, args.episodes, args.seed))
            except ValueError as e:
                parser.error(f"--tasks: {e}")
    print(f"| task | time limit | random success (n = {args.episodes}) | mean return | mean length |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['time_limit']} | {r['success']:.2f} | {r['return']:.3f} | "
              f"{r['length']:.0f} |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"obs_mode": args.obs_mode, "seed": args.seed,
                                        "seconds": time.monotonic() - start, "rows": rows},
                                       indent=2) + "\n")


if __name__ == "__main__":
    main()
