"""`cdreamer probe`: a world model trained on one task scores better on that task than one
trained on the other, on the same random-action episodes; bad run dirs are one clear error."""

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import yaml

from actors.envs import sequence_spec
from actors.schedule import expand_tasks
from cdreamer import cli
from cdreamer.probe import probe_episodes
from learner.agent import Agent
from learner.config import load

TASKS = ["MiniGrid-DoorKey-5x5-v0", "MiniGrid-LavaCrossingS5N1"]
UPDATES = 150
B, T = 4, 16


def config():
    return load(["minigrid3-cpu"], [f"run.tasks={json.dumps(TASKS)}", "run.steps_per_task=[1000]",
                                    "run.time_limit=40"])


def windows(episodes, rng):
    """A [B, T] batch of windows from random-action episodes (all at least T steps long)."""
    rows = []
    for _ in range(B):
        episode = episodes[rng.integers(len(episodes))]
        start = rng.integers(len(episode["reward"]) - T + 1)
        rows.append({k: v[start:start + T] for k, v in episode.items() if k != "is_last"})
    return {k: torch.as_tensor(np.stack([r[k] for r in rows])) for k in rows[0]}


def trained_run(tmp_path, name, episodes, cfg, spec):
    """A run dir whose checkpoint is an agent whose world model took UPDATES steps on
    `episodes` alone (the probe reads nothing else)."""
    torch.manual_seed(0)
    agent = Agent(*spec[:3], cfg)  # obs shape, dtype, actions
    optimizer = agent.optimizers["world_model"]
    rng = np.random.default_rng(0)
    for _ in range(UPDATES):
        loss, _, _ = agent.world_model.loss(windows(episodes, rng))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    agent.updates.fill_(UPDATES)
    run_dir = tmp_path / name
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict()))
    torch.save({"agent": agent.state_dict()}, run_dir / "checkpoints" / f"learner-{UPDATES:09d}.pt")
    return run_dir


