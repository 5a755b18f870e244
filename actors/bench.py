"""`python -m actors.bench`: how fast one actor worker steps its environments, against the
bare environment in the same run, and how fast the whole system runs on this machine.

- bare: the raw Gymnasium env (the observation our wrapper reads, before conversion), random
  actions, one env, one thread.
- actor: an EnvWorker (4 and 16 envs, one batched tiny-model policy call per step, weights
  loaded, every finished episode inserted into a real replay server process) counting env
  transitions and resets. Target: actor >= 50 % of bare.
- system: `cdreamer train --preset minigrid3-cpu` with 2 actors on 2 CPUs for a fixed time, at
  the preset's train ratio and at a tenth of it (short prefill and lead, so the steady state
  starts soon); env steps/s and updates/s from the first to the last learner record, and the
  updates/s as a ratio to the limit: the same learner alone (1 thread) against a replay server
  filled with random episodes, measured in the same run.

Bare and actor alternate `--reps` times; the table shows medians and the median of the
per-rep ratios (this machine is shared and noisy).
"""

import argparse
import datetime
import json
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from actors.envs import collect, make_env
from actors.worker import EnvWorker
from learner.agent import Agent
from learner.config import load
from learner.learner import Learner
from replay_server.client import ReplayClient
from replay_server.process import launch, wait_listening

ROOT = Path(__file__).resolve().parents[1]
SUITES = {  # task, observations, the preset whose (tiny) policy acts
    "minigrid symbolic": ("MiniGrid-DoorKey-8x8-v0", "symbolic", "minigrid3-cpu"),
    "minigrid pixels": ("MiniGrid-DoorKey-8x8-v0", "pixels", "minigrid3-cpu"),
    "minihack symbolic": ("MiniHack-Room-Random-15x15-v0", "symbolic", "minihack4-cpu"),
    "minihack pixel_crop": ("MiniHack-Room-Random-15x15-v0", "pixels", "minihack4-cpu"),
}
TARGET = 0.5
ENVS = (4, 16)


def bare_rate(task: str, obs_mode: str, seconds: float) -> float:
    env = make_env(task, obs_mode)._env  # the raw Gymnasium env inside our wrapper
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        steps += 1
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def actor_rate(worker: EnvWorker, seconds: float) -> float:
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        worker.run(10)
        steps += 10 * len(worker.envs)
    return steps / (time.perf_counter() - start)


def suite(name: str, envs: int, reps: int, seconds: float) -> dict:
    """One suite against its own replay server (one signature per server)."""
    with tempfile.TemporaryDirectory() as tmp:
        server = launch(Path(tmp), "--capacity-steps", "2000000", "--no-fsync")
        try:
            return _suite(name, envs, wait_listening(server), reps, seconds)
        finally:
            server.terminate()
            server.wait(60)


def _suite(name: str, envs: int, address: str, reps: int, seconds: float) -> dict:
    task, obs_mode, preset = SUITES[name]
    config = load([preset])
    worker = EnvWorker(task, config.to_dict(), address, num_envs=envs, obs_mode=obs_mode)
    shape, dtype = worker.envs[0].obs_space
    agent = Agent(shape, dtype, worker.action_dim, config)
    worker.set_weights(1, agent.policy().state_dict())  # acting with the policy, not at random
    actor_rate(worker, 1.0)  # warm-up
    bare, actor = [], []
    for _ in range(reps):
        bare.append(bare_rate(task, obs_mode, seconds))
        actor.append(actor_rate(worker, seconds))
    worker.close()
    ratio = statistics.median(a / b for a, b in zip(actor, bare, strict=True))
    return {"suite": name, "envs": envs, "task": task, "obs_mode": obs_mode, "bare_steps_per_s": bare,
            "actor_steps_per_s": actor, "bare_median": statistics.median(bare),
            "actor_median": statistics.median(actor), "ratio": ratio,
            "verdict": "PASS" if ratio >= TARGET else "MISS"}


