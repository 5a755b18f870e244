"""The paper-scale presets (minigrid3, minihack4, minihack8): their settings against the paper's
DreamerV2 table (reference.md), and a CPU smoke run of each through `cdreamer train --preset P`
(real Ray with 2 CPUs, replay server, actor workers, learner and evaluator).

The smoke keeps what makes the presets paper scale: the full-size model, 64x64 pixels, every
task of the sequence, the 100-step time limit. It cuts the budgets to 3000 env steps, and the
batch to 2 x 50: a paper batch (16 x 50) update of this model takes 43 to 70 s on these 2
shared cores (docs/bench/paper_presets.md), a 2 x 50 one 7 to 9 s. The pacing allows exactly
one update, whatever the machine's speed: `run.max_lead` holds the actors at 2500 steps until it
is done, and the second would need 4500 steps received, more than the 3000 of the schedule plus
the most the actors can overshoot it (their last calls, 2 x 4 envs x 25 steps, and the episodes
then still open, 2 x 4 x 100 steps: 1000).
"""

import subprocess
import sys

import pytest
import yaml

from actors.envs import TASK_SEQUENCES
from cdreamer.records import read_records
from learner.config import load

PRESETS = {"minigrid3": 750_000, "minihack4": 1_000_000, "minihack8": 1_000_000}  # steps/task
PAPER_MODEL = {"deter": 1024, "stoch": 32, "classes": 32, "units": 400, "layers": 4,
               "cnn_depth": 48, "act": "elu", "unimix": 0.0}
PAPER = {  # reference.md's DreamerV2 table, as the config expresses it
    "minigrid3": {"behavior.actor_lr": 8e-5, "behavior.critic_lr": 2e-4,
                  "behavior.entropy": 3e-3, "model.norm": False,
                  "replay.capacity_steps": 2_000_000, "eval.every": 10_000},
    "minihack4": {"behavior.actor_lr": 1e-4, "behavior.critic_lr": 1e-4,
                  "behavior.entropy": 2e-3, "model.norm": True,
                  "replay.capacity_steps": 1_000_000, "eval.every": 50_000},
    "minihack8": {"behavior.actor_lr": 1e-4, "behavior.critic_lr": 1e-4,
                  "behavior.entropy": 2e-3, "model.norm": True,
                  "replay.capacity_steps": 2_000_000, "eval.every": 50_000},
}
COMMON = {"algo": "dreamerv2", "precision": "float32", "batch_size": 16, "batch_length": 50,
          "train_ratio": 80.0, "world_model.lr": 1e-4, "world_model.eps": 1e-5,
          "world_model.clip": 100.0, "world_model.kl_scale": 1.0, "world_model.kl_balance": 0.8,
          "world_model.kl_free": 0.0, "behavior.horizon": 15, "behavior.discount": 0.99,
          "behavior.lam": 0.95, "behavior.eps": 1e-5, "behavior.clip": 100.0,
          "behavior.slow_critic_every": 100, "behavior.slow_critic_mix": 1.0,
          "run.obs_mode": "pixels", "run.time_limit": 100, "replay.prefill": 10_000}

TOTAL, PREFILL = 3000, 500  # env steps of the smoke run; random acting before any update
SMOKE = ["batch_size=2", "train_ratio=0.05",  # 2 x 50 rows per update: one per 2000 env steps
         f"replay.prefill={PREFILL}", "run.max_lead=2000", f"eval.every={TOTAL}",
         "eval.episodes=1", "learner.log_every=1", "learner.publish_every=1", "replay.fsync=false"]


def lookup(config: dict, dotted: str):
    for part in dotted.split("."):
        config = config[part]
    return config


@pytest.mark.parametrize("preset", PRESETS)
def test_the_presets_resolve_to_the_papers_settings(preset):
    config = load([preset]).to_dict()
    assert {k: config["model"][k] for k in PAPER_MODEL} == PAPER_MODEL
    expected = {**COMMON, **PAPER[preset], "run.tasks": [preset],
                "run.steps_per_task": [PRESETS[preset]]}
    assert {k: lookup(config, k) for k in expected} == expected


@pytest.mark.timeout(600)  # 50-100 s each here; several times that while the cores are busy
@pytest.mark.parametrize("preset", PRESETS)
def test_a_smoke_run_trains_the_full_size_model_and_evaluates_every_task(preset, tmp_path):
    tasks = TASK_SEQUENCES[preset]
    run_dir = tmp_path / "run"
    settings = [*SMOKE, f"run.steps_per_task=[{TOTAL // len(tasks)}]"]
    result = subprocess.run(
        [sys.executable, "-m", "cdreamer", "train", "--preset", preset, "--run-dir", str(run_dir),
         "--num-cpus", "2", "--no-progress", "--set", *settings],
        capture_output=True, text=True, timeout=540)
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr[-3000:]

    snapshot = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert snapshot == load([preset], settings).to_dict()  # the preset, only budgets changed
    assert {k: snapshot["model"][k] for k in PAPER_MODEL} == PAPER_MODEL
    records = read_records(run_dir / "metrics.jsonl")
    train = [r for r in records if r["kind"] == "train"]
    assert [r["updates"] for r in train] == [1]
    evals = [r for r in records if r["kind"] == "eval"]
    assert {(r["task"], r["env_step"]) for r in evals} == {
        (task, step) for task in tasks for step in (0, TOTAL)}
