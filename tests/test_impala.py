"""The IMPALA / CLEAR learner (learner/impala.py) on real Minigrid unrolls cut by
actors/unrolls.py, batched as the replay server pads them (`valid`)."""

import numpy as np
import pytest
import torch

from actors.envs import make_env
from actors.unrolls import Unrolls
from learner.bench_impala import padded
from learner.config import load
from learner.impala import ImpalaAgent

TASK = "MiniGrid-Empty-5x5-v0"


class Collector:
    """Envs stepped by the agent's policy; finished unrolls queue up for batches."""

    def __init__(self, agent: ImpalaAgent, num_envs: int, time_limit: int, seed: int = 0):
        self.envs = [make_env(TASK, "symbolic", time_limit, seed=seed + i) for i in range(num_envs)]
        self.steps = [env.reset(seed=seed + i) for i, env in enumerate(self.envs)]
        self.policy, self.unrolls = agent.policy(), Unrolls(num_envs, agent.config.batch_length)
        self.state, self.queue, self.env_steps = self.policy.initial(num_envs), [], 0
        self.rng = np.random.default_rng(seed)

    def step(self) -> None:
        batch = {k: torch.as_tensor(np.stack([s[k] for s in self.steps]))
                 for k in ("obs", "is_first", "reward")}
        self.state, action, extras = self.policy.act(self.state, batch)
        for i, env in enumerate(self.envs):
            self.queue += self.unrolls.add(i, {**self.steps[i], **{k: v[i] for k, v in extras.items()}})
            if self.steps[i]["is_last"]:
                self.steps[i] = env.reset(seed=int(self.rng.integers(2**31)))
            else:
                self.steps[i] = env.step(int(action[i].argmax()))
                self.env_steps += 1

    def batch(self, rows: int, length: int) -> dict[str, torch.Tensor]:
        while len(self.queue) < rows:
            self.step()
        pieces, self.queue = self.queue[:rows], self.queue[rows:]
        return padded(pieces, length)


def greedy_success(agent: ImpalaAgent, time_limit: int, episodes: int = 10) -> float:
    policy, wins = agent.policy(), 0
    for seed in range(episodes):
        env = make_env(TASK, "symbolic", time_limit)
        step, state = env.reset(seed=10**6 + seed), policy.initial(1)
        while not step["is_last"]:
            batch = {k: torch.as_tensor(np.array([step[k]])) for k in ("obs", "is_first", "reward")}
            state, action, _ = policy.act(state, batch, evaluate=True)
            step = env.step(int(action[0].argmax()))
        wins += bool(step["is_terminal"] and step["reward"] > 0)
    return wins / episodes


def agent_for(*overrides: str, seed: int = 0) -> ImpalaAgent:
    torch.manual_seed(seed)
    env = make_env(TASK, "symbolic", 15)
    shape, dtype = env.obs_space
    return ImpalaAgent(shape, dtype, env.num_actions, load(["minigrid3-cpu", "impala"], overrides))


def test_unrolls_overlap_by_one_step_and_end_with_their_episode():
    unrolls, pieces = Unrolls(1, 3), []
    for t in range(8):  # one episode of 8 steps (7 transitions), then the next one's first
        pieces += unrolls.add(0, {"is_first": t == 0, "is_last": t == 7, "t": t})
    pieces += unrolls.add(0, {"is_first": True, "is_last": False, "t": 0})
    assert [list(p["t"]) for p in pieces] == [[0, 1, 2, 3], [3, 4, 5, 6], [6, 7]]
    assert sum(len(p["t"]) - 1 for p in pieces) == 7  # steps minus items: the transitions
    assert unrolls.open[0]["t"] == [0]


def test_on_its_own_unrolls_the_learner_is_on_policy_and_masks_padding():
    agent = agent_for()
    collector = Collector(agent, num_envs=4, time_limit=15)
    batch = collector.batch(8, agent.config.batch_length + 1)
    assert not batch["valid"].all()  # time limit 15 < 21 steps: every unroll is padded
    metrics = agent.update(batch)
    assert metrics["importance_ratio"] == pytest.approx(1.0, abs=1e-5)  # the weights that acted
    # padding holds no information: garbage in padded steps changes nothing
    again = agent_for()
    noisy = {k: v.clone() for k, v in batch.items()}
    pad = ~noisy["valid"]
    noisy["reward"][pad] = 1e3
    noisy["behaviour_logits"][pad] = 50.0
    noisy["is_first"][pad] = False
    # a padded step's action reads as action 0; at an unroll's last real step, the behaviour's
    # logits feed no transition (IMPALA clones none), even where they make action 0 impossible
    last = noisy["valid"].sum(1) - 1
    noisy["behaviour_logits"][torch.arange(len(last)), last, 0] = -100.0
    assert again.update(noisy) == pytest.approx(metrics)  # finite: no inf x 0 in the metrics


def test_cloning_terms_appear_only_with_replayed_rows_and_are_zero_on_policy():
    agent = agent_for()
    batch = Collector(agent, num_envs=4, time_limit=15).batch(8, agent.config.batch_length + 1)
    batch["source"] = torch.tensor([0] * 4 + [1] * 4)
    metrics = agent.update(batch)
    assert metrics["policy_cloning_loss"] == pytest.approx(0.0, abs=1e-4)
    assert metrics["value_cloning_loss"] == pytest.approx(0.0, abs=1e-6)
    second = agent.update(batch)  # the weights moved: now they differ from what acted
    assert second["policy_cloning_loss"] > 1e-6 and second["value_cloning_loss"] > 1e-8


def test_impala_solves_an_empty_room_in_a_bounded_number_of_steps():
    time_limit = 15  # the goal is 6 steps away: a random walk rarely gets there in time
    agent = agent_for()
    assert greedy_success(agent, time_limit) < 0.5
    collector = Collector(agent, num_envs=8, time_limit=time_limit)
    while collector.env_steps < 30_000:
        agent.update(collector.batch(agent.config.batch_size, agent.config.batch_length + 1))
    assert greedy_success(agent, time_limit) >= 0.9


def test_pixels_go_through_the_nature_cnn_and_update():
    torch.manual_seed(0)
    config = load(["minigrid3-cpu", "impala"], ["run.obs_mode=pixels"])
    agent = ImpalaAgent((64, 64, 3), "uint8", 7, config)
    assert type(agent.net.encoder).__name__ == "NatureEncoder"
    B, L, g = 2, config.batch_length + 1, torch.Generator().manual_seed(0)
    action = torch.nn.functional.one_hot(torch.randint(0, 7, (B, L), generator=g), 7).float()
    batch = {"obs": torch.randint(0, 256, (B, L, 64, 64, 3), generator=g, dtype=torch.uint8),
             "action": action, "reward": torch.zeros(B, L), "is_first": torch.arange(L).expand(B, L) == 0,
             "is_terminal": torch.zeros(B, L, dtype=torch.bool), "valid": torch.ones(B, L, dtype=torch.bool),
             "behaviour_logits": torch.zeros(B, L, 7), "behaviour_value": torch.zeros(B, L)}
    before = [p.clone() for p in agent.parameters()]
    metrics = agent.update(batch)
    assert all(np.isfinite(v) for v in metrics.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.parameters()))
