"""Does the world model learn to draw a task's goal, and how fast? `python
scripts/goal_world_model.py --out FILE [--task T] [--time-limit N] [--preset P...]
[--set key=value...] [--updates N] [--every N] [--episodes N] [--seed S]`; `--table FILE...`
prints saved results side by side instead.

The whole world model of a preset (encoder, RSSM with its KL, decoder, reward and continue
heads; its optimiser, batch and loss settings, `--set` overrides of `model.*`, `world_model.*`,
`batch_size` and `batch_length` applied), trained alone, with no actor-critic, on random-action
episodes of one task (symbolic observations) laid end to end: each batch is `batch_size` windows
of `batch_length` steps, `is_first` marking the windows' and the episodes' starts (the replay
server instead samples windows inside one episode). Every `--every` updates, on 40 held-out
random episodes (env seeds from 10**9 up, never a training one): the world model's losses and,
per value of the grid's first channel, the fraction of cells the posterior's reconstruction
draws right (`cdreamer probe`'s figure), MiniHack's goal '>' beside ("-" where no cell holds
it, as in Minigrid). Minutes a setting on a CPU, against the hour of a whole run: the check to
make first (issue 19: in MiniHack's random rooms the RSSM did not draw the goal in 7k updates).
Memory: the episodes' steps, about 200 bytes each for MiniHack's 9 x 9 x 2 crops.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from actors.envs import SequenceSpec, collect, make_env, sequence_spec
from cdreamer.probe import grid_decoding, world_model_losses, worst_decoded
from learner.agent import Agent, sequence_starts
from learner.config import load

HELD_OUT, HELD_OUT_SEED = 40, 10**9
MAX_EPISODES, MAX_SEED = 10**5, 999  # training env seeds seed * MAX_EPISODES + i stay below HELD_OUT_SEED
SETTABLE = ("model.", "world_model.", "batch_size", "batch_length")  # what this script uses
GOAL = ord(">")


def episodes(task: str, spec: SequenceSpec, time_limit: int, seeds: range) -> list[dict[str, np.ndarray]]:
    env, rng = make_env(task, "symbolic", time_limit, action_dim=spec.action_dim), np.random.default_rng(seeds[0])
    try:
        return [collect(env, lambda _: int(rng.integers(spec.action_dim)), seed=s)
                for s in tqdm(seeds, desc="random episodes", unit="episode", mininterval=10)]
    finally:
        env.close()


def stream(eps: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    """The episodes' fields end to end, [N, ...]."""
    return {k: torch.as_tensor(np.concatenate([e[k] for e in eps])) for k in eps[0] if k != "is_last"}


def measure(agent: Agent, held: list[dict[str, np.ndarray]]) -> dict:
    """The losses and decoding on the held-out episodes; their posterior samples draw from a
    forked RNG, so how often one measures does not change the training."""
    with torch.random.fork_rng():
        decoded = grid_decoding(agent, held)
        return {**world_model_losses(agent, held), "goal_decoded": decoded.get(GOAL, [0, None])[1],
                "decoded": decoded}


def train(agent: Agent, data: dict[str, torch.Tensor], held: list[dict[str, np.ndarray]],
          args: argparse.Namespace) -> list[dict]:
    b, t = agent.config.batch_size, agent.config.batch_length
    rng, rows, start = np.random.default_rng(args.seed), [], time.time()
    for step in tqdm(range(1, args.updates + 1), desc=" ".join(args.overrides) or "preset",
                     unit="update", mininterval=30):
        at = rng.integers(0, len(data["reward"]) - t + 1, b)[:, None] + np.arange(t)
        agent.world_model_step(sequence_starts({k: v[at] for k, v in data.items()}))
        agent.updates += 1
        if step % args.every == 0:
            rows.append({"updates": step, "seconds": time.time() - start, **measure(agent, held)})
            tqdm.write(line(rows[-1]))
    return rows


def line(row: dict) -> str:
    """A markdown table row of one measurement."""
    goal = "-" if row["goal_decoded"] is None else f"{row['goal_decoded']:.2f}"
    return (f"| {row['updates']} | {row['seconds'] / 60:.1f} | {row['recon_loss']:.2f} | {row['kl']:.2f} | "
            f"{goal} | {worst_decoded(row['decoded'])} |")


