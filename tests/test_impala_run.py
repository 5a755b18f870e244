"""IMPALA and CLEAR as methods of `cdreamer train | resume | report`: the same workers, replay
server (a queue table of unrolls beside the episodes), evaluator and records as Dreamer."""

import os
import signal
import time

from cdreamer.records import RECORD_KEYS
from cdreamer.report import build
from tests.test_train import (SHORT, STEPS, TASKS, alive, cdreamer, log, output, records,  # noqa: F401
                              stop_and_resume, wait_for)

SETTINGS = [f"run.steps_per_task=[{STEPS}]", "run.time_limit=40", "run.chunk_steps=10",
            "run.max_lead=200", f"eval.every={STEPS}", "eval.episodes=2", "learner.log_every=3",
            "learner.checkpoint_every=10", "replay.capacity_steps=100000"]


def test_clear_trains_stops_resumes_and_its_records_are_every_methods(tmp_path, log):  # noqa: F811
    run_dir = tmp_path / "run"
    stop_and_resume(run_dir, cdreamer("train", "--preset", "minigrid3-cpu", "clear", "--run-dir",
                                      str(run_dir), *SHORT, "--set", *SETTINGS, log=log), log)
    assert "Traceback" not in output(log)

    assert records(run_dir, "run")[0]["method"] == "clear"
    evals = records(run_dir, "eval")
    assert all(set(r) == RECORD_KEYS["eval"] for r in evals)
    assert [r["env_step"] for r in evals if r["task"] == TASKS[0]][-1] == 3 * STEPS
    assert all(r["policy_version"] > 0 for r in evals if r["env_step"] >= 2 * STEPS)
    trains = records(run_dir, "train")
    updates = [r["updates"] for r in trains]
    # (the driver logs the learner's latest record at each poll: on a fast machine few of them)
    assert trains and updates == sorted(set(updates))
    assert learned(run_dir) > updates[0]
    assert all({"policy_cloning_loss", "value_cloning_loss", "importance_ratio"} <= set(r) for r in trains)
    # each update: 8 fresh unrolls of 20 transitions (the train ratio 2 counts the replayed 8 too)
    assert all(r["train_ratio"] <= 2 * (1 + 320 / r["env_step"]) for r in trains)
    final = records(run_dir, "replay")[-1]["steps_by_task"]
    assert set(final) == set(TASKS)  # the reservoir still holds the first task's episodes
    report, _ = build([run_dir])
    assert not report["skipped"] and list(report["methods"]) == ["clear"]


def learned(run_dir) -> int:
    """The update count of the learner's last checkpoint (one is written at every stop)."""
    return int(sorted((run_dir / "checkpoints").glob("learner-*.pt"))[-1].stem.split("-")[1])


def test_clear_in_lockstep_starts_before_any_episode_has_ended(tmp_path, log):  # noqa: F811
    """The workers' lead (200 steps) is over before any 250-step episode can end, so the
    persistent table is empty at the first updates: CLEAR trains on its fresh unrolls alone
    until it holds one (as CORA's CLEAR does), rather than waiting for it forever."""
    run_dir = tmp_path / "run"
    proc = cdreamer("train", "--preset", "minigrid3-cpu", "clear", "--run-dir", str(run_dir),
                    *SHORT, "--set", *SETTINGS, "run.time_limit=250", "run.lockstep=true", log=log)
    assert proc.wait(300) == 0, output(log)
    status = records(run_dir, "status")
    assert status[-1]["event"] == "finished"
    # lockstep: every whole batch of 8 fresh unrolls was learned
    assert learned(run_dir) >= status[-1]["env_step"] // (8 * 20) - 8


def test_a_killed_impala_run_resumes_and_finishes(tmp_path, log):  # noqa: F811
    """After kill -9 the learner resumes from its last checkpoint and the workers' lead is
    what the queue still holds, so neither waits for the other (the unrolls handed out before
    the crash are gone either way)."""
    run_dir = tmp_path / "run"
    proc = cdreamer("train", "--preset", "minigrid3-cpu", "impala", "--run-dir", str(run_dir),
                    *SHORT, "--set", *SETTINGS, "learner.checkpoint_every=5", log=log)
    wait_for(run_dir, lambda rs: any(r["kind"] == "train" for r in rs), proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(30)
    server, end = records(run_dir, "status")[0]["replay_pid"], time.monotonic() + 30
    while alive(server) and time.monotonic() < end:  # it stops with its owner
        time.sleep(0.2)
    proc = cdreamer("resume", str(run_dir), *SHORT, log=log)
    assert proc.wait(300) == 0, output(log)
    assert [s["event"] for s in records(run_dir, "status")] == ["started", "resumed", "finished"]
    assert [r["env_step"] for r in records(run_dir, "eval") if r["task"] == TASKS[0]][-1] == 3 * STEPS
    assert learned(run_dir) > records(run_dir, "train")[0]["updates"]  # it went on learning
