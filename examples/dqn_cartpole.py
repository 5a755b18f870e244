"""DQN on CartPole-v1, with its replay either the real replay server or an in-process ring.

    python -m examples.dqn_cartpole --replay server --seed 0    # a replay server subprocess
    python -m examples.dqn_cartpole --replay ring --seed 0      # numpy ring buffer in-process
    python -m examples.dqn_cartpole --bench --seeds 0-4         # both, table + docs/bench JSON

CleanRL-style: one file, read top to bottom. The two replays share one tiny interface,
`add(obs, action, reward, next_obs, terminated, truncated)` per env step and
`sample(batch_size) -> (obs, actions, rewards, next_obs, dones)`, and every call to either
is timed, so the run reports what replay costs as a share of its wall time.

A run writes RUN_DIR/config.json (the settings), RUN_DIR/metrics.jsonl (one line per
episode: step, return, length, time, ...) and RUN_DIR/summary.json (steps to an average
return of 195 over 100 episodes, wall time, replay seconds and share).
"""

import argparse
import dataclasses
import gzip
import json
import os
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import deque
from datetime import datetime, timezone
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

SOLVED = 195.0  # CartPole's classic bar: this average return over the last 100 episodes


@dataclasses.dataclass
class Args:
    replay: str = "ring"  # "ring" (in-process) or "server" (replay server subprocess)
    seed: int = 0
    run_dir: str = ""  # default runs/dqn_cartpole/<replay>-seed<seed>
    env_id: str = "CartPole-v1"
    total_steps: int = 150_000  # the cap; a run stops as soon as it is solved
    stop_when_solved: bool = True
    learning_rate: float = 5e-4
    buffer_size: int = 50_000  # transitions (the server counts rows: n + 1 per episode)
    gamma: float = 0.99
    target_update_every: int = 500  # steps between hard target-network copies
    batch_size: int = 64
    start_epsilon: float = 1.0
    end_epsilon: float = 0.05
    epsilon_decay_steps: int = 10_000
    learning_starts: int = 1_000
    train_every: int = 4  # env steps per gradient step
    hidden: int = 128
    prefetch: int = 2  # server: batches the sample stream runs ahead
    progress: bool = True


# ---------------------------------------------------------------- the two replays


class RingReplay:
    """Transitions in preallocated numpy arrays, oldest overwritten first. A transition can
    be sampled the moment it is added (the server sees one only once its episode ends)."""

    def __init__(self, capacity: int, obs_shape: tuple, seed: int):
        self.obs = np.zeros((capacity, *obs_shape), np.float32)
        self.next_obs = np.zeros((capacity, *obs_shape), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.dones = np.zeros(capacity, np.float32)
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.rng = np.random.default_rng(seed)

    def add(self, obs, action, reward, next_obs, terminated, truncated):
        i = self.pos
        self.obs[i], self.actions[i], self.rewards[i] = obs, action, reward
        self.next_obs[i], self.dones[i] = next_obs, terminated
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int):
        i = self.rng.integers(0, self.size, batch_size)
        return self.obs[i], self.actions[i], self.rewards[i], self.next_obs[i], self.dones[i]

    def close(self) -> dict:
        return {}