def table(paths: list[Path]) -> str:
    """Markdown: one line per saved result, its updates per second (measurements included) and
    reconstruction loss / goal drawn at each measurement. ValueError naming a file that is not
    a saved result."""
    reports = []
    for path in paths:
        try:
            report = json.loads(path.read_text())
            last = report["rows"][-1]
            reports.append((report["task"], " ".join(report["presets"]), " ".join(report["overrides"]) or "-",
                            f"{last['updates'] / last['seconds']:.1f}",
                            {int(r["updates"]): (float(r["recon_loss"]), r["goal_decoded"]) for r in report["rows"]}))
        except (OSError, ValueError, KeyError, TypeError, IndexError, ZeroDivisionError, RecursionError) as e:
            raise ValueError(f"{path}: not a saved result ({type(e).__name__}: {e})") from None
    updates = sorted({u for *_, at in reports for u in at})
    lines = ["| task | presets | overrides | updates/s | " + " | ".join(map(str, updates)) + " |",
             "|---|---|---|---|" + "---|" * len(updates)]
    for task, presets, overrides, rate, at in reports:
        cells = [f"{at[u][0]:.2f} / " + ("-" if at[u][1] is None else f"{at[u][1]:.2f}") if u in at else ""
                 for u in updates]
        lines.append(f"| {task} | {presets} | {overrides} | {rate} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--out", type=Path, help="train, and write the measurements here as JSON")
    what.add_argument("--table", nargs="+", type=Path, metavar="FILE", help="print saved results")
    parser.add_argument("--task", default="MiniHack-Room-Random-5x5-v0")
    parser.add_argument("--time-limit", type=int, default=20)
    parser.add_argument("--preset", nargs="+", default=["minihack4-cpu"])
    parser.add_argument("--set", nargs="*", default=[], dest="overrides", metavar="KEY=VALUE")
    parser.add_argument("--updates", type=int, default=3000)
    parser.add_argument("--every", type=int, default=500, help="updates between measurements")
    parser.add_argument("--episodes", type=int, default=1000, help="random training episodes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.table:
        try:
            print(table(args.table) + "\n(reconstruction loss, nats per step / fraction of goal cells drawn as '>', after updates)")
        except ValueError as e:
            parser.error(f"--table: {e}")
        return
    for flag, value, least, most in (("--time-limit", args.time_limit, 1, None), ("--every", args.every, 1, None),
                                     ("--episodes", args.episodes, 1, MAX_EPISODES), ("--seed", args.seed, 0, MAX_SEED)):
        if value < least or (most is not None and value > most):
            parser.error(f"{flag}: must be in [{least}, {most or 'inf'}], got {value}")
    if args.updates < args.every or args.updates % args.every:
        parser.error(f"--updates: a positive multiple of --every ({args.every}), got {args.updates}")
    if not args.out.parent.is_dir() or args.out.is_dir():
        parser.error(f"--out: {args.out} is not a file in an existing directory")
    for text in args.overrides:
        key = text.split("=", 1)[0]
        if not key.startswith(SETTABLE):
            parser.error(f"--set {key}: not used by this script (it uses {', '.join(SETTABLE)})")
    torch.set_num_threads(1)
    try:
        config = load(args.preset, args.overrides)
    except ValueError as e:
        parser.error(str(e))
    try:
        spec = sequence_spec([args.task], "symbolic")
    except ValueError as e:
        parser.error(f"--task: {e}")
    if spec.obs_values is None:
        parser.error(f"--task: {args.task}'s symbolic observations are not a grid; nothing to decode")
    torch.manual_seed(args.seed)
    agent = Agent(spec.obs_shape, spec.obs_dtype, spec.action_dim, config)
    first = args.seed * MAX_EPISODES
    data = stream(episodes(args.task, spec, args.time_limit, range(first, first + args.episodes)))
    if len(data["reward"]) < config.batch_length:
        parser.error(f"--episodes: {args.episodes} episodes hold {len(data['reward'])} steps, fewer than "
                     f"a batch_length of {config.batch_length}")
    first = HELD_OUT_SEED + args.seed * HELD_OUT
    held = episodes(args.task, spec, args.time_limit, range(first, first + HELD_OUT))
    rows = train(agent, data, held, args)
    args.out.write_text(json.dumps({"task": args.task, "time_limit": args.time_limit, "episodes": args.episodes,
                                    "held_out": HELD_OUT, "seed": args.seed, "presets": args.preset,
                                    "overrides": args.overrides, "rows": rows}, indent=1))
    print("| updates | minutes | recon_loss | kl | goal '>' drawn | worst decoded (accuracy of cells) |\n"
          "|---|---|---|---|---|---|\n" + "\n".join(line(r) for r in rows) + f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
