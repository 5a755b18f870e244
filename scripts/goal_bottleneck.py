"""Can a code of the world model's kind carry MiniHack's goal? `python scripts/goal_bottleneck.py
--out FILE [--updates N]`.

The world model's own grid encoder and decoder (the `minihack4-cpu` model), trained as a plain
autoencoder on the frames of random Room-Random-5x5 episodes (limit 20 steps), 64 frames a step
(the preset's 4 x 16 batch), Adam 3e-4, through one of three codes of the RSSM feature's size:

- `dense`: a linear projection, no bottleneck beyond its width;
- `onehot SxC`: S one-hot groups of C classes alone (the shape of the RSSM's stoch, without its
  deter), for the preset's 16 x 16 and DreamerV3's 32 x 32: each group's argmax with
  straight-through gradients, not sampled and without unimix, so an easier code than the
  RSSM's posterior samples (an optimistic bound on how fast the RSSM can learn).

The codes' widths differ (dense 384, the feature's; 256; 1024). Every 500 steps, on the last
800 frames (held out; the episodes are collected in order, so at most one straddles): the
reconstruction loss (nats per frame) and the fraction of cells holding the goal '>' that the
reconstruction's argmax draws as '>'. The JSON's `frames` counts all frames, held-out ones
included. No RSSM, no KL, no dynamics: how fast the code alone can learn where the goal is
(issue 19).
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from actors.envs import collect, make_env, sequence_spec
from learner.config import load
from learner.nets import make_encoder_decoder

TASK, LIMIT, EPISODES, HELD_OUT, FRAMES = "MiniHack-Room-Random-5x5-v0", 20, 640, 800, 64
CODES = (("dense", 16, 16), ("onehot", 16, 16), ("onehot", 32, 32))
GOAL = ord(">")


def frames(seed: int) -> torch.Tensor:
    """The observations [N, 9, 9, 2] of EPISODES random-action episodes."""
    spec = sequence_spec([TASK], "symbolic")
    env, rng = make_env(TASK, "symbolic", LIMIT, action_dim=spec.action_dim), np.random.default_rng(seed)
    obs = [collect(env, lambda _: int(rng.integers(spec.action_dim)), seed=seed * EPISODES + i)["obs"]
           for i in range(EPISODES)]
    env.close()
    return torch.as_tensor(np.concatenate(obs))


def train(code: str, stoch: int, classes: int, data: torch.Tensor, updates: int, seed: int) -> list[dict]:
    model = load(["minihack4-cpu"], [f"model.stoch={stoch}", f"model.classes={classes}"]).model
    torch.manual_seed(seed)
    feat = model.deter + stoch * classes
    encoder, decoder = make_encoder_decoder(tuple(data.shape[1:]), "uint8", feat, model)
    width = feat if code == "dense" else stoch * classes
    project = torch.nn.Linear(encoder.out_dim, width)
    params = [*encoder.parameters(), *decoder.parameters(), *project.parameters()]
    optimizer = torch.optim.Adam(params, lr=3e-4, eps=1e-8)
    held, data = data[-HELD_OUT:], data[:-HELD_OUT]

    def encode(obs: torch.Tensor) -> torch.Tensor:
        z = project(encoder(obs))
        if code == "onehot":
            probs = z.reshape(*z.shape[:-1], stoch, classes).softmax(-1)
            hard = F.one_hot(probs.argmax(-1), classes).float()
            z = torch.cat([torch.zeros(*z.shape[:-1], model.deter), (hard + probs - probs.detach()).flatten(-2)], -1)
        return z

    rng, rows = np.random.default_rng(seed), []
    for step in tqdm(range(1, updates + 1), desc=f"{code} {stoch}x{classes}", unit="update"):
        batch = data[rng.integers(0, len(data), FRAMES)]
        loss = decoder.loss(encode(batch), batch).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 500 == 0:
            with torch.no_grad():
                drawn = decoder(encode(held))[..., 0, :].argmax(-1)
                loss = float(decoder.loss(encode(held), held).mean())
            goal = held[..., 0].long() == GOAL
            decoded = float((drawn[goal] == GOAL).float().mean()) if goal.any() else None
            rows.append({"code": code, "stoch": stoch, "classes": classes, "updates": step,
                         "recon_loss": loss, "goal_decoded": decoded})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--updates", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.updates < 500 or args.updates % 500:
        parser.error(f"--updates: a positive multiple of 500 (a measurement every 500), got {args.updates}")
    if args.seed < 0:
        parser.error(f"--seed: must be >= 0, got {args.seed}")
    torch.set_num_threads(1)
    start, data = time.time(), frames(args.seed)
    rows = [row for code in CODES for row in train(*code, data, args.updates, args.seed)]
    args.out.write_text(json.dumps({"task": TASK, "time_limit": LIMIT, "frames": len(data), "seed": args.seed,
                                    "seconds": time.time() - start, "rows": rows}, indent=1))
    print("| code | " + " | ".join(f"{r['updates']}" for r in rows if r["code"] == "dense") + " |")
    print("|---|" + "---|" * (args.updates // 500))
    for code, stoch, classes in CODES:
        mine = [r for r in rows if (r["code"], r["stoch"], r["classes"]) == (code, stoch, classes)]
        name = "dense" if code == "dense" else f"one-hot {stoch}x{classes}"
        print(f"| {name} | " + " | ".join(f"{r['recon_loss']:.2f} / " + ("-" if r["goal_decoded"] is None else f"{r['goal_decoded']:.2f}") for r in mine) + " |")
    print(f"(reconstruction loss / goal decoded; wrote {args.out})")


if __name__ == "__main__":
    main()
