"""An actor worker: steps several environments with the newest policy weights and inserts
each finished episode into the replay server. Plain class; `ray.remote(EnvWorker)` makes it a
Ray actor (`actors.worker.RemoteEnvWorker`).

Until the first weights arrive a Dreamer policy acts uniformly at random (its prefill); an
IMPALA policy acts with its own initial weights. Weights are taken between steps, never
mid-batch, and only if newer than the ones held. For IMPALA and CLEAR each step also holds
what the policy computed (behaviour logits and value), and the steps go as unrolls to the
queue table (actors/unrolls.py); whole episodes go to the default table for every algorithm
but IMPALA, which keeps none.
"""

import os
from collections import defaultdict

import numpy as np
import ray
import torch

from actors.envs import PrivateTempdir, make_env
from actors.unrolls import Unrolls
from learner.agents import make_agent
from learner.config import IMPALA_ALGOS, QUEUE_TABLE, Config
from replay_server.client import ReplayClient


class EnvWorker:
    def __init__(self, task: str, config: dict, replay_address: str, num_envs: int = 2,
                 obs_mode: str = "symbolic", time_limit: int = 100, action_dim: int | None = None,
                 seed: int = 0, token: str | None = None, score_episodes: bool = False,
                 tempdir: str | None = None):
        """`tempdir`: a name for this worker's own temporary directory (`PrivateTempdir`)."""
        torch.set_num_threads(1)
        self.tempdir = PrivateTempdir(tempdir) if tempdir else None
        torch.manual_seed(seed)  # its initial policy, latent samples and actions
        self.seed, self.obs_mode, self.time_limit = seed, obs_mode, time_limit
        self.rng = np.random.default_rng(seed)
        self.replay = ReplayClient(replay_address, token=token)
        self.task, self.env_tasks = task, [task] * num_envs
        self.action_dim = action_dim  # None: the first task's own; else the sequence's union
        self.envs = [self._make_env(task, i) for i in range(num_envs)]
        self.action_dim = self.envs[0].num_actions
        shape, dtype = self.envs[0].obs_space
        config = Config(config)
        self.policy = make_agent(shape, dtype, self.action_dim, config).policy().eval()
        self.unrolls = Unrolls(num_envs, config.batch_length) if config.algo in IMPALA_ALGOS else None
        self.keep_episodes = config.algo != "impala"
        self.version = 0
        self.score_episodes = score_episodes
        self.steps = [env.reset(seed=seed * 1000 + i) for i, env in enumerate(self.envs)]
        # The policy's input [N, ...] per key: numpy rows written in place each step, which
        # torch reads without a copy (np.stack and torch.as_tensor per key cost 10x more).
        self.batch = {key: np.stack([s[key] for s in self.steps])
                      for key in ("obs", "is_first", "reward")}
        self.inputs = {key: torch.from_numpy(rows) for key, rows in self.batch.items()}
        self.episodes = [defaultdict(list) for _ in self.envs]
        self.state = self.policy.initial(len(self.envs))

    def _make_env(self, task: str, index: int):
        return make_env(task, self.obs_mode, self.time_limit, seed=self.seed * 1000 + index,
                        action_dim=self.action_dim)

    def set_weights(self, version: int, state: dict[str, torch.Tensor]) -> int:
        """Takes weights newer than the ones held; returns the version now held."""
        if version > self.version:
            self.policy.load_acting_weights(state)
            self.version = version
        return self.version

    def set_task(self, task: str) -> None:
        """Moves every environment to `task` at its next episode start; one that has not
        stepped yet in its episode (a fresh or restarted worker) moves now."""
        self.task = task
        for i, env_task in enumerate(self.env_tasks):
            if env_task != task and not self.episodes[i]:
                self._switch(i)

    def _switch(self, i: int) -> None:
        self.envs[i].close()
        self.env_tasks[i] = self.task
        self.envs[i] = self._make_env(self.task, i)
        self.steps[i] = self.envs[i].reset(seed=int(self.rng.integers(2**31)))

    def run(self, steps: int) -> dict:
        """Steps every environment `steps` times. Returns what this call finished: env steps of
        the episodes inserted (the steps of unfinished ones count when they finish), and by the
        task each episode was on, [episodes, return sum, successes] (terminal with a positive
        last reward, as the evaluator counts them); and the weight version and task now held."""
        finished: dict[str, list] = {}
        env_steps = 0
        for _ in range(steps):
            actions, extras = self._act()
            for i, env in enumerate(self.envs):
                step = {**self.steps[i], **{k: v[i] for k, v in extras.items()}}
                for key, value in step.items():
                    self.episodes[i][key].append(value)
                if self.unrolls is not None and (done := self.unrolls.add(i, step)):
                    self.replay.insert(done, metadata={"task": self.env_tasks[i]}, table=QUEUE_TABLE)
                if step["is_last"]:
                    env_steps += len(self.episodes[i]["is_first"]) - 1
                    counts = finished.setdefault(self.env_tasks[i], [0, 0.0, 0])
                    counts[0] += 1
                    counts[2] += bool(step["is_terminal"] and step["reward"] > 0)
                    counts[1] += self._finish(i)  # after reading env_tasks[i]: it may switch
                    continue
                self.steps[i] = env.step(int(actions[i]))
        return {"env_steps": env_steps, "episodes": sum(c[0] for c in finished.values()),
                "finished": finished, "version": self.version, "task": self.task,
                "pid": os.getpid()}

    def _act(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Each env's action index, and per env what the policy recorded of the step."""
        if self.version == 0 and self.policy.prefill_at_random:
            return self.rng.integers(0, self.action_dim, len(self.envs)), {}
        for key, rows in self.batch.items():
            for i, step in enumerate(self.steps):
                rows[i] = step[key]
        self.state, action, extras = self.policy.act(self.state, self.inputs)
        return action.argmax(-1).numpy(), extras

    def _finish(self, i: int) -> float:
        """Inserts env i's episode, starts the next one (on the current task)."""
        episode = {k: np.stack(v) for k, v in self.episodes[i].items()}
        score = 0.0
        if self.score_episodes and self.version > 0:
            score = self.policy.score(*(torch.as_tensor(episode[k])
                                        for k in ("obs", "action", "is_first")))
        if self.keep_episodes:
            self.replay.insert([episode], metadata={"task": self.env_tasks[i]}, scores=[score])
        self.episodes[i] = defaultdict(list)
        if self.env_tasks[i] != self.task:
            self._switch(i)
        else:
            self.steps[i] = self.envs[i].reset(seed=int(self.rng.integers(2**31)))
        return float(episode["reward"].sum())

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.replay.close()
        if self.tempdir:
            self.tempdir.close()


RemoteEnvWorker = ray.remote(EnvWorker)
