"""The CPU-scale presets (minigrid3-cpu, minihack4-cpu) end to end: `cdreamer train --preset P`
with real Ray (2 CPUs), replay server, actor workers, learner and evaluator, the preset's model
and observations unchanged, the budget cut to a few hundred steps per task."""

import subprocess
import sys

import pytest
import yaml

from actors.schedule import expand_tasks
from cdreamer.records import read_records
from learner.config import load

TOTAL = 1200  # env steps of the smoke run


@pytest.mark.timeout(600)
@pytest.mark.parametrize("preset", ["minigrid3-cpu", "minihack4-cpu"])
def test_a_cpu_preset_trains_and_evaluates_every_task(preset, tmp_path):
    tasks = expand_tasks(load([preset]).run.tasks)
    settings = [f"run.steps_per_task=[{TOTAL // len(tasks)}]", "replay.prefill=300",
                f"eval.every={TOTAL}", "eval.episodes=1", "learner.log_every=1"]
    run_dir = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "cdreamer", "train", "--preset", preset, "--run-dir", str(run_dir),
         "--num-cpus", "2", "--no-progress", "--set", *settings],
        capture_output=True, text=True, timeout=540)
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert yaml.safe_load((run_dir / "config.yaml").read_text()) == load([preset], settings).to_dict()
    records = read_records(run_dir / "metrics.jsonl")
    assert [r for r in records if r["kind"] == "train"][-1]["updates"] > 0
    evals = {(r["task"], r["env_step"]) for r in records if r["kind"] == "eval"}
    assert evals == {(task, step) for task in tasks for step in (0, TOTAL)}
