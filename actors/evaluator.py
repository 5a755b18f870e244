"""The evaluation worker: the current policy on every task of the sequence, greedily, on its own
environment instances (never shared with training: NLE keeps game state) and fixed seeds, so
successive evaluations differ only by the policy.

An episode is a success when it ends by termination with a positive last reward (Minigrid's
goal, MiniHack's win); time-limit truncation and death are failures.
"""

import numpy as np
import ray
import torch

from actors.envs import PrivateTempdir, make_env
from learner.agents import make_agent
from learner.config import Config

EVAL_SEED_OFFSET = 10**6  # eval seeds never collide with the training workers' seeds


class Evaluator:
    def __init__(self, tasks: list[str], config: dict, obs_mode: str, time_limit: int,
                 action_dim: int, episodes: int, seed: int = 0, tempdir: str | None = None):
        """`tempdir`: a name for its own temporary directory (`PrivateTempdir`)."""
        torch.set_num_threads(1)
        self.tempdir = PrivateTempdir(tempdir) if tempdir else None
        self.seeds = [EVAL_SEED_OFFSET + seed * 1000 + i for i in range(episodes)]
        torch.manual_seed(self.seeds[0])  # the untrained policy, as the seed says
        self.tasks = list(dict.fromkeys(tasks))  # each task once, in training order
        self.envs = {task: [make_env(task, obs_mode, time_limit, action_dim=action_dim)
                            for _ in range(episodes)] for task in self.tasks}
        shape, dtype = self.envs[self.tasks[0]][0].obs_space
        self.policy = make_agent(shape, dtype, action_dim, Config(config)).policy().eval()

    def evaluate(self, state: dict[str, torch.Tensor] | None) -> list[dict]:
        """One record per task: {task, task_index, episodes, success, return}. `state` is the
        learner's acting weights (None: the untrained policy)."""
        if state is not None:
            self.policy.load_acting_weights(state)
        torch.manual_seed(self.seeds[0])  # the same posterior samples every time
        records = []
        for index, task in enumerate(self.tasks):
            success, returns = self._episodes(self.envs[task])
            records.append({"task": task, "task_index": index, "episodes": len(returns),
                            "success": float(np.mean(success)), "return": float(np.mean(returns))})
        return records

    def _episodes(self, envs) -> tuple[np.ndarray, np.ndarray]:
        """All episodes of one task in lockstep through one batched policy call per step."""
        steps = [env.reset(seed=seed) for env, seed in zip(envs, self.seeds)]
        done, success, returns = np.zeros((3, len(envs)))
        state = self.policy.initial(len(envs))
        while not done.all():
            batch = {key: torch.as_tensor(np.stack([s[key] for s in steps]))
                     for key in ("obs", "is_first", "reward")}
            state, action, _ = self.policy.act(state, batch, evaluate=True)
            for i, env in enumerate(envs):
                if done[i]:
                    continue  # its last step is fed again; the action is ignored
                steps[i] = env.step(int(action[i].argmax()))
                returns[i] += steps[i]["reward"]
                if steps[i]["is_last"]:
                    done[i] = 1
                    success[i] = steps[i]["is_terminal"] and steps[i]["reward"] > 0
        return success, returns

    def close(self) -> None:
        for envs in self.envs.values():
            for env in envs:
                env.close()
        if self.tempdir:
            self.tempdir.close()


RemoteEvaluator = ray.remote(Evaluator)
