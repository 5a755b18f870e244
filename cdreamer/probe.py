"""`cdreamer probe RUN_DIR... [--episodes N] [--out FILE]`: how well each run's world model
still predicts each task of its sequence.

Every run's newest checkpoint is scored on the same episodes: N per task, uniform random
actions, fixed env seeds (none a training or evaluation seed), so the figures compare models,
not data; the table gives each loss also as a multiple of the lowest any probed run reached on
that task. A replay rule that drops a task's episodes shows here as that task's losses rising,
whether or not its greedy success has fallen yet.

Where some probe episodes reach the goal (they end terminal with a positive reward), three more
columns say whether the model can *imagine* reaching it, which the actor-critic needs: at those
goal steps the KL from prior to posterior, the reward the reward head gives the posterior, and
the mean reward it gives the prior's states one step on from the posterior before the goal, with
the recorded action (GOAL_SAMPLES samples). A posterior that sees the reward while the prior's
states do not means imagination never meets it (issue 19: MiniHack's blank end-of-game screen).

For grid observations the last column names the values of the grid's first channel (Minigrid's
object, MiniHack's character) that the posterior's reconstruction gets wrong most often: a
goal the model never draws is a goal it cannot predict reaching.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from actors.envs import collect, make_env, sequence_spec
from actors.schedule import expand_tasks
from cdreamer.run import run_config
from learner.agent import Agent
from learner.config import Config
from learner.nets import GridDecoder
from learner.maths import categorical_kl

PROBE_SEED_OFFSET = 2 * 10**6  # beside the evaluator's 10**6 offset: never a seed of either
LOSSES = ("recon_loss", "reward_loss", "cont_loss", "kl")
GOAL = ("goal_kl", "goal_reward_posterior", "goal_reward_imagined")
GOAL_SAMPLES = 16
WORST_DECODED = 3  # values the table names


def probe_episodes(config: Config, action_dim: int, episodes: int, seed: int
                   ) -> dict[str, list[dict[str, np.ndarray]]]:
    """{task: [episode fields [T, ...]]}, random actions, for each task of the run's sequence."""
    rng = np.random.default_rng(seed)
    out = {}
    for task in dict.fromkeys(expand_tasks(config.run.tasks)):
        env = make_env(task, config.run.obs_mode, config.run.time_limit, action_dim=action_dim)
        out[task] = [collect(env, lambda _: int(rng.integers(action_dim)),
                             seed=PROBE_SEED_OFFSET + seed * 1000 + i) for i in range(episodes)]
        env.close()
    return out


def world_model_losses(agent: Agent, episodes: list[dict[str, np.ndarray]]) -> dict[str, float]:
    """The world model's losses (each a per-step mean), averaged over whole episodes (B=1)."""
    totals = dict.fromkeys(LOSSES, 0.0)
    with torch.no_grad():
        for episode in episodes:
            _, metrics, _ = agent.world_model.loss(_batch(episode))
            for k in LOSSES:
                totals[k] += float(metrics.get(k, 0.0)) / len(episodes)
    return totals


def goal_imagination(agent: Agent, episodes: list[dict[str, np.ndarray]]) -> dict:
    """GOAL's figures (None without a goal step) and goal_steps, over the episodes' goal steps."""
    wm, rssm = agent.world_model, agent.world_model.rssm
    found = {k: [] for k in GOAL}
    with torch.no_grad():
        for episode in episodes:
            end = len(episode["reward"]) - 1
            if not (episode["is_terminal"][end] and episode["reward"][end] > 0) or end < 1:
                continue
            batch = _batch(episode)
            post, prior = _observe(agent, batch)
            found["goal_kl"].append(float(categorical_kl(post["logits"], prior["logits"])[0, end]))
            found["goal_reward_posterior"].append(float(wm.reward(rssm.feat(_at(post, end, 1)))[0]))
            action = batch["action"][:, end].float().expand(GOAL_SAMPLES, -1)
            imagined = rssm.img_step(_at(post, end - 1, GOAL_SAMPLES), rssm.img_in_action(action))
            found["goal_reward_imagined"].append(float(wm.reward(rssm.feat(imagined)).mean()))
    return {"goal_steps": len(found["goal_kl"]),
            **{k: float(np.mean(v)) if v else None for k, v in found.items()}}


def grid_decoding(agent: Agent, episodes: list[dict[str, np.ndarray]]) -> dict[int, list] | None:
    """{value: [cells, accuracy]} of the first channel of grid observations [T, *grid, C]: of
    the cells holding each value, the fraction the posterior's reconstruction (argmax) gets
    right. None for other observations."""
    wm = agent.world_model
    if not isinstance(wm.decoder, GridDecoder):
        return None
    cells, right = {}, {}
    with torch.no_grad():
        for episode in episodes:
            batch = _batch(episode)
            post, _ = _observe(agent, batch)
            truth = batch["obs"][..., 0].long()
            correct = wm.decoder(wm.rssm.feat(post))[..., 0, :].argmax(-1) == truth
            for value in truth.unique().tolist():
                where = truth == value
                cells[value] = cells.get(value, 0) + int(where.sum())
                right[value] = right.get(value, 0) + int(correct[where].sum())
    return {v: [cells[v], right[v] / cells[v]] for v in sorted(cells)}


