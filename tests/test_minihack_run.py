"""`minihack4-cpu` end to end: `cdreamer train --preset minihack4-cpu` with real Ray (2 CPUs),
replay server, actor workers, learner and evaluator, the preset's model and observations
unchanged, the budget cut to 800 steps per task; one worker is killed mid-run. (minigrid3-cpu
runs end to end in test_train.py, the paper presets in test_paper_presets.py.)"""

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

PRESET, TOTAL = "minihack4-cpu", 3200  # env steps of the run
TASKS = expand_tasks(load([PRESET]).run.tasks)
SETTINGS = [f"run.steps_per_task=[{TOTAL // len(TASKS)}]", "replay.prefill=300",
            "train_ratio=1", f"eval.every={TOTAL}", "eval.episodes=1", "learner.log_every=1"]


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
def test_a_minihack_run_trains_evaluates_survives_a_killed_worker_and_leaves_no_temp_dirs(tmp_path):
    """NLE keeps per-env files in temporary directories that only close() removes: a killed
    worker's restart removes its predecessor's, the run's stop closes the rest and removes what
    an actor killed mid-restart left."""
    before = _ours(os.listdir(tempfile.gettempdir()))
    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "cdreamer", "train", "--preset", PRESET, "--run-dir",
               str(run_dir), "--num-cpus", "2", "--no-progress", "--set", *SETTINGS]
    with open(tmp_path / "train.log", "w") as log:
        proc = subprocess.Popen(command, stdout=log, stderr=log)
        killed, end = False, time.monotonic() + 500
        while proc.poll() is None and time.monotonic() < end:
            path = run_dir / "metrics.jsonl"
            trained = path.exists() and any(r["kind"] == "train" for r in read_records(path))
            workers = _env_workers(proc.pid) if trained and not killed else []
            if workers:  # mid-run: the learner has started, 2000+ steps are still to come
                os.kill(workers[0], signal.SIGKILL)
                killed = True
            time.sleep(0.2)
        assert proc.wait(60) == 0, (tmp_path / "train.log").read_text()[-3000:]
    assert "Traceback" not in (tmp_path / "train.log").read_text()
    assert yaml.safe_load((run_dir / "config.yaml").read_text()) == load([PRESET], SETTINGS).to_dict()
    records = read_records(run_dir / "metrics.jsonl")
    assert [r for r in records if r["kind"] == "train"][-1]["updates"] > 0
    evals = {(r["task"], r["env_step"]) for r in records if r["kind"] == "eval"}
    assert evals == {(task, step) for task in TASKS for step in (0, TOTAL)}
    events = [r["event"] for r in records if r["kind"] == "status"]
    assert killed and "worker_died" in events, events  # restarted before the end, or not yet
    assert _ours(os.listdir(tempfile.gettempdir())) - before == set()
