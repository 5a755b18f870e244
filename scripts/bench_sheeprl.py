"""sheeprl 0.8.4's DreamerV3 XS gradient step, timed as a worker of `python -m learner.bench`.

Run by the interpreter of sheeprl's own venv (it cannot import this project, so it imports nothing
from `learner`): `.venv-sheeprl/bin/python scripts/bench_sheeprl.py [--threads 2] [--actions 7]
[--batch 16] [--length 64]` (deploy/sheeprl-constraints.txt says how to make that venv).
`learner.bench` starts it when it times XS/dreamerv3/pixels and takes turns with it, as with its
own workers; it speaks their protocol on stdout: first one JSON line
`{"params": {..., "total": N}, "rss_base_mb": X}`, then for each line read from stdin one update,
answered with `{"s": seconds, "rss_peak_mb": Y}`. Everything else (sheeprl's, Lightning's and
hydra's logs) goes to stderr.

The agent is sheeprl's own: its hydra configs composed as `exp=dreamer_v3 algo=dreamer_v3_XS
env=dummy`, with the batch, sequence length, `num_threads` (sheeprl's default: 1) and seed set as
ours, and sheeprl's defaults otherwise (Fabric on one CPU, 32-true precision, float32 matmul
precision "high", no torch.compile, metrics on); for 3 x 64 x 64 uint8 pixels (`rgb`) and one
discrete action of `--actions` values, built by `sheeprl.algos.dreamer_v3.agent.build_agent`,
with the optimizers, `Moments` and metric aggregator that `main` in
`sheeprl/algos/dreamer_v3/dreamer_v3.py` makes. One update is one gradient step of that
`main`'s training loop: the target critic's EMA step (every step by default; a full copy at the
first), then `train(...)`: the world model, then the actor and the critic on the trajectories
imagined from it, each with its Adam step. Its batch is what `sample_batches` hands `train`: the
sequence-first [T, B, ...] tensors of the replay buffer converted to float32 (timed too). Two
fixed random batches, made once up front from seed 0, are used in turn.
"""

import argparse
import json
import os
import resource
import sys
import time
from typing import Callable, TextIO

import gymnasium as gym
import hydra
import numpy as np
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf
from torch.distributions import Distribution
from torch.nn import functional as F

from sheeprl.algos.dreamer_v3.agent import build_agent
from sheeprl.algos.dreamer_v3.dreamer_v3 import train
from sheeprl.algos.dreamer_v3.utils import AGGREGATOR_KEYS, Moments
from sheeprl.cli import check_configs
from sheeprl.utils.metric import MetricAggregator
from sheeprl.utils.utils import dotdict

SEED = 0
OVERRIDES = ["exp=dreamer_v3", "algo=dreamer_v3_XS", "env=dummy", "fabric.accelerator=cpu",
             "fabric.devices=1", "fabric.precision=32-true"]


def claim_stdout() -> TextIO:
    """The protocol's own stream on the process's stdout; whatever else writes to stdout, Python
    or C, from now on writes to stderr."""
    protocol = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    return protocol