def learner_alone(updates: int = 60) -> float:
    """Updates/s of the minigrid3-cpu learner with nothing else running (1 torch thread)."""
    with tempfile.TemporaryDirectory() as tmp:
        server = launch(Path(tmp) / "replay", "--capacity-steps", "100000", "--no-fsync")
        try:
            address = wait_listening(server)
            env, rng = make_env("MiniGrid-DoorKey-5x5-v0", "symbolic"), np.random.default_rng(0)
            with ReplayClient(address) as client:
                for seed in range(60):
                    client.insert([collect(env, lambda _: int(rng.integers(7)), seed=seed)])
            config = load(["minigrid3-cpu"], ["train_ratio=1e9", "replay.prefill=0"])
            learner = Learner(config, Path(tmp) / "run", address)
            learner.run(max_updates=10)  # warm-up
            start = time.perf_counter()
            learner.run(max_updates=10 + updates)
            rate = updates / (time.perf_counter() - start)
            learner.close()
            return rate
        finally:
            server.terminate()
            server.wait(60)


def system(seconds: float, train_ratio: float | None, presets: tuple[str, ...] = ()) -> dict:
    """A real `cdreamer train --preset minigrid3-cpu PRESETS...` for `seconds`, then SIGINT;
    rates from its records (`train_ratio` None: the presets' own)."""
    settings = [*([f"train_ratio={train_ratio}", "replay.prefill=500", "run.max_lead=100"]
                  if train_ratio else []), "learner.log_every=20"]
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        proc = subprocess.Popen([sys.executable, "-m", "cdreamer", "train", "--preset",
                                 "minigrid3-cpu", *presets, "--run-dir", str(run_dir), "--num-cpus", "2",
                                 "--no-progress", "--actors", "2", "--set", *settings],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(seconds)
        proc.send_signal(signal.SIGINT)
        proc.wait(300)
        records = [json.loads(line) for line in open(run_dir / "metrics.jsonl")]
    train = [r for r in records if r["kind"] == "train"]
    first, last = train[0], train[-1]
    window_s = last["time"] - first["time"]
    return {"seconds": seconds, "actors": 2, "presets": ["minigrid3-cpu", *presets],
            "settings": settings, "train_ratio": train_ratio,
            "updates": last["updates"], "env_steps": last["env_step"],
            "updates_per_s": (last["updates"] - first["updates"]) / window_s,
            "env_steps_per_s": (last["env_step"] - first["env_step"]) / window_s}


def render(result: dict) -> str:
    lines = [f"\nactor worker (tiny-model policy, replay inserts) vs bare env, 1 thread each, "
             f"median of {result['reps']}",
             f"{'suite':<22}{'envs':>5}{'bare steps/s':>14}{'actor steps/s':>15}{'ratio':>8}"
             f"  target {TARGET}", "-" * 76]
    for r in result["suites"]:
        lines.append(f"{r['suite']:<22}{r['envs']:>5}{r['bare_median']:>14.0f}"
                     f"{r['actor_median']:>15.0f}{r['ratio']:>8.2f}  {r['verdict']}")
    alone = result["learner_alone_updates_per_s"]
    lines.append(f"\nsystem: cdreamer train minigrid3-cpu, 2 actors, 2 CPUs; the learner alone: "
                 f"{alone:.2f} updates/s")
    for s in result["system"]:
        lines.append(f"  train_ratio {s['train_ratio']:>5}: env steps/s {s['env_steps_per_s']:6.1f}, "
                     f"updates/s {s['updates_per_s']:.2f} = {s['updates_per_s'] / alone:.2f} of "
                     f"the learner alone ({s['seconds']:.0f} s)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m actors.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--seconds", type=float, default=3.0, help="per measurement")
    p.add_argument("--system-seconds", type=float, default=120.0, help="per system run")
    p.add_argument("--out", type=Path, default=ROOT / "docs/bench/actors.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    suites = [suite(name, envs, args.reps, args.seconds) for name in SUITES for envs in ENVS]
    result = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
              "python": platform.python_version(), "torch": torch.__version__,
              "reps": args.reps, "suites": suites, "learner_alone_updates_per_s": learner_alone(),
              "system": [system(args.system_seconds, ratio) for ratio in (80.0, 8.0)]}
    print(render(result))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
