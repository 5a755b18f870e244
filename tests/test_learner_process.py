"""The learner against a real replay server process: trains, paces, publishes, resumes."""

import json
import math
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

from learner.agent import Agent
from learner.config import load
from learner.learner import Learner
from tests.conftest import make_episode

TINY = ["batch_size=4", "batch_length=16", "model.deter=32", "model.units=32", "model.stoch=4",
        "model.classes=4", "model.embed=32", "model.layers=1", "learner.publish_every=2",
        "learner.checkpoint_every=2", "learner.log_every=2", "learner.prefetch=2",
        "replay.prefill=0"]


def episode(steps, rng):
    data = make_episode(steps, rng)
    data["obs"] = rng.integers(0, 11, data["obs"].shape, dtype=np.uint8)
    data["action"] = np.eye(3, dtype=np.float32)[rng.integers(0, 3, steps)]
    return {k: data[k] for k in ("obs", "action", "reward", "is_first", "is_terminal")}


@pytest.fixture
def replay(start_server):
    server = start_server(capacity=10_000)
    rng = np.random.default_rng(0)
    with server.client() as client:
        client.insert([episode(21, rng) for _ in range(10)])  # 200 env steps (210 steps stored)
    return server


def test_trains_publishes_versions_and_resumes_exactly(replay, tmp_path):
    config = load(["dreamerv2", "tiny"], TINY + ["train_ratio=1000"])
    learner = Learner(config, tmp_path, replay.address)
    learner.run(max_updates=4)
    published = torch.load(tmp_path / "weights" / "policy.pt", weights_only=False)
    assert published["version"] == 2
    assert set(published["state"]) == set(learner.agent.policy().state_dict())
    assert {k.split(".")[0] for k in published["state"]} == {"encoder", "rssm", "actor"}
    records = [json.loads(line) for line in open(tmp_path / "learner_metrics.jsonl")]
    assert [r["updates"] for r in records] == [2, 4]
    for key in ("world_model_loss", "recon_loss", "reward_loss", "cont_loss", "kl", "kl_loss",
                "post_entropy", "task_actor_entropy", "task_imagined_return",
                "world_model_grad_norm", "task_actor_grad_norm", "updates_per_s",
                "replay_wait_fraction", "train_ratio"):
        assert math.isfinite(records[-1][key]), key
    saved_adam = {k: v.clone() for k, v in
                  learner.agent.optimizers["world_model"].state_dict()["state"][0].items()}
    learner.close()

    resumed = Learner(config, tmp_path, replay.address)
    # a resumed learner publishes its weights at once (version 3), so actors need not wait
    assert resumed.counters == {"updates": 4, "version": 3, "replayed_steps": 4 * 64, "phase": 0}
    assert torch.load(tmp_path / "weights" / "policy.pt", weights_only=False)["version"] == 3
    for key, value in resumed.agent.optimizers["world_model"].state_dict()["state"][0].items():
        torch.testing.assert_close(value, saved_adam[key], rtol=0, atol=0)
    resumed.run(max_updates=6)
    assert resumed.counters["updates"] == 6 and resumed.counters["version"] == 4
    resumed.close()


def test_a_task_boundary_cut_short_by_a_stop_is_taken_on_resume(replay, tmp_path):
    """The L2 baseline's anchor: a boundary announced just before a stop is taken after the
    resume (Run.start announces the current phase at every start), and one already taken and
    checkpointed is not taken again."""
    config = load(["dreamerv2", "tiny"], TINY + ["train_ratio=1000", "l2.enabled=true"])
    learner = Learner(config, tmp_path, replay.address)
    learner.run(max_updates=2)
    learner.task_boundary(1)  # the stop came before the next update
    learner.close()
    resumed = Learner(config, tmp_path, replay.address)
    assert resumed.agent.anchor is None and resumed.counters["phase"] == 0
    resumed.task_boundary(1)
    resumed.run(max_updates=3)
    assert resumed.agent.anchor is not None and resumed.counters["phase"] == 1
    anchor = {k: v.clone() for k, v in resumed.agent.anchor.items()}
    resumed.close()
    again = Learner(config, tmp_path, replay.address)
    again.task_boundary(1)
    again.run(max_updates=4)
    assert all(torch.equal(again.agent.anchor[k], v) for k, v in anchor.items())
    again.close()


def test_updates_are_paced_by_the_train_ratio(replay, tmp_path):
    # (200 env steps - 76 of prefill) x ratio 1.0 / 64 steps per batch: 1 update, then it
    # waits for more data (the 210 stored steps would allow 2, but first steps are no env steps).
    config = load(["dreamerv2", "tiny"], TINY + ["train_ratio=1.0", "replay.prefill=76"])
    learner = Learner(config, tmp_path, replay.address)
    done = threading.Event()
    thread = threading.Thread(target=learner.run, kwargs={"should_stop": done.is_set})
    thread.start()

    def updates_after_settling(expected):
        end = time.monotonic() + 60
        while learner.counters["updates"] < expected and time.monotonic() < end:
            time.sleep(0.1)
        time.sleep(5.0)  # time for one more update, were it allowed
        return learner.counters["updates"]

    assert updates_after_settling(1) == 1
    with replay.client() as client:  # 64 more env steps allow exactly one more update
        client.insert([episode(33, np.random.default_rng(1)) for _ in range(2)])
    assert updates_after_settling(2) == 2
    done.set()
    thread.join(30)
    learner.close()


def test_unreachable_server_and_bad_signature_are_named(start_server, tmp_path):
    config = load(["dreamerv2", "tiny"], TINY)
    with pytest.raises(ConnectionError, match="127.0.0.1:9 unreachable"):
        Learner(config, tmp_path, "127.0.0.1:9", connect_timeout=1)
    server = start_server(capacity=1000)
    with server.client() as client:
        client.insert([{"obs": np.zeros((5, 3), np.float32), "reward": np.zeros(5, np.float32)}])
    with pytest.raises(ValueError, match="missing fields \\['action', 'is_first', 'is_terminal'\\]"):
        Learner(config, tmp_path, server.address)


def test_a_nan_loss_names_the_last_finite_checkpoint(replay, tmp_path):
    config = load(["dreamerv2", "tiny"], TINY + ["train_ratio=1000"])
    learner = Learner(config, tmp_path, replay.address)
    learner.run(max_updates=2)
    with torch.no_grad():
        learner.agent.world_model.reward_head.net[-1].bias.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="learner-000000002.pt"):
        learner.run(max_updates=4)
    assert (tmp_path / "checkpoints" / "learner-000000002.pt").exists()
    learner.close()


def test_cli_reports_an_unreachable_server_in_one_line(tmp_path):
    result = subprocess.run([sys.executable, "-m", "learner", "--replay", "127.0.0.1:9",
                             "--run-dir", str(tmp_path), "--connect-timeout", "1"], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2 and "unreachable" in result.stderr
    assert "Traceback" not in result.stderr


def test_policy_scores_episodes_by_disagreement_once(tmp_path):
    config = load(["dreamerv2", "tiny", "p2e"], TINY)
    agent = Agent((7, 7, 3), "uint8", 3, config)
    data = {k: torch.as_tensor(v) for k, v in episode(12, np.random.default_rng(2)).items()}
    score = agent.policy().score(data["obs"], data["action"], data["is_first"])
    assert math.isfinite(score) and score > 0
    with pytest.raises(ValueError, match="no Plan2Explore ensemble"):
        Agent((7, 7, 3), "uint8", 3, load(["dreamerv2", "tiny"], TINY)).policy().score(
            data["obs"], data["action"], data["is_first"])