def max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def compose_config(args):
    """sheeprl's config as its CLI resolves it (`sheeprl.cli.run`), without printing it."""
    overrides = OVERRIDES + [f"algo.per_rank_batch_size={args.batch}",
                             f"algo.per_rank_sequence_length={args.length}",
                             f"seed={SEED}", f"num_threads={args.threads}"]
    with initialize_config_module(config_module="sheeprl.configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    cfg = dotdict(OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True))
    check_configs(cfg)
    return cfg


def make_fabric(cfg):
    """The torch settings, Fabric and metric switches of `sheeprl.cli.run_algorithm`, seeded as its
    `reproducible` wrapper seeds them."""
    os.environ["OMP_NUM_THREADS"] = str(cfg.num_threads)
    torch.set_num_threads(cfg.num_threads)
    torch.set_float32_matmul_precision(cfg.float32_matmul_precision)
    Distribution.set_default_validate_args(cfg.distribution.validate_args)
    fabric = hydra.utils.instantiate(cfg.fabric, strategy=cfg.fabric.get("strategy", "auto"),
                                     _convert_="all")
    for key in set(cfg.metric.aggregator.metrics) - AGGREGATOR_KEYS:
        cfg.metric.aggregator.metrics.pop(key, None)
    MetricAggregator.disabled = cfg.metric.log_level == 0 or not cfg.metric.aggregator.metrics
    fabric.seed_everything(cfg.seed)
    torch.use_deterministic_algorithms(cfg.torch_use_deterministic_algorithms)
    return fabric


def random_batches(args) -> list[dict]:
    """Two batches shaped as sheeprl's buffer samples them ([T, B, ...]; pixels uint8, channels
    first), every sequence starting an episode, as our bench's do."""
    gen = torch.Generator().manual_seed(SEED)
    shape = (args.length, args.batch)

    def batch() -> dict:
        is_first = torch.zeros(*shape, 1)
        is_first[0] = 1
        actions = torch.randint(0, args.actions, shape, generator=gen)
        return {"rgb": torch.randint(0, 256, (*shape, 3, 64, 64), generator=gen,
                                     dtype=torch.uint8),
                "actions": F.one_hot(actions, args.actions).float(),
                "rewards": torch.randn(*shape, 1, generator=gen),
                "terminated": torch.zeros(*shape, 1), "truncated": torch.zeros(*shape, 1),
                "is_first": is_first}

    return [batch(), batch()]


def build(fabric, cfg, actions: int) -> tuple[Callable[[dict], None], dict[str, int]]:
    """(one gradient step of sheeprl's training loop on a batch, parameter counts per part)."""
    obs_space = gym.spaces.Dict({"rgb": gym.spaces.Box(0, 255, (3, 64, 64), np.uint8)})
    actions_dim = (actions,)
    world_model, actor, critic, target_critic, _player = build_agent(
        fabric, actions_dim, False, cfg, obs_space)
    optimizers = fabric.setup_optimizers(*(
        hydra.utils.instantiate(part.optimizer, params=module.parameters(), _convert_="all")
        for part, module in ((cfg.algo.world_model, world_model), (cfg.algo.actor, actor),
                             (cfg.algo.critic, critic))))
    norm = cfg.algo.actor.moments
    moments = Moments(norm.decay, norm.max, norm.percentile.low, norm.percentile.high)
    aggregator = None if MetricAggregator.disabled else hydra.utils.instantiate(
        cfg.metric.aggregator, _convert_="all").to(fabric.device)
    steps = 0

    def update(batch: dict) -> None:
        nonlocal steps
        data = {k: v.float() for k, v in batch.items()}  # as sample_batches gives it to train
        if steps % cfg.algo.critic.per_rank_target_network_update_freq == 0:
            tau = 1 if steps == 0 else cfg.algo.critic.tau
            for cp, tcp in zip(critic.module.parameters(), target_critic.parameters()):
                tcp.data.copy_(tau * cp.data + (1 - tau) * tcp.data)
        train(fabric, world_model, actor, critic, target_critic, *optimizers, data, aggregator,
              cfg, False, actions_dim, moments)
        steps += 1

    parts = {"world_model": world_model, "actor": actor, "critic": critic,
             "target_critic": target_critic}
    return update, {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="bench_sheeprl.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--actions", type=int, default=7, help="discrete action count")
    parser.add_argument("--batch", type=int, default=16, help="sequences per batch")
    parser.add_argument("--length", type=int, default=64, help="steps per sequence")
    args = parser.parse_args(argv)
    protocol = claim_stdout()
    cfg = compose_config(args)
    fabric = make_fabric(cfg)
    data = random_batches(args)
    base = max_rss_mb()
    step, params = build(fabric, cfg, args.actions)
    print(json.dumps({"params": {**params, "total": sum(params.values())},
                      "rss_base_mb": base}), file=protocol)
    for line in sys.stdin:
        start = time.perf_counter()
        step(data[int(line) % 2])
        print(json.dumps({"s": time.perf_counter() - start, "rss_peak_mb": max_rss_mb()}),
              file=protocol)


if __name__ == "__main__":
    main()
