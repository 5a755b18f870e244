"""The agent learns: a 5-cell corridor with the reward at the far end, fed as episodes.

This catches the silent Dreamer failures (an off-by-one action, no reset at is_first, a
misaligned bootstrap): with any of them the reward is not predicted where it is earned, or the
imagined policy does not learn to walk right.
"""

import numpy as np
import torch

from learner.agent import Agent
from learner.config import load

CELLS, LIMIT, LEFT, RIGHT = 5, 12, 0, 1
SMALL = ["model.deter=64", "model.hidden=64", "model.units=64", "model.layers=1", "model.stoch=8",
         "model.classes=8", "model.embed=32", "batch_size=16", "batch_length=12",
         "behavior.horizon=8", "behavior.discount=0.9", "world_model.lr=1e-3",
         "behavior.actor_lr=1e-3", "behavior.critic_lr=1e-3", "behavior.slow_critic_every=10"]


def corridor_episode(rng, policy=None):
    """Random walk from cell 0; reaching cell 4 ends the episode with reward 1 (terminal)."""
    pos, obs, actions, rewards, terminal = 0, [], [], [], []
    action = None
    for t in range(LIMIT):
        obs.append(np.eye(CELLS, dtype=np.float32)[pos])
        actions.append(np.zeros(2, np.float32) if action is None else np.eye(2, dtype=np.float32)[action])
        rewards.append(1.0 if pos == CELLS - 1 and t > 0 else 0.0)
        terminal.append(pos == CELLS - 1)
        if terminal[-1]:
            break
        action = int(rng.integers(2)) if policy is None else policy(pos)
        pos = min(max(pos + (1 if action == RIGHT else -1), 0), CELLS - 1)
    steps = len(obs)
    is_first = np.zeros(steps, bool)
    is_first[0] = True
    return {"obs": np.stack(obs), "action": np.stack(actions), "reward": np.array(rewards, np.float32),
            "is_first": is_first, "is_terminal": np.array(terminal)}


def sample_batch(episodes, rng, batch, length):
    """Padded [B, T] sequences from the episodes' starts, as the replay server pads them."""
    out = {k: np.zeros((batch, length, *v.shape[1:]), v.dtype) for k, v in episodes[0].items()}
    out["valid"] = np.zeros((batch, length), bool)
    for b in range(batch):
        episode = episodes[rng.integers(len(episodes))]
        n = min(length, len(episode["obs"]))
        for k, v in episode.items():
            out[k][b, :n] = v[:n]
        out["valid"][b, :n] = True
    return {k: torch.as_tensor(v) for k, v in out.items()}


def test_reward_is_predicted_where_earned_and_the_imagined_policy_walks_right():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    episodes = [corridor_episode(rng) for _ in range(300)]
    assert sum(e["reward"].sum() for e in episodes) > 30  # the random walk finds the goal
    config = load(["dreamerv2"], SMALL)
    agent = Agent((CELLS,), "float32", 2, config)
    early, late = [], []
    for update in range(300):
        metrics = agent.update(sample_batch(episodes, rng, config.batch_size, config.batch_length))
        (early if update < 20 else late if update >= 280 else []).append(metrics)
    mean = lambda rows, key: float(np.mean([r[key] for r in rows]))
    assert mean(late, "reward_loss") < 0.5 * mean(early, "reward_loss")
    assert mean(late, "task_imagined_return") > mean(early, "task_imagined_return") + 0.1

    # The world model puts the reward on arriving at the goal, not a step early or late.
    walk = corridor_episode(rng, policy=lambda pos: RIGHT)
    batch = {k: torch.as_tensor(v)[None] for k, v in walk.items()}
    with torch.no_grad():
        post, _ = agent.world_model.rssm.observe(agent.world_model.encoder(batch["obs"]),
                                                 batch["action"], batch["is_first"])
        predicted = agent.world_model.reward(agent.world_model.rssm.feat(post))[0]
    assert predicted[-1] > 0.5 and predicted[:-1].abs().max() < 0.25, predicted

    # The policy, acting greedily through its own recurrent state, walks to the goal.
    policy = agent.policy()
    state = policy.initial(1)
    pos, reached = 0, False
    for t in range(LIMIT):
        obs = torch.as_tensor(np.eye(CELLS, dtype=np.float32)[pos])[None]
        state, action = policy(state, obs, torch.tensor([t == 0]), evaluate=True)
        pos = min(max(pos + (1 if int(action.argmax()) == RIGHT else -1), 0), CELLS - 1)
        if pos == CELLS - 1:
            reached = True
            break
    assert reached