class ServerReplay:
    """The real replay server as a subprocess, through its client.

    Whole episodes go in, at episode end, through the client's background writer
    (`writer.insert` returns at once). An episode of n transitions is n + 1 rows: row t holds
    obs[t], action[t], reward[t] (the reward after action t) and terminated[t] (whether obs[t]
    is terminal); the last row holds the final obs with a dummy action and reward. Sampling
    windows of 2 rows that fit inside an episode (windows="inside") then draws transitions
    uniformly: s = row0.obs, a = row0.action, r = row0.reward, s' = row1.obs,
    done = row1.terminated. Unlike the ring, a transition can be sampled only once its
    episode has ended and been stored (early on, and for 500-step episodes, this lags).
    One sample stream stays open for the whole run: it runs `prefetch` batches ahead.
    """

    def __init__(self, capacity: int, seed: int, prefetch: int, log_path: Path):
        from replay_server.client import ReplayClient  # only this backend needs the client

        self.data_dir = Path(tempfile.mkdtemp(prefix="dqn-replay-"))
        # --no-fsync: acknowledged once written to the OS, not synced (fine for an example;
        # the default makes each insert durable against power loss). --stop-with-parent: it
        # stops by itself if this process dies without close().
        self.log = open(log_path, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "replay_server", "--data-dir", str(self.data_dir),
             "--capacity-steps", str(capacity), "--port", "0", "--seed", str(seed),
             "--no-fsync", "--stop-with-parent"],
            stdout=subprocess.PIPE, stderr=self.log, text=True)
        line = self.proc.stdout.readline()  # "replay server listening on HOST:PORT"
        if "listening on" not in line:
            self.proc.wait()
            raise RuntimeError(f"replay server did not start; see {log_path}")
        self.address = line.split()[-1]
        self.client = ReplayClient(self.address)
        self.client.wait_ready()
        self.writer = self.client.writer(max_queued=256, max_batch=64)
        self.prefetch = prefetch
        self.batches = None  # opened at the first sample: the server refuses an empty table
        self.rows = []

    def add(self, obs, action, reward, next_obs, terminated, truncated):
        self.rows.append((obs, action, reward, False))  # obs[t] is never terminal here
        if terminated or truncated:
            self.rows.append((next_obs, 0, 0.0, terminated))  # the final obs, dummy a and r
            obs_, actions, rewards, terms = zip(*self.rows)
            self.writer.insert({"obs": np.asarray(obs_, np.float32),
                                "action": np.asarray(actions, np.int64),
                                "reward": np.asarray(rewards, np.float32),
                                "terminated": np.asarray(terms, bool)})
            self.rows = []

    def sample(self, batch_size: int):
        if self.batches is None:
            self.writer.flush()  # every episode so far is stored: the table is not empty
            self.batches = self.client.sample(batch_size=batch_size, sequence_length=2,
                                              windows="inside", prefetch=self.prefetch)
        batch = next(self.batches)
        assert batch["valid"].all()  # inside windows of 2 always fit
        obs, action, reward, term = batch["obs"], batch["action"], batch["reward"], batch["terminated"]
        return obs[:, 0], action[:, 0], reward[:, 0], obs[:, 1], term[:, 1].astype(np.float32)

    def close(self) -> dict:
        if self.batches is not None:
            self.batches.close()
        self.writer.close()
        info = self.client.info()
        self.client.close()
        server_cpu_s = process_cpu_seconds(self.proc.pid)
        self.proc.terminate()  # SIGTERM: drain, snapshot, exit 0
        code = self.proc.wait(timeout=60)
        self.log.close()
        shutil.rmtree(self.data_dir, ignore_errors=True)
        return {"server_pid": self.proc.pid, "server_exit_code": code,
                "server_episodes_received": info["episodes_received"],
                "server_batches_sampled": info["batches_sampled"], "server_cpu_s": server_cpu_s}


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a process so far (Linux; None elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return round((int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), 2)


# ---------------------------------------------------------------- the agent


class QNetwork(nn.Module):
    def __init__(self, obs_dim: int, num_actions: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, num_actions))

    def forward(self, x):
        return self.net(x)


def epsilon_at(step: int, args: Args) -> float:
    fraction = min(1.0, step / args.epsilon_decay_steps)
    return args.start_epsilon + fraction * (args.end_epsilon - args.start_epsilon)


