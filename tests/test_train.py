"""`cdreamer train` / `cdreamer resume` end to end: real Ray (2 CPUs), a real replay server
process, the real learner, two actor workers and the evaluator on a short CPU preset."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cdreamer import cli
from cdreamer.records import RECORD_KEYS, read_records
from cdreamer.run import code_version

TASKS = ["MiniGrid-DoorKey-5x5-v0", "MiniGrid-SimpleCrossingS5N1", "MiniGrid-LavaCrossingS5N1"]
STEPS = 600  # per task
SHORT = ["--num-cpus", "2", "--no-progress"]
SETTINGS = [f"run.steps_per_task=[{STEPS}]", "run.time_limit=40", "run.chunk_steps=10",
            "run.max_lead=200", "replay.prefill=200", f"eval.every={STEPS}", "eval.episodes=2",
            "train_ratio=2", "learner.publish_every=3", "learner.log_every=3",
            "learner.checkpoint_every=10", "replay.capacity_steps=100000"]


def cdreamer(*args, log):
    return subprocess.Popen([sys.executable, "-m", "cdreamer", *args], stdout=log, stderr=log,
                            start_new_session=True)


def train(run_dir, log, *extra):
    return cdreamer("train", "--preset", "minigrid3-cpu", "--run-dir", str(run_dir), *SHORT,
                    "--set", *SETTINGS, *extra, log=log)


def records(run_dir, kind=None):
    path = run_dir / "metrics.jsonl"
    found = read_records(path) if path.exists() else []
    return [r for r in found if kind is None or r["kind"] == kind]


def wait_for(run_dir, predicate, proc, timeout=240):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate(records(run_dir)):
            return
        assert proc.poll() is None, f"cdreamer exited with {proc.returncode} first"
        time.sleep(0.5)
    raise TimeoutError("the run did not get there in time")


def evaluated(step):
    return lambda rs: any(r["kind"] == "eval" and r["env_step"] >= step for r in rs)


def stop_and_resume(run_dir, proc, log) -> None:
    """Once the run has evaluated at STEPS and trained: SIGINT, then `resume` to its end."""
    wait_for(run_dir, lambda rs: evaluated(STEPS)(rs) and any(r["kind"] == "train" for r in rs),
             proc)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(120) == 0, output(log)
    proc = cdreamer("resume", str(run_dir), *SHORT, log=log)
    assert proc.wait(300) == 0, output(log)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return not open(f"/proc/{pid}/stat").read().split()[2] == "Z"


@pytest.fixture
def log(tmp_path):
    with open(tmp_path / "cdreamer.log", "w+") as f:
        yield f


def output(log) -> str:
    log.flush()
    log.seek(0)
    return log.read()


def test_a_run_trains_evaluates_switches_tasks_and_survives_a_dead_actor(tmp_path, log):
    run_dir = tmp_path / "run"
    proc = train(run_dir, log, "--token", "s3cret")  # every component authenticates
    wait_for(run_dir, lambda rs: any(r["kind"] == "actors" and all(r["pid"]) for r in rs), proc)
    server_pid = records(run_dir, "status")[0]["replay_pid"]
    assert b"s3cret" not in open(f"/proc/{server_pid}/cmdline", "rb").read()  # not shown by ps
    victim, other = next(r for r in records(run_dir, "actors") if all(r["pid"]))["pid"]
    # Ray takes seconds to notice the death and restart the worker, longer than the rest of this
    # short run may take; with the other worker paused no steps are taken until it is back.
    os.kill(other, signal.SIGSTOP)
    os.kill(victim, signal.SIGKILL)  # Ray restarts the worker; the run goes on
    try:
        wait_for(run_dir, lambda rs: any(r.get("event") == "worker_restarted" for r in rs), proc)
    finally:
        os.kill(other, signal.SIGCONT)
    assert proc.wait(240) == 0, output(log)
    assert "Traceback" not in output(log)

    run = records(run_dir, "run")
    assert run == [{"kind": "run", "method": "dreamerv3/fifo", "seed": 0, "tasks": TASKS,
                    "steps_per_task": [STEPS] * 3}]
    evals = records(run_dir, "eval")
    assert all(set(r) == RECORD_KEYS["eval"] for r in evals)
    # The lag is on record: the steps reached at the start (>= the nominal point) and the
    # update count of the weights used (0 only for the untrained policy).
    assert all(r["actual_env_step"] >= r["env_step"] for r in evals)
    assert all((r["updates"] > 0) == (r["policy_version"] > 0) for r in evals)
    assert max(r["updates"] for r in evals) > 0
    points = [0, STEPS, 2 * STEPS, 3 * STEPS]
    for index, task in enumerate(TASKS):  # every task at every evaluation point, once
        mine = [r for r in evals if r["task"] == task]
        assert [r["env_step"] for r in mine] == points
        assert all(r["task_index"] == index and r["episodes"] == 2 and 0 <= r["success"] <= 1
                   for r in mine)
    replay = records(run_dir, "replay")
    assert [r["env_step"] for r in replay] == points
    assert set(replay[-1]["steps_by_task"]) == set(TASKS)  # every task's episodes reached it
    collect = records(run_dir, "collect")  # the actors' own episodes, per task, each phase
    assert {r["task"] for r in collect} == set(TASKS)
    assert all(r["episodes"] > 0 and 0 <= r["success"] <= 1 for r in collect)
    assert sum(r["episodes"] for r in collect) >= 3 * STEPS // 40  # each at most 40 steps
    phases = records(run_dir, "phase")
    assert [(p["task"], p["phase"]) for p in phases] == [(TASKS[1], 1), (TASKS[2], 2)]
    overshoot = 2 * 4 * (10 + 40)  # workers x envs x (chunk_steps + time_limit)
    assert all(STEPS * p["phase"] <= p["env_step"] < STEPS * p["phase"] + overshoot for p in phases)
    actors = records(run_dir, "actors")
    assert not any(actors[0]["version"])  # random prefill acting before the first weights
    assert min(actors[-1]["version"]) > max(actors[-2]["version"]) > 0  # newer weights taken
    assert actors[-1]["task"] == [TASKS[2]] * 2
    train_records = records(run_dir, "train")
    assert train_records and train_records[-1]["updates"] > train_records[0]["updates"]
    status = records(run_dir, "status")
    assert [s["event"] for s in status] == ["started", "worker_died", "worker_restarted", "finished"]
    assert status[2]["pid"] != victim
    assert status[0]["code"] == code_version() is not None  # the commit the run was made at
    assert status[-1]["env_step"] >= 3 * STEPS
    assert not alive(status[0]["replay_pid"])  # the replay server was stopped
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    assert (run_dir / "config.yaml").exists()

    newest = sorted((run_dir / "checkpoints").glob("learner-*.pt"))[-1]  # the learner's own format
    probe = subprocess.run([sys.executable, "-m", "cdreamer", "probe", str(run_dir), "--episodes",
                            "1", "--out", str(tmp_path / "probe.json")], capture_output=True, text=True)
    assert probe.returncode == 0, probe.stderr
    rows = json.loads((tmp_path / "probe.json").read_text())
    assert [r["task"] for r in rows] == TASKS
    assert all(r["updates"] == int(newest.stem.split("-")[1]) for r in rows)


def test_stop_kill_and_resume_count_every_env_step_once(tmp_path, log, start_server):
    run_dir = tmp_path / "run"
    proc = train(run_dir, log)
    # The learner's first train record can come after the first evaluation on a fast machine.
    wait_for(run_dir, lambda rs: evaluated(STEPS)(rs) and any(r["kind"] == "train" for r in rs),
             proc)
    proc.send_signal(signal.SIGTERM)  # a clean stop
    assert proc.wait(120) == 0, output(log)
    assert f"cdreamer resume {run_dir}" in output(log)
    stopped = records(run_dir, "status")[-1]
    assert stopped["event"] == "stopped"

    proc = cdreamer("resume", str(run_dir), *SHORT, log=log)
    wait_for(run_dir, evaluated(2 * STEPS), proc)
    resumed = [s for s in records(run_dir, "status") if s["event"] == "resumed"]
    assert resumed[0]["env_step"] == stopped["env_step"]  # counting goes on from the stop
    os.killpg(proc.pid, signal.SIGKILL)  # a crash: the driver and everything in its group
    proc.wait(30)
    server_pid = resumed[0]["replay_pid"]
    end = time.monotonic() + 30
    while alive(server_pid) and time.monotonic() < end:  # it stops with its owner ...
        time.sleep(0.2)
    assert not alive(server_pid)  # ... so the data dir's lock is free for the resume

    proc = cdreamer("resume", str(run_dir), *SHORT, log=log)
    assert proc.wait(240) == 0, output(log)
    events = [s["event"] for s in records(run_dir, "status")]
    assert events == ["started", "stopped", "resumed", "resumed", "finished"]
    for task in TASKS:  # no evaluation point twice, none missing
        assert [r["env_step"] for r in records(run_dir, "eval") if r["task"] == task] == \
            [0, STEPS, 2 * STEPS, 3 * STEPS]
    # ... and each after a resume with the resumed learner's weights, also one due at once
    # (before, a fresh learner may not have published yet)
    assert all(r["policy_version"] > 0 for r in records(run_dir, "eval")
               if r["env_step"] > stopped["env_step"])
    # The learner resumes too: after the clean stop exactly where it was; after the crash
    # from its last checkpoint (every 10 updates), so a few updates are redone.
    segments, current = [], []
    for r in records(run_dir):
        if r["kind"] == "status" and r["event"] == "resumed":
            segments.append(current)
            current = []
        elif r["kind"] == "train":
            current.append(r["updates"])
    segments.append(current)
    assert all(seg == sorted(seg) and seg for seg in segments), segments
    assert segments[1][0] > segments[0][-1]
    assert segments[1][-1] - 10 <= segments[2][0] - 3

    # The run's count is exactly the env steps stored (capacity evicted nothing).
    final = records(run_dir, "status")[-1]["env_step"]
    server = start_server(data_dir=run_dir / "replay", capacity=100_000)
    with server.client() as client:
        info = client.info()
    assert info["num_steps"] - info["num_episodes"] == final
    assert info["steps_received"] - info["episodes_received"] == final


def children_named(parent: int, prefix: str) -> list[int]:
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            title = (stat.parent / "cmdline").read_bytes().split(b"\0")[0].decode()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == parent and title.startswith(prefix):
            pids.append(int(stat.parent.name))
    return pids


def test_a_worker_that_keeps_dying_fails_the_run_in_one_line(tmp_path, log):
    """Fault injection: every worker process of this run is killed as soon as it appears, so
    none finishes a call after its first death; after run.worker_recovery_s the run fails
    naming the worker and the setting, with a `failed` record (no hang, no traceback)."""
    run_dir = tmp_path / "run"
    proc = train(run_dir, log, "run.worker_recovery_s=5")
    wait_for(run_dir, lambda rs: any(r["kind"] == "actors" and all(r["pid"]) for r in rs), proc)
    victim = next(r for r in records(run_dir, "actors") if all(r["pid"]))["pid"][0]
    raylet = int(Path(f"/proc/{victim}/stat").read_text().rsplit(")", 1)[1].split()[1])
    end = time.monotonic() + 180
    while proc.poll() is None and time.monotonic() < end:
        for pid in children_named(raylet, "ray::EnvWorker"):  # this run's workers only
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        time.sleep(0.05)
    assert proc.wait(60) != 0
    text = output(log)
    assert "died and has not finished a call in the 5 s since (run.worker_recovery_s)" in text
    assert "Traceback" not in text
    assert records(run_dir, "status")[-1]["event"] == "failed"


def test_bad_config_and_unreachable_replay_server_are_one_clear_message(tmp_path, capsys):
    def nothing_written():
        assert not (tmp_path / "run" / "metrics.jsonl").exists()  # nothing was started
        assert not (tmp_path / "run" / "config.yaml").exists()  # nor written

    # The command line itself, in its own process: exit status and stderr.
    for args, message in [
        (["--set", "run.actors=0"], "run.actors: invalid value 0"),
        (["--replay-address", "127.0.0.1:9", "--replay-wait", "1"],
         "replay server at 127.0.0.1:9 unreachable (waited 1 s, --replay-wait)"),
    ]:
        result = subprocess.run([sys.executable, "-m", "cdreamer", "train", "--run-dir",
                                 str(tmp_path / "run"), *args], capture_output=True, text=True,
                                timeout=120)
        assert result.returncode == 2 and message in result.stderr, result.stderr
        assert "Traceback" not in result.stderr
        nothing_written()

    # The rest in this process (each a subprocess would spend seconds importing): the same
    # entry point, exit status and message.
    for args, message in [
        (["--set", "run.tasks=[MiniGrid-Nope-v0]"], "run.steps_per_task: 3 values for 1 tasks"),
        (["--set", "run.tasks=[MiniGrid-Nope-v0]", "run.steps_per_task=[1000]"],
         "run.tasks: 'MiniGrid-Nope-v0' cannot be made"),
        (["--set", "replay.sampling=uncertainty"], "replay.sampling: uncertainty needs"),
        (["--preset", "minigrid3-cpu", "clear", "--set", "replay.sampling=uncertainty"],
         "Plan2Explore's scores, which clear has not"),
        (["--set", "device=cuda"], "device: cuda needs run.learner_gpus > 0"),
        (["--preset", "minihack4-cpu", "--set", "model.grid_values=16"],
         "model.grid_values: 16, but the tasks' symbolic observations take 128 values"),
        (["--log-level", "loud"], "--log-level"),
        (["--replay-address", "127.0.0.1:9", "--replay-wait", "0"],
         "argument --replay-wait: expected finite seconds > 0, got '0'"),
        (["--replay-address", "127.0.0.1:9", "--replay-wait", "inf"],
         "argument --replay-wait: expected finite seconds > 0, got 'inf'"),
    ]:
        with pytest.raises(SystemExit) as exited:
            cli.main(["train", "--run-dir", str(tmp_path / "run"), *args])
        stderr = capsys.readouterr().err
        assert exited.value.code == 2 and message in stderr, (args, stderr)
        assert "Traceback" not in stderr
        nothing_written()


def test_a_replay_server_that_dies_mid_run_ends_it_in_one_line_with_a_failed_record(tmp_path):
    """stop() used to query the dead server inside its `finally` and raise a traceback, which
    skipped Ray's shutdown, the log's close and the `failed` record."""
    run_dir = tmp_path / "run"
    with open(tmp_path / "train.log", "w") as out:
        proc = train(run_dir, out)
        try:
            wait_for(run_dir, evaluated(0), proc)
            server = subprocess.run(["pgrep", "-f", "--", f"--data-dir {run_dir / 'replay'}"],
                                    capture_output=True, text=True).stdout.split()
            assert len(server) == 1, server
            os.kill(int(server[0]), signal.SIGKILL)
            assert proc.wait(180) != 0
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    log = (tmp_path / "train.log").read_text()
    assert "Traceback" not in log, log[-3000:]
    assert log.strip().splitlines()[-1].startswith("cdreamer: error: replay server"), log[-2000:]
    assert records(run_dir, "status")[-1]["event"] == "failed"


TIMINGS = ("time", "updates_per_s", "replay_wait_fraction")


def _untimed(run_dir, kinds=("train", "eval", "replay", "collect", "phase", "actors")):
    return [{k: v for k, v in r.items() if k not in TIMINGS and k != "pid"}
            for r in records(run_dir) if r["kind"] in kinds]


def test_two_lockstep_runs_of_one_seed_give_identical_records(tmp_path, log):
    """run.lockstep: workers, learner and evaluator take turns, so a seed repeats exactly:
    every train, eval, replay-composition and collect record equal (timings aside)."""
    runs = [tmp_path / "a", tmp_path / "b"]
    for run_dir in runs:
        proc = train(run_dir, log, "run.lockstep=true", "seed=3")
        assert proc.wait(timeout=400) == 0, output(log)[-3000:]
    first, second = (_untimed(r) for r in runs)
    kinds = [r["kind"] for r in first]
    assert kinds.count("eval") == 3 * 4 and kinds.count("train") >= 5, kinds
    assert {r["updates"] for r in first if r["kind"] == "train"} != {0}
    assert first == second
    evals = [r for r in first if r["kind"] == "eval"]
    assert all(r["actual_env_step"] - r["env_step"] <= ROUND for r in evals)  # each in its round
    assert [r["policy_version"] for r in evals[:3]] == [0, 0, 0]  # point 0: untrained


# A lockstep round's env steps: every env one chunk, plus the episodes it finishes.
ROUND = 2 * 4 * (10 + 40)


def test_a_lockstep_run_resumes_with_its_learner_count_and_weights(tmp_path, log):
    """After a stop and `resume`, lockstep trains only the updates still earned (the train
    ratio holds), the workers get the resumed weights, and every evaluation is on time."""
    run_dir = tmp_path / "run"
    stop_and_resume(run_dir, train(run_dir, log, "run.lockstep=true"), log)
    trains = records(run_dir, "train")
    updates = [r["updates"] for r in trains]
    assert updates == sorted(set(updates)), updates  # none done twice
    assert all(r["train_ratio"] <= 2 * (1 + 64 / r["env_step"]) for r in trains)
    evals = records(run_dir, "eval")
    assert [r["env_step"] for r in evals if r["task"] == TASKS[0]] == [0, STEPS, 2 * STEPS, 3 * STEPS]
    assert all(r["actual_env_step"] - r["env_step"] <= ROUND for r in evals)
    resumed_at = next(r for r in records(run_dir, "status") if r["event"] == "resumed")["env_step"]
    assert all(r["policy_version"] > 0 for r in evals if r["env_step"] > resumed_at)
    # exactly the updates the final env steps earn: none lost or repeated across the resume
    final = next(r for r in records(run_dir, "status") if r["event"] == "finished")["env_step"]
    earned = (final - 200) * 2 // (4 * 16)  # replay.prefill, train_ratio, batch_size x length
    last = sorted((run_dir / "checkpoints").glob("learner-*.pt"))[-1]
    assert int(last.stem.split("-")[1]) == earned, (last.name, final)
