"""Actor workers as real Ray actors, inserting into a real replay server process."""

import numpy as np
import pytest
import ray
import torch

from actors.evaluator import Evaluator
from actors.worker import RemoteEnvWorker
from cdreamer.run import start_ray
from learner.agent import Agent
from learner.config import load

DOORKEY, CROSSING = "MiniGrid-DoorKey-8x8-v0", "MiniGrid-SimpleCrossingS9N1-v0"


@pytest.fixture(scope="module")
def ray_local():
    start_ray(None, num_cpus=2)
    yield
    ray.shutdown()


def test_workers_insert_labelled_episodes_and_take_newer_weights(ray_local, start_server):
    server = start_server(capacity=100_000)
    config = load(["dreamerv2", "tiny"])
    worker = RemoteEnvWorker.remote(DOORKEY, config.to_dict(), server.address, num_envs=2,
                                    obs_mode="symbolic", time_limit=20, seed=1)
    counts = ray.get(worker.run.remote(45))  # random actions: 2 episodes per env of 21 steps
    assert counts["episodes"] == 4 and counts["env_steps"] == 4 * 20 and counts["version"] == 0
    with server.client() as client:
        info = client.info(group_by="task")
    assert info["episodes_by_group"] == {DOORKEY: 4} and info["steps_by_group"] == {DOORKEY: 84}
    assert info["signature"]["obs"].shape == (7, 7, 3)
    assert info["signature"]["action"].shape == (7,)

    agent = Agent((7, 7, 3), "uint8", 7, config)
    weights = agent.policy().state_dict()
    assert ray.get(worker.set_weights.remote(2, weights)) == 2
    assert ray.get(worker.set_weights.remote(1, weights)) == 2  # older versions are ignored
    ray.get(worker.set_task.remote(CROSSING))
    counts = ray.get(worker.run.remote(45))  # acting with the policy now
    assert counts["version"] == 2 and counts["task"] == CROSSING
    assert counts["finished"][DOORKEY][0] == 2  # the episodes under way finish on DoorKey
    with server.client() as client:
        info = client.info(group_by="task")
        batch = next(iter(client.sample(4, 8, num_batches=1)))
    assert info["episodes_by_group"][DOORKEY] >= 4 and info["episodes_by_group"].get(CROSSING, 0) >= 2
    actions = batch["action"][batch["valid"] & ~batch["is_first"]]
    assert np.all(actions.sum(-1) == 1)  # one-hot actions after the first step
    ray.kill(worker)


def test_a_fresh_worker_moves_to_a_new_task_at_once(ray_local, start_server):
    # What a restarted worker gets first: Ray rebuilds it with its original task argument.
    server = start_server(capacity=100_000)
    config = load(["dreamerv2", "tiny"])
    worker = RemoteEnvWorker.remote(DOORKEY, config.to_dict(), server.address, num_envs=2,
                                    obs_mode="symbolic", time_limit=20, seed=1)
    ray.get(worker.set_task.remote(CROSSING))
    assert ray.get(worker.run.remote(45))["episodes"] == 4
    with server.client() as client:
        assert client.info(group_by="task")["episodes_by_group"] == {CROSSING: 4}
    ray.kill(worker)


def test_evaluations_of_the_same_weights_agree_within_and_across_evaluators():
    config = load(["minigrid3-cpu"])
    task, action_dim = "MiniGrid-Empty-5x5-v0", 7
    torch.manual_seed(0)
    policy = Agent((7, 7, 3), "uint8", action_dim, config).policy()
    with torch.no_grad():  # a sharp actor: its greedy action turns on the sampled latents
        for p in policy.actor.parameters():
            p.mul_(20)
    weights = policy.state_dict()
    make = lambda: Evaluator([task], config.to_dict(), "symbolic", 50, action_dim, episodes=16)
    first, again = make(), make()
    results = [first.evaluate(weights), first.evaluate(weights), again.evaluate(weights)]
    assert results[0] == results[1] == results[2]