def train(args: Args) -> dict:
    run_dir = Path(args.run_dir or f"runs/dqn_cartpole/{args.replay}-seed{args.seed}")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")
    metrics = open(run_dir / "metrics.jsonl", "w")

    # Seeds everywhere: python, numpy (exploration), torch (init), the env, the replay.
    random.seed(args.seed)
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)

    env = gym.make(args.env_id)
    env.action_space.seed(args.seed)
    obs_dim, num_actions = env.observation_space.shape[0], env.action_space.n
    q_network = QNetwork(obs_dim, num_actions, args.hidden)
    target_network = QNetwork(obs_dim, num_actions, args.hidden)
    target_network.load_state_dict(q_network.state_dict())
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate)

    setup_start = time.perf_counter()
    if args.replay == "server":
        replay = ServerReplay(args.buffer_size, args.seed, args.prefetch, run_dir / "replay_server.log")
    elif args.replay == "ring":
        replay = RingReplay(args.buffer_size, env.observation_space.shape, args.seed)
    else:
        raise ValueError(f"--replay: {args.replay!r}; choose ring or server")
    setup_s = time.perf_counter() - setup_start

    add_s = sample_s = 0.0  # seconds inside replay calls (time.perf_counter)
    returns, solved_at, episode = deque(maxlen=100), None, 0
    obs, _ = env.reset(seed=args.seed)
    episode_return, episode_length = 0.0, 0
    bar = tqdm(total=args.total_steps, disable=not args.progress, unit="step", smoothing=0.05)
    start, cpu_start = time.perf_counter(), time.process_time()
    for step in range(args.total_steps):
        # Act: epsilon-greedy.
        epsilon = epsilon_at(step, args)
        if rng.random() < epsilon:
            action = int(rng.integers(num_actions))
        else:
            with torch.no_grad():
                action = int(q_network(torch.as_tensor(obs).unsqueeze(0)).argmax(1))
        next_obs, reward, terminated, truncated, _ = env.step(action)
        episode_return += reward
        episode_length += 1

        t = time.perf_counter()
        replay.add(obs, action, reward, next_obs, terminated, truncated)
        add_s += time.perf_counter() - t
        obs = next_obs

        if terminated or truncated:
            episode += 1
            returns.append(episode_return)
            average = sum(returns) / len(returns)
            elapsed = time.perf_counter() - start
            metrics.write(json.dumps({
                "step": step + 1, "episode": episode, "return": episode_return,
                "length": episode_length, "time": round(elapsed, 3),
                "avg100": round(average, 2), "epsilon": round(epsilon, 4),
                "replay_share": round((add_s + sample_s) / elapsed, 4)}) + "\n")
            if solved_at is None and len(returns) == 100 and average >= SOLVED:
                solved_at = step + 1
            bar.set_postfix(avg100=f"{average:.0f}", eps=f"{epsilon:.2f}",
                            replay=f"{100 * (add_s + sample_s) / elapsed:.1f}%", refresh=False)
            obs, _ = env.reset()
            episode_return, episode_length = 0.0, 0
            if solved_at is not None and args.stop_when_solved:
                bar.update(step + 1 - bar.n)
                break

        # Learn: one gradient step every `train_every` env steps, after `learning_starts`.
        if step >= args.learning_starts and step % args.train_every == 0:
            t = time.perf_counter()
            b_obs, b_actions, b_rewards, b_next_obs, b_dones = replay.sample(args.batch_size)
            sample_s += time.perf_counter() - t
            b_obs, b_next_obs = torch.tensor(b_obs), torch.tensor(b_next_obs)
            b_actions, b_rewards = torch.tensor(b_actions), torch.tensor(b_rewards)
            b_dones = torch.tensor(b_dones)
            with torch.no_grad():
                target_max = target_network(b_next_obs).max(dim=1).values
                td_target = b_rewards + args.gamma * target_max * (1 - b_dones)
            q_value = q_network(b_obs).gather(1, b_actions.unsqueeze(1)).squeeze(1)
            loss = F.mse_loss(q_value, td_target)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        if step >= args.learning_starts and step % args.target_update_every == 0:
            target_network.load_state_dict(q_network.state_dict())

        if step % 200 == 0:
            bar.update(step + 1 - bar.n)
    wall_s, cpu_s = time.perf_counter() - start, time.process_time() - cpu_start
    bar.close()
    env.close()
    metrics.close()
    teardown_start = time.perf_counter()
    extra = replay.close()
    summary = {
        "replay": args.replay, "seed": args.seed, "steps": step + 1, "episodes": episode,
        "solved": solved_at is not None, "steps_to_195": solved_at,
        "final_avg100": round(sum(returns) / max(1, len(returns)), 2),
        "wall_s": round(wall_s, 3), "us_per_step": round(1e6 * wall_s / (step + 1), 1),
        "agent_cpu_s": round(cpu_s, 2),  # this process, all its threads (the client's too)
        "setup_s": round(setup_s, 3), "teardown_s": round(time.perf_counter() - teardown_start, 3),
        "replay_add_s": round(add_s, 4), "replay_sample_s": round(sample_s, 4),
        "replay_share": round((add_s + sample_s) / wall_s, 5), **extra}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"{args.replay} seed {args.seed}: {summary['steps']} steps, {episode} episodes, "
          f"steps to {SOLVED:.0f}: {solved_at}, wall {wall_s:.1f} s; replay calls "
          f"{add_s + sample_s:.2f} s = {100 * summary['replay_share']:.1f} % of wall time "
          f"(add {add_s:.2f} s, sample {sample_s:.2f} s)", flush=True)
    return summary


# ---------------------------------------------------------------- the bench


