"""`cdreamer retention`: how each admission rule's replay buffer composition evolves over a task
sequence.

Episodes of each task in turn, from a uniformly random policy with fixed seeds, are collected once
and fed in the same order to one real replay server process per admission rule, all with the same
step capacity. After every K inserted env steps the server's own count of stored steps per task is
recorded (GetInfo grouped by the 'task' metadata: the figure of a training run's `replay`
records). Nothing learns here: what a buffer keeps depends only on its admission rule and the data
offered, so random-policy data shows each rule's retention without the cost of training (a trained
agent's episodes would differ in length and content, which matters to coverage).

Stored steps are the server's rows: one per env step plus each episode's first observation. The x
axis counts inserted env steps (transitions), as a run's schedule does.

    python -m cdreamer.retention --out docs/results/retention  # defaults: 4 Minigrid tasks x
    # 50k env steps, capacity 50k; ~5.5 min on 2 cores shared with a training run

Writes to --out: composition.png (per rule, each task's share of stored steps over time, task
boundaries dashed), retention.json (config, series, final shares, reservoir's expected spread)
and retention.md (the final shares and the command).
"""

import argparse
import json
import math
import shlex
import sys
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from actors.envs import OBS_MODES, TASK_SEQUENCES, collect, make_env, sequence_spec  # noqa: E402
from replay_server.admission import ADMISSIONS  # noqa: E402
from replay_server.client import ReplayClient  # noqa: E402
from replay_server.process import launch, wait_listening  # noqa: E402

DEFAULT_TASKS = ["MiniGrid-Empty-Random-5x5-v0", "MiniGrid-DoorKey-5x5-v0",
                 "MiniGrid-LavaGapS5-v0", "MiniGrid-Unlock-v0"]
