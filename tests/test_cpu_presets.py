"""The CPU-scale presets (minigrid3-cpu, minihack4-cpu) end to end: `cdreamer train --preset P`
with real Ray (2 CPUs), replay server, actor workers, learner and evaluator, the preset's model
and observations unchanged, the budget cut to a few hundred steps per task."""

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml

from actors.schedule import expand_tasks
from cdreamer.records import read_records
from learner.config import load

TOTAL = 1200  # env steps of the smoke run


def smoke(preset: str, run_dir, total: int = TOTAL, *extra: str) -> tuple[list[str], list[str]]:
    """(the command line, its --set settings): the preset with the budget cut to `total`."""
    tasks = expand_tasks(load([preset]).run.tasks)
    settings = [f"run.steps_per_task=[{total // len(tasks)}]", "replay.prefill=300",
                f"eval.every={total}", "eval.episodes=1", "learner.log_every=1", *extra]
    return [sys.executable, "-m", "cdreamer", "train", "--preset", preset, "--run-dir",
            str(run_dir), "--num-cpus", "2", "--no-progress", "--set", *settings], settings


@pytest.mark.timeout(600)
@pytest.mark.parametrize("preset", ["minigrid3-cpu", "minihack4-cpu"])
def test_a_cpu_preset_trains_and_evaluates_every_task(preset, tmp_path):
    run_dir = tmp_path / "run"
    command, settings = smoke(preset, run_dir)
    result = subprocess.run(command, capture_output=True, text=True, timeout=540)
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert yaml.safe_load((run_dir / "config.yaml").read_text()) == load([preset], settings).to_dict()
    records = read_records(run_dir / "metrics.jsonl")
    assert [r for r in records if r["kind"] == "train"][-1]["updates"] > 0
    evals = {(r["task"], r["env_step"]) for r in records if r["kind"] == "eval"}
    tasks = expand_tasks(load([preset]).run.tasks)
    assert evals == {(task, step) for task in tasks for step in (0, TOTAL)}


def _ours(names) -> set[str]:
    return {n for n in names if n.startswith(("nle", "cdreamer-"))}


def _descends_from(pid: int, ancestor: int) -> bool:
    while pid > 1:
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except OSError:
            return False
        if pid == ancestor:
            return True
    return False


def _env_workers(ancestor: int) -> list[int]:
    pids = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            title = cmdline.read_bytes().split(b"\0")[0]
        except OSError:
            continue
        pid = int(cmdline.parent.name)
        if title.startswith(b"ray::EnvWorker") and _descends_from(pid, ancestor):
            pids.append(pid)
    return pids


@pytest.mark.timeout(600)
def test_a_minihack_run_whose_worker_is_killed_leaves_no_temporary_directories(tmp_path):
    """NLE keeps per-env files in temporary directories that only close() removes: a killed
    worker's restart removes its predecessor's, and the run's stop closes the rest."""
    before = _ours(os.listdir(tempfile.gettempdir()))
    run_dir = tmp_path / "run"
    command = smoke("minihack4-cpu", run_dir, 4000, "train_ratio=1")[0]
    with open(tmp_path / "train.log", "w") as log:
        proc = subprocess.Popen(command, stdout=log, stderr=log)
        killed, end = False, time.monotonic() + 500
        while proc.poll() is None and time.monotonic() < end:
            path = run_dir / "metrics.jsonl"
            trained = path.exists() and any(r["kind"] == "train" for r in read_records(path))
            workers = _env_workers(proc.pid) if trained and not killed else []
            if workers:  # mid-run: the learner has started, 3000+ steps are still to come
                os.kill(workers[0], signal.SIGKILL)
                killed = True
            time.sleep(0.2)
        assert proc.wait(60) == 0, (tmp_path / "train.log").read_text()[-3000:]
    events = [r["event"] for r in read_records(run_dir / "metrics.jsonl") if r["kind"] == "status"]
    assert killed and "worker_restarted" in events, events
    assert _ours(os.listdir(tempfile.gettempdir())) - before == set()