def bench(seeds: list[int], args: Args, out: Path, results: Path) -> dict:
    """Runs both replays on the same seeds, one run at a time, alternating (so load drift
    hits both alike), each in its own process; prints a table and writes `out`."""
    load_before, code_before = os.getloadavg(), code_version()
    runs = []
    for seed in seeds:
        for backend in ("ring", "server"):
            run_dir = results / f"{backend}-seed{seed}"
            shutil.rmtree(run_dir, ignore_errors=True)
            subprocess.run([sys.executable, "-m", "examples.dqn_cartpole", "--replay", backend,
                            "--seed", str(seed), "--run-dir", str(run_dir), "--no-progress",
                            *as_flags(args)], check=True)
            summary = json.loads((run_dir / "summary.json").read_text())
            summary["load_after"] = os.getloadavg()[0]
            runs.append(summary)
            metrics = run_dir / "metrics.jsonl"  # committed gzipped, fixed mtime: reproducible
            with open(metrics, "rb") as src, gzip.GzipFile(metrics.with_suffix(".jsonl.gz"), "wb", mtime=0) as dst:
                shutil.copyfileobj(src, dst)
            metrics.unlink()
            (run_dir / "replay_server.log").unlink(missing_ok=True)
    table = {b: summarize([r for r in runs if r["replay"] == b]) for b in ("ring", "server")}
    ratio = table["server"]["replay_share_mean"] / table["ring"]["replay_share_mean"]
    per_step = table["server"]["us_per_step_median"] / table["ring"]["us_per_step_median"]
    result = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(["python -m examples.dqn_cartpole --bench --seeds",
                             ",".join(map(str, seeds)), *as_flags(args)]),
        "cpu_count": os.cpu_count(), "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(), "python": sys.version.split()[0],
        "torch": torch.__version__, "replay_server_code": code_before,
        "replay_server_code_changed_during_bench": code_version() != code_before,
        "settings": dataclasses.asdict(args),
        "backends": table, "server_share_over_ring_share": round(ratio, 2),
        # What the calls' share leaves out: the server's CPU and the client's threads share
        # the machine with the agent, so every step is slower, not just the replay calls.
        "server_us_per_step_over_ring": round(per_step, 3),
        "target_server_share": 0.10,
        "target_met": table["server"]["replay_share_mean"] <= 0.10, "runs": runs}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print_table(result)
    return result


