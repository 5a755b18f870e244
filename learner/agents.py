"""The learner's agent for a config's `algo`: Dreamer (learner/agent.py) or IMPALA / CLEAR
(learner/impala.py). Both offer update(batch), policy(), sources(), optimizers, anchor,
task_boundary() and num_parameters(); their policies offer act(state, steps)."""

from learner.agent import Agent
from learner.config import IMPALA_ALGOS
from learner.impala import ImpalaAgent


def make_agent(obs_shape: tuple[int, ...], obs_dtype: str, action_dim: int, config):
    kind = ImpalaAgent if config.algo in IMPALA_ALGOS else Agent
    return kind(obs_shape, obs_dtype, action_dim, config)
