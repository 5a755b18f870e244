"""Does the world model learn to draw a task's goal, and how fast? `python
scripts/goal_world_model.py --out FILE [--task T] [--time-limit N] [--preset P...]
[--set key=value...] [--updates N] [--every N] [--episodes N] [--seed S]`; `--table FILE...`
prints saved results side by side instead.

The whole world model of a preset (encoder, RSSM with its KL, decoder, reward and continue
heads; its optimiser, batch and loss settings, `--set` overrides applied), trained alone, with
no actor-critic, on random-action episodes of one task (symbolic observations) laid end to end:
each batch is `batch_size` windows of `batch_length` steps, `is_first` marking the episodes'
starts. Every `--every` updates, on 40 held-out random episodes (other env seeds): the world
model's losses and, per value of the grid's first channel, the fraction of cells the
posterior's reconstruction draws right (`cdreamer probe`'s figure), MiniHack's goal '>'
beside. Minutes a setting on a CPU, against the hour of a whole run: the check to make first
(issue 19: in MiniHack's random rooms the RSSM did not draw the goal within 7k updates).
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from actors.envs import collect, make_env, sequence_spec
from cdreamer.probe import _name, grid_decoding, world_model_losses
from learner.agent import Agent, sequence_starts
from learner.config import load

HELD_OUT, GOAL = 40, ord(">")
HEADER = "| updates | minutes | recon_loss | kl | goal '>' drawn | worst decoded |\n|---|---|---|---|---|---|"


def episodes(task: str, time_limit: int, count: int, seed: int) -> list[dict[str, np.ndarray]]:
    action_dim = sequence_spec([task], "symbolic").action_dim
    env, rng = make_env(task, "symbolic", time_limit, action_dim=action_dim), np.random.default_rng(seed)
    try:
        return [collect(env, lambda _: int(rng.integers(action_dim)), seed=seed * 10**5 + i)
                for i in range(count)]
    finally:
        env.close()


def stream(eps: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    """The episodes' fields end to end, [N, ...]."""
    return {k: torch.as_tensor(np.concatenate([e[k] for e in eps])) for k in eps[0] if k != "is_last"}


def train(args: argparse.Namespace) -> list[dict]:
    config = load(args.preset, args.overrides)
    torch.manual_seed(args.seed)
    spec = sequence_spec([args.task], "symbolic")
    agent = Agent(spec.obs_shape, spec.obs_dtype, spec.action_dim, config)
    wm = agent.world_model
    data = stream(episodes(args.task, args.time_limit, args.episodes, args.seed))
    held = episodes(args.task, args.time_limit, HELD_OUT, args.seed + 1)
    b, t = config.batch_size, config.batch_length
    if len(data["reward"]) <= t:
        raise ValueError(f"--episodes: {args.episodes} episodes hold {len(data['reward'])} steps, "
                         f"fewer than a batch_length of {t}")
    rng, rows, start = np.random.default_rng(args.seed), [], time.time()
    for step in tqdm(range(1, args.updates + 1), desc=" ".join(args.overrides) or "preset",
                     unit="update", mininterval=30):
        at = rng.integers(0, len(data["reward"]) - t, b)[:, None] + np.arange(t)
        loss, _, _ = wm.loss(sequence_starts({k: v[at] for k, v in data.items()}))
        agent._step(("world_model", loss, wm))  # the agent's own clip, decay and Adam step
        if step % args.every == 0:
            wm.eval()
            decoded = grid_decoding(agent, held)
            rows.append({"updates": step, "seconds": time.time() - start, **world_model_losses(agent, held),
                         "goal_decoded": decoded.get(GOAL, [0, None])[1], "decoded": decoded})
            tqdm.write(line(rows[-1]))
            wm.train()
    return rows


def line(row: dict) -> str:
    """A markdown table row of one measurement."""
    worst = sorted(row["decoded"].items(), key=lambda kv: kv[1][1])[:3]
    goal = "-" if row["goal_decoded"] is None else f"{row['goal_decoded']:.2f}"
    return (f"| {row['updates']} | {row['seconds'] / 60:.1f} | {row['recon_loss']:.2f} | {row['kl']:.2f} | "
            f"{goal} | " + ", ".join(f"{_name(v)} {a:.2f}" for v, (_, a) in worst) + " |")


def table(paths: list[Path]) -> str:
    """Markdown: one line per saved result, reconstruction loss / goal drawn at each measurement."""
    reports = [json.loads(p.read_text()) for p in paths]
    updates = sorted({r["updates"] for report in reports for r in report["rows"]})
    lines = ["| task | presets | overrides | " + " | ".join(map(str, updates)) + " |",
             "|---|---|---|" + "---|" * len(updates)]
    for report in reports:
        at = {r["updates"]: r for r in report["rows"]}
        cells = [f"{at[u]['recon_loss']:.2f} / " + ("-" if at[u]["goal_decoded"] is None else f"{at[u]['goal_decoded']:.2f}")
                 if u in at else "" for u in updates]
        lines.append(f"| {report['task']} | {' '.join(report['presets'])} | {' '.join(report['overrides']) or '-'} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--table", nargs="+", type=Path, metavar="FILE", help="print saved results")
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
        except (OSError, ValueError, KeyError, TypeError) as e:
            parser.error(f"--table: not a saved result ({e})")
        return
    if args.out is None:
        parser.error("--out: required unless --table is given")
    for flag, value in (("--time-limit", args.time_limit), ("--every", args.every), ("--episodes", args.episodes)):
        if value < 1:
            parser.error(f"{flag}: must be at least 1, got {value}")
    if args.updates < args.every or args.updates % args.every:
        parser.error(f"--updates: a positive multiple of --every ({args.every}), got {args.updates}")
    if args.seed < 0:
        parser.error(f"--seed: must be >= 0, got {args.seed}")
    torch.set_num_threads(1)
    try:
        if sequence_spec([args.task], "symbolic").obs_values is None:
            parser.error(f"--task: {args.task}'s symbolic observations are not a grid; nothing to decode")
        rows = train(args)
    except ValueError as e:  # a config, override or task the loaders reject: they name it
        parser.error(str(e))
    args.out.write_text(json.dumps({"task": args.task, "time_limit": args.time_limit, "episodes": args.episodes,
                                    "held_out": HELD_OUT, "seed": args.seed, "presets": args.preset,
                                    "overrides": args.overrides, "rows": rows}, indent=1))
    print(HEADER + "\n" + "\n".join(line(r) for r in rows) + f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