def code_version() -> dict:
    """Which replay server ran: the git commit, and a hash of replay_server/*.py as run (the
    working tree may differ from the commit)."""
    import hashlib
    import replay_server
    package = Path(replay_server.__file__).parent
    digest = hashlib.sha256()
    for path in sorted(package.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    def git(*command):
        try:
            return subprocess.run(["git", *command], cwd=package, capture_output=True, text=True,
                                  timeout=10).stdout.strip() or None
        except OSError:
            return None
    return {"commit": git("rev-parse", "HEAD"), "sha256_of_py_files": digest.hexdigest()[:16],
            "uncommitted_changes": bool(git("status", "--porcelain", "--", "."))}


def summarize(runs: list[dict]) -> dict:
    shares = [r["replay_share"] for r in runs]
    solved = [r["steps_to_195"] for r in runs if r["solved"]]
    summary = {
        "seeds": len(runs), "solved": len(solved),
        "steps_to_195_median": statistics.median(solved) if solved else None,
        "wall_s_median": statistics.median(r["wall_s"] for r in runs),
        "wall_s_total": round(sum(r["wall_s"] for r in runs), 1),
        "us_per_step_median": statistics.median(r["us_per_step"] for r in runs),
        "replay_share_mean": round(statistics.mean(shares), 5),
        "replay_share_min": min(shares), "replay_share_max": max(shares),
        "replay_add_s_total": round(sum(r["replay_add_s"] for r in runs), 3),
        "replay_sample_s_total": round(sum(r["replay_sample_s"] for r in runs), 3),
        "agent_cpu_s_total": round(sum(r["agent_cpu_s"] for r in runs), 2)}
    if all(r.get("server_cpu_s") is not None for r in runs):
        summary["server_cpu_s_total"] = round(sum(r["server_cpu_s"] for r in runs), 2)
        summary["server_cpu_ms_per_batch"] = round(
            1e3 * summary["server_cpu_s_total"] / sum(r["server_batches_sampled"] for r in runs), 3)
    return summary


def permutation_p(a: list[float], b: list[float], resamples: int = 20_000) -> float:
    """Two-sided permutation test of the difference in means (seeded; the exact test
    enumerates only C(10, 5) = 252 splits, so resampling is plenty)."""
    rng = np.random.default_rng(0)
    pooled, observed = np.array(a + b), abs(np.mean(a) - np.mean(b))
    diffs = [abs(np.mean(x[:len(a)]) - np.mean(x[len(a):]))
             for x in (rng.permutation(pooled) for _ in range(resamples))]
    return (1 + sum(d >= observed - 1e-12 for d in diffs)) / (1 + resamples)


def print_table(result: dict) -> None:
    print(f"\nDQN {Args.env_id}, {result['cpu_count']} CPUs, load average "
          f"{result['loadavg_before'][0]:.2f} before, {result['loadavg_after'][0]:.2f} after")
    print("| replay | seeds | reached 195 | steps to 195 (median) | wall s (median) | us/step (median) "
          "| replay share mean [min, max] |")
    print("|---|---|---|---|---|---|---|")
    for name, t in result["backends"].items():
        print(f"| {name} | {t['seeds']} | {t['solved']} | {t['steps_to_195_median']} | "
              f"{t['wall_s_median']:.1f} | {t['us_per_step_median']:.0f} | "
              f"{100 * t['replay_share_mean']:.1f} % [{100 * t['replay_share_min']:.1f}, "
              f"{100 * t['replay_share_max']:.1f}] |")
    per = {b: [r for r in result["runs"] if r["replay"] == b] for b in ("server", "ring")}
    for key in ("replay_share", "us_per_step", "steps_to_195"):
        values = {b: [r[key] for r in runs if r[key] is not None] for b, runs in per.items()}
        print(f"server vs ring {key}: permutation p = "
              f"{permutation_p(values['server'], values['ring']):.4f} "
              f"(n = {len(values['server'])} + {len(values['ring'])})")
    print(f"server share / ring share: {result['server_share_over_ring_share']:.1f}x; "
          f"target server share <= 10 %: {'met' if result['target_met'] else 'MISSED'}; "
          f"wall time per step, server / ring: {result['server_us_per_step_over_ring']:.2f}x; "
          f"server CPU {result['backends']['server']['server_cpu_ms_per_batch']:.2f} ms per batch")


def parse_seeds(text: str) -> list[int]:
    """"0-4" or "0,2,5"."""
    if "-" in text:
        first, last = text.split("-")
        return list(range(int(first), int(last) + 1))
    return [int(s) for s in text.split(",")]


def parse_args(argv: list[str] | None = None) -> tuple[Args, argparse.Namespace]:
    """Every Args field is a flag (--total-steps 3000, --no-progress, ...), plus the bench's."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for field in dataclasses.fields(Args):
        flag = "--" + field.name.replace("_", "-")
        if field.type is bool:
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=field.default)
        else:
            p.add_argument(flag, type=field.type, default=field.default,
                           choices=("ring", "server") if field.name == "replay" else None)
    p.add_argument("--bench", action="store_true", help="run both replays on --seeds")
    p.add_argument("--show", type=Path, metavar="JSON",
                   help="print a bench's table (and permutation tests) from its JSON")
    p.add_argument("--seeds", default="0-4", help='seeds for --bench: "0-4" or "0,2,5"')
    p.add_argument("--bench-out", type=Path, default=Path("docs/bench/dqn_cartpole.json"))
    p.add_argument("--results", type=Path, default=Path("docs/results/dqn_cartpole"))
    ns = p.parse_args(argv)
    args = Args(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(Args)})
    return args, ns


def as_flags(args: Args) -> list[str]:
    """The flags that give `args`' settings that differ from the defaults (replay, seed and
    run_dir aside): what the bench passes on to each run."""
    flags = []
    for field in dataclasses.fields(Args):
        value = getattr(args, field.name)
        if field.name in ("replay", "seed", "run_dir") or value == field.default:
            continue
        name = field.name.replace("_", "-")
        flags += [f"--{name}" if value else f"--no-{name}"] if field.type is bool else [f"--{name}", str(value)]
    return flags


if __name__ == "__main__":
    args, options = parse_args()
    if options.show:
        print_table(json.loads(options.show.read_text()))
    elif options.bench:
        bench(parse_seeds(options.seeds), args, options.bench_out, options.results)
    else:
        train(args)