def cdreamer_probe(*args):
    return subprocess.run([sys.executable, "-m", "cdreamer", "probe", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def test_each_model_predicts_the_task_it_was_trained_on_best(tmp_path):
    cfg = config()
    spec = sequence_spec(TASKS, cfg.run.obs_mode)
    data = probe_episodes(cfg, spec[2], episodes=6, seed=1)  # not the probe's own seed-0 episodes
    data = {task: [e for e in eps if len(e["reward"]) >= T] for task, eps in data.items()}
    runs = {task: trained_run(tmp_path, f"on-{i}", data[task], cfg, spec)
            for i, task in enumerate(TASKS)}
    out = tmp_path / "probe.json"
    done = cdreamer_probe(*runs.values(), "--episodes", 3, "--out", out)
    assert done.returncode == 0, done.stderr
    rows = json.loads(out.read_text())
    assert {(r["run"], r["task"]) for r in rows} == {(str(d), t) for d in runs.values() for t in TASKS}
    assert all(r["updates"] == UPDATES for r in rows)
    recon = {(r["run"], r["task"]): r["recon_loss"] for r in rows}
    for task, other in (TASKS, TASKS[::-1]):
        assert recon[str(runs[task]), task] < recon[str(runs[other]), task], recon
    assert "| run | updates | task |" in done.stdout  # the table, with each loss's multiple
    # Per object id, the cells holding it and the fraction the reconstruction got right.
    probed = probe_episodes(cfg, spec[2], episodes=3, seed=0)
    for r in rows:
        objects = np.concatenate([e["obs"][..., 0].ravel() for e in probed[r["task"]]])
        ids, counts = np.unique(objects, return_counts=True)
        assert {int(k): n for k, (n, _) in r["decoded"].items()} == dict(zip(ids.tolist(), counts.tolist()))
        assert all(0.0 <= acc <= 1.0 for _, acc in r["decoded"].values())
        if r["run"] == str(runs[r["task"]]):  # walls and floor, learned on this task
            common = str(int(ids[counts.argmax()]))
            assert r["decoded"][common][1] > 0.9, r["decoded"]
    assert "worst decoded" in done.stdout

    again = cdreamer_probe(*runs.values(), "--episodes", 3, "--out", tmp_path / "again.json")
    assert again.returncode == 0, again.stderr
    assert json.loads((tmp_path / "again.json").read_text()) == rows  # seeded: same figures


def probe_here(capsys, *args) -> SimpleNamespace:
    """`cdreamer probe` failing in this process (each command would spend seconds importing):
    its exit status and stderr, a sys.exit message included as Python would print it."""
    threads = torch.get_num_threads()  # main() sets one thread
    try:
        with pytest.raises(SystemExit) as exited:
            cli.main(["probe", *map(str, args)])
    finally:
        torch.set_num_threads(threads)
    code, stderr = exited.value.code, capsys.readouterr().err
    if isinstance(code, str):
        code, stderr = 1, stderr + code + "\n"
    return SimpleNamespace(returncode=code, stderr=stderr)


def test_bad_run_dirs_are_one_clear_error(tmp_path, capsys):
    cfg = config()
    empty = tmp_path / "empty"
    empty.mkdir()
    done = cdreamer_probe(empty)  # the command itself
    assert done.returncode != 0 and "RUN_DIR" in done.stderr and "no config.yaml" in done.stderr
    assert "Traceback" not in done.stderr

    no_checkpoint = tmp_path / "fresh"
    no_checkpoint.mkdir()
    (no_checkpoint / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict()))
    done = probe_here(capsys, no_checkpoint)
    assert done.returncode != 0 and "no checkpoint yet" in done.stderr

    (no_checkpoint / "checkpoints").mkdir()
    (no_checkpoint / "checkpoints" / "learner-000000001.pt").write_bytes(b"")  # never read:
    other = tmp_path / "other"  # the sequences differ, which is checked first
    (other / "checkpoints").mkdir(parents=True)
    (other / "checkpoints" / "learner-000000001.pt").write_bytes(b"")
    other_cfg = load(["minigrid3-cpu"], ['run.tasks=["MiniGrid-DoorKey-5x5-v0"]',
                                         "run.steps_per_task=[1000]"])
    (other / "config.yaml").write_text(yaml.safe_dump(other_cfg.to_dict()))
    done = probe_here(capsys, no_checkpoint, other)
    assert done.returncode != 0 and "run.tasks" in done.stderr and "differs" in done.stderr

    done = probe_here(capsys, no_checkpoint, "--episodes", 0)
    assert done.returncode != 0 and "--episodes" in done.stderr
    assert not (tmp_path / "probe.json").exists()


def test_a_run_on_a_named_sequence_is_probed_on_its_tasks():
    cfg = load(["minigrid3-cpu"], ["run.tasks=[minigrid3]", "run.time_limit=20"])
    action_dim = sequence_spec(expand_tasks(["minigrid3"]), "symbolic").action_dim
    episodes = probe_episodes(cfg, action_dim, episodes=1, seed=0)
    assert list(episodes) == expand_tasks(["minigrid3"]) and len(expand_tasks(["minigrid3"])) == 3


def test_goal_imagination_counts_the_goal_steps_and_scores_them(tmp_path):
    """The goal columns cover exactly the episodes that end terminal with a reward; an untrained
    model's zero-initialised reward head gives 0 there, posterior and prior alike."""
    from cdreamer.probe import goal_imagination
    cfg = load(["minigrid3-cpu"], ['run.tasks=["MiniGrid-Empty-5x5-v0"]', "run.steps_per_task=[1000]",
                                   "run.time_limit=60"])
    spec = sequence_spec(["MiniGrid-Empty-5x5-v0"], "symbolic")
    episodes = probe_episodes(cfg, spec.action_dim, episodes=12, seed=0)["MiniGrid-Empty-5x5-v0"]
    goals = sum(bool(e["is_terminal"][-1] and e["reward"][-1] > 0) for e in episodes)
    assert 0 < goals < len(episodes)  # random actions: some reach it in 60 steps, some not
    torch.manual_seed(0)
    found = goal_imagination(Agent(*spec[:3], cfg).eval(), episodes)
    assert found["goal_steps"] == goals
    assert found["goal_kl"] > 0
    assert abs(found["goal_reward_posterior"]) < 1e-6 and abs(found["goal_reward_imagined"]) < 1e-6
    assert goal_imagination(Agent(*spec[:3], cfg).eval(), [e for e in episodes if e["reward"][-1] <= 0]) == \
        {"goal_steps": 0, "goal_kl": None, "goal_reward_posterior": None, "goal_reward_imagined": None}


def test_the_worst_decoded_values_come_first_and_other_observations_have_none():
    from cdreamer.probe import worst_decoded, grid_decoding
    decoded = {62: [625, 0.0], 46: [13840, 1.0], 60: [535, 0.0], 32: [30000, 0.99], 0: [10, 0.5]}
    assert worst_decoded(decoded) == "'>' 0.00 of 625, '<' 0.00 of 535, 0 0.50 of 10"
    assert worst_decoded(json.loads(json.dumps(decoded))) == worst_decoded(decoded)  # rows read back from --out
    assert worst_decoded(None) == "-"
    cfg = load(["dreamerv3", "tiny"], ['run.tasks=["CartPole-v1"]', "run.steps_per_task=[1000]",
                                      "run.obs_mode=symbolic"])
    spec = sequence_spec(["CartPole-v1"], "symbolic")
    episodes = probe_episodes(cfg, spec.action_dim, episodes=1, seed=0)["CartPole-v1"]
    assert grid_decoding(Agent(*spec[:3], cfg).eval(), episodes) is None  # a vector observation
