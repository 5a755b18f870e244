"""`python -m learner.bench_impala [--reps N] [--seconds S] [--out PATH]`: how many env frames
the IMPALA and CLEAR learners consume per second on one core, against how many the bare
environment gives one core in the same run.

- bare: `actors.bench.bare_rate`, the raw Gymnasium DoorKey-5x5 (symbolic), random actions.
- impala / clear: `ImpalaAgent.update` under `--preset minigrid3-cpu impala|clear` on two fixed
  batches of real unrolls (collected once with the untrained policy, padded as the replay server
  pads them), 1 torch thread; frames consumed = the fresh rows' valid transitions (at most
  8 x 20). CLEAR's other 8 rows are more of the same unrolls marked replayed: the figure is the
  cost of its update, not of sampling its table.

- system (`--system-seconds`, 0 to skip): `cdreamer train --preset minigrid3-cpu impala` with
  2 actors on 2 CPUs (actors.bench.system), env steps/s from its first to last learner record,
  against the bare rate measured just before it, times 2 (one env per core).

The three alternate `--reps` times, so the machine's bursts of load hit them alike; the table
gives medians and the median of the per-rep ratios learner / bare (a learner at 1.0 keeps up
with one core of env stepping; the actors' own policy calls cost more, see actors.bench).
"""

import argparse
import datetime
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from actors.bench import bare_rate, system
from actors.envs import make_env
from actors.unrolls import Unrolls
from learner.config import load
from learner.impala import ImpalaAgent

ROOT = Path(__file__).resolve().parents[1]
TASK, OBS_MODE = "MiniGrid-DoorKey-5x5-v0", "symbolic"


def padded(pieces: list[dict], length: int) -> dict[str, torch.Tensor]:
    """Unrolls as one batch [B, length, ...], zero-padded at the end, with `valid`, as the
    replay server pads them."""
    batch = {}
    for key, first in pieces[0].items():
        rows = np.zeros((len(pieces), length, *first.shape[1:]), first.dtype)
        for i, piece in enumerate(pieces):
            rows[i, :len(piece[key])] = piece[key]
        batch[key] = torch.as_tensor(rows)
    batch["valid"] = torch.as_tensor(np.arange(length) < np.array([[len(p["is_first"])] for p in pieces]))
    return batch


def unroll_batches(agent: ImpalaAgent, count: int, seed: int = 0) -> list[dict[str, torch.Tensor]]:
    """`count` batches of the agent's batch shape from real DoorKey unrolls of its own policy."""
    config, envs = agent.config, 8
    length = config.batch_length + 1
    env_list = [make_env(TASK, OBS_MODE, 250, seed=seed + i) for i in range(envs)]
    steps = [env.reset(seed=seed + i) for i, env in enumerate(env_list)]
    policy, unrolls = agent.policy(), Unrolls(envs, config.batch_length)
    state, pieces = policy.initial(envs), []
    while len(pieces) < count * config.batch_size:
        batch = {k: torch.as_tensor(np.stack([s[k] for s in steps])) for k in ("obs", "is_first", "reward")}
        state, action, extras = policy.act(state, batch)
        for i, env in enumerate(env_list):
            pieces += unrolls.add(i, {**steps[i], **{k: v[i] for k, v in extras.items()}})
            steps[i] = env.reset() if steps[i]["is_last"] else env.step(int(action[i].argmax()))
    out = []
    for b in range(count):
        batch = padded(pieces[b * config.batch_size:(b + 1) * config.batch_size], length)
        if config.impala.replay_fraction:
            replayed = round(config.batch_size * config.impala.replay_fraction)
            batch["source"] = torch.tensor([0] * (config.batch_size - replayed) + [1] * replayed)
        out.append(batch)
    return out


def fresh_transitions(batch: dict[str, torch.Tensor]) -> int:
    """The fresh rows' transitions (both steps valid), padding left out."""
    valid = batch["valid"] if "source" not in batch else batch["valid"][batch["source"] == 0]
    return int((valid[:, :-1] & valid[:, 1:]).sum())