STRATEGIES = ["fifo", "random-evict", "reservoir", "coverage"]
INSERT_BATCH = 64  # episodes per insert call; admission still sees them one at a time


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cdreamer retention", description="Replay buffer composition "
                                "over a task sequence for each admission rule (random policy).")
    p.add_argument("--tasks", nargs="+", default=DEFAULT_TASKS,
                   help=f"distinct task ids in order, or one of {sorted(TASK_SEQUENCES)}")
    p.add_argument("--steps-per-task", type=int, default=50_000, help="env steps of each task")
    p.add_argument("--capacity-steps", type=int, help="buffer capacity (default: steps per task)")
    p.add_argument("--record-every", type=int, help="env steps between records (default: 1/25 task)")
    p.add_argument("--strategies", default=",".join(STRATEGIES),
                   help="comma-separated admission rules (random_evict = random-evict)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--obs-mode", default="symbolic", choices=OBS_MODES)
    p.add_argument("--time-limit", type=int, default=100, help="env steps per episode at most")
    p.add_argument("--out", type=Path, default=Path("retention"))
    return p


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    if len(args.tasks) == 1 and args.tasks[0] in TASK_SEQUENCES:
        args.tasks = TASK_SEQUENCES[args.tasks[0]]
    if len(args.tasks) < 2 or len(set(args.tasks)) != len(args.tasks):
        parser.error(f"--tasks: need two or more distinct tasks, got {args.tasks}")
    if args.capacity_steps is None:
        args.capacity_steps = args.steps_per_task
    if args.record_every is None:
        args.record_every = max(1, args.steps_per_task // 25)
    for flag in ("steps_per_task", "capacity_steps", "record_every", "time_limit"):
        if getattr(args, flag) <= 0:
            parser.error(f"--{flag.replace('_', '-')}: must be positive, got {getattr(args, flag)}")
    if args.seed < 0:
        parser.error(f"--seed: must be >= 0, got {args.seed}")
    args.strategies = [s.strip().replace("_", "-") for s in args.strategies.split(",")]
    unknown = [s for s in args.strategies if s not in ADMISSIONS]
    if unknown or len(set(args.strategies)) != len(args.strategies):
        parser.error(f"--strategies: {unknown or 'repeated names'} in {args.strategies}; "
                     f"choose distinct ones from {sorted(ADMISSIONS)}")
    try:
        args.action_dim = sequence_spec(args.tasks, args.obs_mode).action_dim
    except ValueError as e:
        parser.error(f"--tasks: {str(e).removeprefix('run.tasks: ')}")
    return args


def collect_sequence(args) -> list[tuple[str, dict]]:
    """(task, episode) in sequence order: each task's episodes until it has steps_per_task env
    steps (the episode that crosses the budget finishes, as an actor's would)."""
    episodes = []
    with tqdm(total=len(args.tasks) * args.steps_per_task, unit="step",
              desc="collect (random policy)") as bar:
        for i, task in enumerate(args.tasks):
            env = make_env(task, args.obs_mode, args.time_limit, action_dim=args.action_dim)
            rng = np.random.default_rng([args.seed, i])
            done = 0
            while done < args.steps_per_task:
                episode = collect(env, lambda _: int(rng.integers(args.action_dim)),
                                  seed=int(rng.integers(2**31)))
                episodes.append((task, episode))
                steps = len(episode["is_first"]) - 1
                bar.update(min(steps, args.steps_per_task - done))
                done += steps
            env.close()
    return episodes


def _chunks(episodes, record_every: int):
    """Insert calls: (episodes, env steps inserted after it, whether a record is due)."""
    chunk, inserted, next_record = [], 0, record_every
    for i, item in enumerate(episodes):
        chunk.append(item)
        inserted += len(item[1]["is_first"]) - 1
        due = inserted >= next_record or i == len(episodes) - 1
        if due or len(chunk) == INSERT_BATCH:
            yield chunk, inserted, due
            chunk = []
        if due:
            next_record = (inserted // record_every + 1) * record_every


def feed(strategy: str, episodes, args) -> list[dict]:
    """Feeds every episode to a fresh server with this admission; its composition records."""
    series = []
    with tempfile.TemporaryDirectory(prefix="retention-") as tmp:
        log_path = Path(tmp) / "server.log"
        with open(log_path, "w") as log:  # a file, not a pipe nobody reads: it cannot fill up
            proc = launch(Path(tmp) / "replay", "--capacity-steps", str(args.capacity_steps),
                          "--admission", strategy, "--seed", str(args.seed), "--no-fsync",
                          stderr=log, new_session=True)
        try:
            try:
                address = wait_listening(proc)
            except (RuntimeError, TimeoutError) as e:
                raise RuntimeError(f"{strategy}: {e}\n{log_path.read_text()}") from None
            total = sum(len(ep["is_first"]) - 1 for _, ep in episodes)
            with ReplayClient(address) as client, \
                    tqdm(total=total, unit="step", desc=f"feed {strategy}") as bar:
                client.wait_ready()
                for chunk, inserted, due in _chunks(episodes, args.record_every):
                    client.insert([ep for _, ep in chunk], metadata=[{"task": t} for t, _ in chunk])
                    bar.update(inserted - bar.n)
                    if due:
                        info = client.info(group_by="task")
                        series.append({"env_step": inserted, "steps_by_task": info["steps_by_group"],
                                       "episodes_by_task": info["episodes_by_group"]})
        finally:
            proc.terminate()
            proc.wait(30)
    return series


def shares(steps_by_task: dict[str, int], tasks: list[str]) -> dict[str, float]:
    total = sum(steps_by_task.values()) or 1
    return {t: steps_by_task.get(t, 0) / total for t in tasks}


def reservoir_spread(episodes, tasks: list[str], capacity: int) -> dict[str, dict]:
    """Reservoir's expected final share of stored steps per task, and its std.

    Reservoir keeps each offered episode with the same probability q = capacity / offered steps,
    whatever its task or length. So task i's stored steps S_i = sum_e I_e L_e (I_e ~
    Bernoulli(q), L_e the episode's rows) have mean q R_i (R_i its offered rows) and variance
    V_i = q (1 - q) sum_e L_e^2. The total stored is pinned near the capacity; conditioning S_i
    on the total (Gaussian) leaves V_i (1 - V_i / sum_j V_j). For equal-length episodes this is
    the multivariate hypergeometric p (1 - p) (1 - q) / n of an n-episode sample.
    """
    rows = {t: np.array([len(ep["is_first"]) for task, ep in episodes if task == t]) for t in tasks}
    offered = sum(r.sum() for r in rows.values())
    q = min(1.0, capacity / offered)
    var = {t: q * (1 - q) * float((r.astype(float) ** 2).sum()) for t, r in rows.items()}
    total_var = sum(var.values())
    return {t: {"share": float(rows[t].sum() / offered),
                "std": math.sqrt(var[t] * (1 - var[t] / total_var)) / (q * offered)
                if total_var else 0.0} for t in tasks}


def _short(task: str) -> str:
    return task.removeprefix("MiniGrid-").removeprefix("MiniHack-")


def plot_composition(result: dict, path: Path) -> Path:
    """One panel per rule: stacked share of stored steps per task; task starts dashed.
    (plots.replay_composition draws one method's runs on a figure of its own, from training
    records; and importing cdreamer.plots pulls in rliable, seconds of start-up.)"""
    tasks, runs = result["config"]["tasks"], result["strategies"]
    fig, axes = plt.subplots(1, len(runs), figsize=(3.4 * len(runs), 3.3), squeeze=False,
                             sharey=True)
    for ax, (name, run) in zip(axes[0], runs.items(), strict=True):
        steps = [r["env_step"] for r in run["series"]]
        by_task = [shares(r["steps_by_task"], tasks) for r in run["series"]]
        ax.stackplot(steps, [[s[t] for s in by_task] for t in tasks], alpha=0.85,
                     labels=[_short(t) for t in tasks])
        for start in result["task_starts"][1:]:
            ax.axvline(start, color="k", lw=0.8, ls="--")
        ax.set(xlim=(0, steps[-1]), ylim=(0, 1), title=name, xlabel="inserted env steps")
    axes[0][0].set_ylabel("share of stored steps")
    axes[0][-1].legend(loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize=8, frameon=False)
    c = result["config"]
    fig.suptitle(f"Replay composition, capacity {c['capacity_steps']} steps, "
                 f"{c['steps_per_task']} env steps per task (random policy, seed {c['seed']})",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def markdown(result: dict) -> str:
    tasks, c = result["config"]["tasks"], result["config"]
    target = 100 / len(tasks)
    lines = ["# Retention analysis", "",
             f"Final share of stored steps per task, capacity {c['capacity_steps']} steps, "
             f"{c['steps_per_task']} env steps per task, random policy, seed {c['seed']}. Nothing "
             "learns, so the composition depends only on the admission rule and the data offered. "
             "Reservoir keeps each offered episode with the same probability, so its expected "
             "share is the task's share of offered steps; the last row's std follows from the "
             "episode lengths (`reservoir_spread`).", "",
             "| strategy | " + " | ".join(_short(t) for t in tasks) + " | stored episodes |",
             "|---" * (len(tasks) + 2) + "|"]
    for name, run in result["strategies"].items():
        cells = [f"{100 * run['final_shares'][t]:.1f} %" for t in tasks]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {run['final_episodes']} |")
    expected = result["reservoir_expected"]
    lines.append("| reservoir, expected (+- 1 std) | " + " | ".join(
        f"{100 * expected[t]['share']:.1f} +- {100 * expected[t]['std']:.1f} %" for t in tasks) + " | |")
    if "reservoir" in result["strategies"]:
        worst = max(abs(100 * s - target) for s in result["strategies"]["reservoir"]["final_shares"].values())
        lines += ["", f"Reservoir's largest deviation from {target:.0f} %: {worst:.1f} points "
                  f"({'within' if worst <= 5 else 'outside'} +- 5)."]
    lines += ["", "Offered: " + ", ".join(f"{_short(t)} {o['episodes']} episodes of "
                                          f"{o['env_steps'] / o['episodes']:.0f} env steps on average"
                                          for t, o in result["offered"].items()) + ".",
              "", "![composition](composition.png)", "", "```", result["command"], "```", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    command = "python -m cdreamer.retention " + shlex.join(
        argv if argv is not None else sys.argv[1:])
    episodes = collect_sequence(args)
    offered, task_starts, inserted = {}, [], 0
    for task in args.tasks:
        task_starts.append(inserted)
        lengths = [len(ep["is_first"]) for t, ep in episodes if t == task]
        offered[task] = {"episodes": len(lengths), "steps": sum(lengths),
                         "env_steps": sum(lengths) - len(lengths)}
        inserted += offered[task]["env_steps"]
    runs = {}
    for strategy in args.strategies:
        start = time.monotonic()
        series = feed(strategy, episodes, args)
        final = series[-1]
        runs[strategy] = {"seconds": round(time.monotonic() - start, 1),
                          "final_shares": shares(final["steps_by_task"], args.tasks),
                          "final_episodes": sum(final["episodes_by_task"].values()),
                          "series": series}
    config = {k: getattr(args, k) for k in ("tasks", "steps_per_task", "capacity_steps",
                                            "record_every", "strategies", "seed", "obs_mode",
                                            "time_limit")}
    result = {"config": config, "command": command, "task_starts": task_starts,
              "offered": offered, "reservoir_expected": reservoir_spread(episodes, args.tasks,
                                                                         args.capacity_steps),
              "strategies": runs}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "retention.json").write_text(json.dumps(result, indent=1) + "\n")
    plot_composition(result, args.out / "composition.png")
    (args.out / "retention.md").write_text(markdown(result))
    print(markdown(result).split("\n![")[0])


if __name__ == "__main__":
    main()