def worst_decoded(decoded: dict[int, list] | None) -> str:
    """The WORST_DECODED values `grid_decoding` draws right least often, with accuracy and cells."""
    if not decoded:
        return "-"
    worst = sorted(decoded.items(), key=lambda kv: (kv[1][1], -kv[1][0]))[:WORST_DECODED]
    return ", ".join(f"{_name(int(v))} {acc:.2f} of {n}" for v, (n, acc) in worst)  # JSON: str keys


def _name(value: int) -> str:
    """A MiniHack character as itself, other values as numbers."""
    return repr(chr(value)) if 33 <= value < 127 else str(value)


def _batch(episode: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """One episode's fields [T, ...] as a batch of one sequence [1, T, ...]."""
    return {k: torch.as_tensor(v)[None] for k, v in episode.items() if k != "is_last"}


def _observe(agent: Agent, batch: dict[str, torch.Tensor]) -> tuple[dict, dict]:
    """The world model's posteriors and priors [1, T, ...] of a batch of one sequence."""
    wm = agent.world_model
    return wm.rssm.observe(wm.encoder(batch["obs"]), batch["action"].float(), batch["is_first"])


def _at(states: dict[str, torch.Tensor], t: int, n: int) -> dict[str, torch.Tensor]:
    """Step t of one sequence's states [1, T, ...], repeated n times: [n, ...]."""
    return {k: v[:, t].expand(n, *v.shape[2:]) for k, v in states.items()}


def load_run(run_dir: Path) -> tuple[Config, Path]:
    """(the run's config, its newest checkpoint); ValueError naming RUN_DIR otherwise."""
    if not (run_dir / "config.yaml").exists():
        raise ValueError(f"RUN_DIR: {run_dir} holds no run (no config.yaml)")
    checkpoints = sorted((run_dir / "checkpoints").glob("learner-*.pt"))
    if not checkpoints:
        raise ValueError(f"RUN_DIR: {run_dir} has no checkpoint yet (checkpoints/learner-*.pt)")
    return run_config(run_dir), checkpoints[-1]


def probe(run_dirs: list[Path], episodes: int = 10, seed: int = 0) -> list[dict]:
    """One row per (run, task): {run, method, seed, updates, task, *LOSSES}. The runs must
    share the first run's tasks, observations and model."""
    runs = [(d, *load_run(d)) for d in run_dirs]
    first = runs[0][1]
    for run_dir, config, _ in runs[1:]:
        for key in ("run.tasks", "run.obs_mode", "model"):
            mine, theirs = _get(config, key), _get(first, key)
            if mine != theirs:
                raise ValueError(f"RUN_DIR: {run_dir}'s {key} ({mine}) differs from {runs[0][0]}'s "
                                 f"({theirs}); probe runs of one sequence and model together")
    torch.manual_seed(seed)
    shape, dtype, action_dim, _ = sequence_spec(expand_tasks(first.run.tasks), first.run.obs_mode)
    data = probe_episodes(first, action_dim, episodes, seed)
    rows = []
    for run_dir, config, checkpoint in runs:
        agent = Agent(shape, dtype, action_dim, config).eval()
        state = torch.load(checkpoint, map_location="cpu", weights_only=False)["agent"]
        agent.load_state_dict(state)
        for task, task_episodes in data.items():
            rows.append({"run": str(run_dir), "method": config.method or "", "seed": config.seed,
                         "updates": int(state["updates"]), "task": task,
                         **world_model_losses(agent, task_episodes),
                         **goal_imagination(agent, task_episodes),
                         "decoded": grid_decoding(agent, task_episodes)})
    return rows


def _get(config: Config, dotted: str):
    for part in dotted.split("."):
        config = config[part]
    return config.to_dict() if isinstance(config, Config) else config


def table(rows: list[dict]) -> str:
    """Markdown: one line per (run, task), each loss also as a multiple of the lowest on that
    task across the rows."""
    lowest = {(r["task"], k): min(o[k] for o in rows if o["task"] == r["task"])
              for r in rows for k in LOSSES}
    lines = ["| run | updates | task | " + " | ".join(LOSSES) + " | goal steps | " + " | ".join(GOAL)
             + " | worst decoded (accuracy of cells) |",
             "|---|---|---|" + "---|" * (len(LOSSES) + 2 + len(GOAL))]
    for r in rows:
        cells = [f"{r[k]:.3g} ({r[k] / lowest[r['task'], k]:.1f}x)" if lowest[r["task"], k] > 0
                 else f"{r[k]:.3g}" for k in LOSSES]
        cells += [str(r["goal_steps"]), *("-" if r[k] is None else f"{r[k]:.3g}" for k in GOAL),
                  worst_decoded(r["decoded"])]
        lines.append(f"| {r['run']} | {r['updates']} | {r['task']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="cdreamer probe", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    parser.add_argument("--episodes", type=int, default=10, help="random episodes per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("probe.json"), help="rows as JSON")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes: must be at least 1, got {args.episodes}")
    torch.set_num_threads(1)
    try:
        rows = probe(args.run_dirs, args.episodes, args.seed)
    except ValueError as e:
        sys.exit(f"cdreamer probe: {e}")
    args.out.write_text(json.dumps(rows, indent=1))
    print(table(rows))
    print(f"\nwrote {args.out}")