def learner_rate(agent: ImpalaAgent, batches: list, seconds: float) -> float:
    """Fresh env frames consumed per second."""
    updates, frames, start = 0, 0, time.perf_counter()
    while time.perf_counter() - start < seconds or updates < 2:
        batch = batches[updates % len(batches)]
        agent.update(batch)
        updates, frames = updates + 1, frames + fresh_transitions(batch)
    return frames / (time.perf_counter() - start)


def system_rate(seconds: float) -> dict:
    bare = bare_rate(TASK, OBS_MODE, 3.0)
    run = system(seconds, None, ("impala",))
    return {**run, "bare_steps_per_s": bare, "over_two_bare_cores": run["env_steps_per_s"] / (2 * bare)}


def bench(reps: int, seconds: float) -> dict:
    torch.set_num_threads(1)
    env = make_env(TASK, OBS_MODE)
    shape, dtype = env.obs_space
    learners = {}
    for algo in ("impala", "clear"):
        torch.manual_seed(0)
        agent = ImpalaAgent(shape, dtype, env.num_actions, load(["minigrid3-cpu", algo]))
        learners[algo] = (agent, unroll_batches(agent, 2))
        learner_rate(agent, learners[algo][1], 0.5)  # warm-up
    rates = {name: [] for name in ("bare", *learners)}
    for rep in range(reps):
        rates["bare"].append(bare_rate(TASK, OBS_MODE, seconds))
        for algo, (agent, batches) in learners.items():
            rates[algo].append(learner_rate(agent, batches, seconds))
        print(f"  rep {rep + 1}/{reps}", flush=True)
    ratios = {f"{algo}_over_bare": statistics.median(a / b for a, b in zip(rates[algo], rates["bare"]))
              for algo in learners}
    return {"date": datetime.datetime.now().isoformat(timespec="seconds"),
            "torch": torch.__version__, "python": platform.python_version(),
            "cpus": os.cpu_count(), "load_avg_1_5_15": os.getloadavg(), "task": TASK,
            "obs_mode": OBS_MODE, "threads": 1, "reps": reps, "seconds": seconds,
            "frames_per_s": rates, "medians": {k: statistics.median(v) for k, v in rates.items()},
            **ratios}


def report(result: dict) -> None:
    print(f"IMPALA learner bench: {result['task']} ({result['obs_mode']}), 1 thread, "
          f"{result['reps']} reps of {result['seconds']} s, load {result['load_avg_1_5_15'][0]:.1f}")
    print(f"{'what':<8} {'frames/s (median)':>18} {'/ bare':>8}")
    for name, median in result["medians"].items():
        ratio = result.get(f"{name}_over_bare")
        print(f"{name:<8} {median:>18,.0f} {'' if ratio is None else f'{ratio:.2f}':>8}")
    if system := result.get("system"):
        print(f"system: cdreamer train minigrid3-cpu impala, 2 actors, 2 CPUs: "
              f"{system['env_steps_per_s']:,.0f} env steps/s, {system['updates_per_s']:.1f} "
              f"updates/s; {system['over_two_bare_cores']:.2f} of 2 x bare "
              f"({system['bare_steps_per_s']:,.0f} frames/s per core)")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m learner.bench_impala", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--seconds", type=float, default=3.0, help="per measurement")
    p.add_argument("--system-seconds", type=float, default=90.0, help="0: no system run")
    p.add_argument("--out", type=Path, default=ROOT / "docs/bench/learner_impala.json")
    args = p.parse_args(argv)
    if args.reps < 1 or args.seconds <= 0 or args.system_seconds < 0:
        p.error("--reps must be >= 1, --seconds > 0 and --system-seconds >= 0")
    result = bench(args.reps, args.seconds)
    if args.system_seconds:
        result["system"] = system_rate(args.system_seconds)
    report(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
