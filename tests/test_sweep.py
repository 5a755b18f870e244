"""`cdreamer sweep` on a local Ray cluster started here (`ray start --head`, 2 CPUs).

The head runs under `--block` and is stopped by ending that process, which stops only this
cluster: `ray stop` would stop every Ray on the machine, a training run beside the tests included.
"""

import argparse
import json
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import ray
from ray.util.placement_group import placement_group
from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

from cdreamer.run import Run, bundle_strategy, start_ray, trial_bundles
from cdreamer.sweep import (config_mismatch, main, parse_seeds, refuse_changed, trials,
                            variant_overrides)
from learner.config import load

RAY = str(Path(sys.executable).with_name("ray"))
TRIAL = ["run.tasks=[MiniGrid-Empty-5x5-v0]", "run.steps_per_task=[300]", "run.actors=1",
         "run.learner_cpus=0.5", "run.actor_cpus=0.5", "run.time_limit=30", "run.chunk_steps=10",
         "run.max_lead=100", "replay.prefill=100", "eval.every=300", "eval.episodes=2",
         "train_ratio=2", "learner.publish_every=2", "learner.log_every=2"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")  # one head for the file: each sweep is its own Ray job
def cluster():
    port = free_port()
    address = f"127.0.0.1:{port}"
    head = subprocess.Popen([RAY, "start", "--head", f"--port={port}",
                             "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
                             "--block"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while subprocess.run([RAY, "status", f"--address={address}"],
                             capture_output=True).returncode != 0:
            assert head.poll() is None and time.monotonic() < deadline, "the Ray head did not start"
            time.sleep(1)
        yield address
    finally:
        head.terminate()
        head.wait(120)


def sweep(directory, address, *extra):
    return subprocess.run([sys.executable, "-m", "cdreamer", "sweep", "--preset", "minigrid3-cpu",
                           "--variants", "fifo", "--ray-address", address, "--dir", str(directory),
                           "--no-progress", *extra], capture_output=True, text=True, timeout=600)


def test_two_trials_complete_a_rerun_skips_them_and_a_failing_trial_is_retried_once(
        cluster, tmp_path, capsys):
    result = sweep(tmp_path / "s", cluster, "--seeds", "0-1", "--set", *TRIAL)
    assert result.returncode == 0, result.stderr
    assert "2 of 2 trials done (0 skipped" in result.stderr
    for seed in (0, 1):
        records = [json.loads(line) for line in open(tmp_path / "s" / "fifo" / f"seed{seed}" / "metrics.jsonl")]
        assert records[0]["seed"] == seed and records[0]["method"] == "fifo"
        assert records[-1]["event"] == "finished"
    report = json.loads((tmp_path / "s" / "report" / "metrics.json").read_text())
    assert len(report["methods"]["fifo"]["runs"]) == 2

    again = sweep(tmp_path / "s", cluster, "--seeds", "0-1", "--set", *TRIAL)
    assert again.returncode == 0 and "2 of 2 trials done (2 skipped as finished)" in again.stderr

    # A reward scale that overflows the first world-model loss passes every up-front check;
    # the learner refuses the non-finite loss and so fails the trial.
    failing = sweep(tmp_path / "f", cluster, "--seeds", "0", "--set", *TRIAL,
                    "world_model.reward_scale=1e38")
    assert failing.returncode != 0
    assert "retrying it once" in failing.stderr and "failed trials:" in failing.stderr
    assert "non-finite world_model loss" in failing.stderr
    learner_log = (tmp_path / "f" / "fifo" / "seed0" / "logs" / "learner.log").read_text()
    assert 'learner.py", line' in learner_log and "FloatingPointError" in learner_log
    assert "\x1b[" not in learner_log
    assert learner_log.count("the learner stopped:") == 2
    # Grid values 0..1 cannot embed Minigrid's object ids: refused before any trial starts.
    # (in this process: it is refused before Ray is joined)
    with pytest.raises(SystemExit) as refused:
        main(["--preset", "minigrid3-cpu", "--variants", "fifo", "--ray-address", cluster,
              "--dir", str(tmp_path / "g"), "--no-progress", "--seeds", "0", "--set", *TRIAL,
              "model.grid_values=2"])
    stderr = capsys.readouterr().err
    assert refused.value.code == 2 and "Traceback" not in stderr
    assert "model.grid_values: 2, but the tasks' symbolic observations take 11" in stderr
    assert not (tmp_path / "g" / "fifo").exists()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_ctrl_c_or_sigterm_stops_every_trial_cleanly(cluster, tmp_path, sig):
    long_trial = [*TRIAL, "run.steps_per_task=[100000]"]
    # SIGINT restored for the sweep: a suite started in the background (`cmd &` in a script)
    # ignores it, and Python then installs no Ctrl-C handler.
    proc = subprocess.Popen([sys.executable, "-m", "cdreamer", "sweep", "--preset", "minigrid3-cpu",
                             "--variants", "fifo", "--ray-address", cluster, "--dir", str(tmp_path),
                             "--no-progress", "--seeds", "0", "--set", *long_trial],
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    metrics = tmp_path / "fifo" / "seed0" / "metrics.jsonl"
    deadline = time.monotonic() + 150
    # As early as a run can be stopped: its learner is still waiting for the first episode.
    while not (metrics.exists() and '"started"' in metrics.read_text()):
        assert proc.poll() is None and time.monotonic() < deadline, "the trial did not start"
        time.sleep(0.5)
    proc.send_signal(sig)
    stderr = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, stderr
    assert "interrupted; every trial stopped" in stderr and "Traceback" not in stderr
    records = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert records[-1]["kind"] == "status" and records[-1]["event"] == "stopped"  # before the exit


def test_seeds_and_variants_are_checked(capsys):
    assert parse_seeds("0-2,7") == [0, 1, 2, 7]
    for bad in ("", "a-b", "1,1"):
        with pytest.raises(ValueError, match="--seeds"):
            parse_seeds(bad)
    assert variant_overrides("p2e+reservoir+recent") == (
        ["p2e"], ["method=p2e+reservoir+recent", "replay.admission=reservoir", "replay.sampling=recent"])
    with pytest.raises(ValueError, match="'lifo' in 'lifo' is not an admission"):
        variant_overrides("lifo")
    with pytest.raises(SystemExit) as repeated:
        main(["--preset", "minigrid3-cpu", "--seeds", "0", "--variants", "fifo,fifo"])
    stderr = capsys.readouterr().err
    assert repeated.value.code == 2 and "--variants: 'fifo,fifo'" in stderr
    assert "Traceback" not in stderr


def test_the_paper_baselines_and_a_ten_times_budget_are_variants(tmp_path):
    resolved = {config.method: config for _, config in trials(argparse.Namespace(
        preset=["minigrid3-cpu"], overrides=[], variants=["clear", "impala-x10", "fifo-x2"],
        seeds=[0], dir=tmp_path, single_task_refs=False))}
    base = load(["minigrid3-cpu"])
    assert resolved["clear"].algo == "clear" and resolved["clear"].replay.admission == "reservoir"
    assert resolved["clear"].run.steps_per_task == base.run.steps_per_task
    x10 = resolved["impala-x10"]
    assert x10.algo == "impala" and x10.run.steps_per_task == [10 * s for s in base.run.steps_per_task]
    assert x10.eval.every == 10 * base.eval.every
    assert resolved["fifo-x2"].run.steps_per_task == [2 * s for s in base.run.steps_per_task]
    with pytest.raises(ValueError, match="'impala-x0' in 'impala-x0' is not an admission"):
        variant_overrides("impala-x0")


def sweep_trials(directory, presets=("minigrid3-cpu",), overrides=TRIAL):
    """The trials `cdreamer sweep --seeds 0 --variants fifo --single-task-refs` resolves."""
    return trials(argparse.Namespace(preset=list(presets), overrides=list(overrides),
                                     variants=["fifo"], seeds=[0], dir=directory,
                                     single_task_refs=True))


def files(directory) -> dict:
    return {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in directory.rglob("*") if p.is_file()}


def test_a_rerun_with_the_same_settings_is_not_refused(tmp_path):
    for run_dir, config in sweep_trials(tmp_path):  # its run dir as made by the sweep, unstarted
        Run.create(config, run_dir)
    refuse_changed(sweep_trials(tmp_path))
    assert config_mismatch(tmp_path, load(["minigrid3-cpu"]), load(["minigrid3-cpu"])) is None
    assert config_mismatch(tmp_path, load(["minigrid3-cpu"]), load(["minigrid3"])).endswith(
        " more); rerun with its original presets and --set values to skip or resume it, "
        "or give another --dir for the new ones")


@pytest.mark.parametrize("presets, overrides, change", [
    (["minigrid3-cpu"], [*TRIAL, "train_ratio=4"], "train_ratio: 2.0 -> 4.0"),
    (["minigrid3-cpu", "XS"], TRIAL, "model.deter: 128 -> 256"),
], ids=["set", "presets"])
def test_a_rerun_with_other_settings_is_refused_and_changes_nothing(
        tmp_path, capsys, presets, overrides, change):
    for run_dir, config in sweep_trials(tmp_path):
        Run.create(config, run_dir)
    before = files(tmp_path)
    with pytest.raises(SystemExit) as refused:
        main(["--preset", *presets, "--seeds", "0", "--variants", "fifo", "--single-task-refs",
              "--dir", str(tmp_path), "--no-progress", "--set", *overrides])
    assert refused.value.code == 2
    message = capsys.readouterr().err
    assert f"{tmp_path / 'fifo' / 'seed0'} already holds a run made with another config" in message
    assert change in message and "another --dir" in message and "Traceback" not in message
    assert files(tmp_path) == before
    ref = sweep_trials(tmp_path, presets, overrides)[1:]  # a single-task reference is checked too
    with pytest.raises(ValueError, match=f"single-task/.*/seed0 .*{re.escape(change)}"):
        refuse_changed(ref)


@ray.remote
class _Holder:
    def ready(self) -> bool:
        return True


@ray.remote(num_cpus=0)
def _place_like_a_run(cpus: list[float]) -> None:
    """Creates the actors in Run.start's order (workers, then the learner), each the size of
    its bundle, and waits until all are placed."""
    workers = [_Holder.options(num_cpus=c, scheduling_strategy=bundle_strategy(1 + i)).remote()
               for i, c in enumerate(cpus[1:])]
    learner = _Holder.options(num_cpus=cpus[0], scheduling_strategy=bundle_strategy(0)).remote()
    ray.get([a.ready.remote() for a in [*workers, learner]], timeout=120)


def test_the_learner_and_each_worker_take_their_own_bundle():
    """Left to choose, Ray may pack a 0.5-CPU worker into the learner's 1-CPU bundle, and the
    learner then fits no bundle and never starts (it happened in a real sweep): all three are
    placed only when each is in its own bundle."""
    config = load(["minigrid3-cpu"])
    bundles = trial_bundles(config)
    assert [b["CPU"] for b in bundles] == [1.0, 0.5, 0.5]
    start_ray(None, num_cpus=2)
    try:
        group = placement_group(bundles, strategy="STRICT_PACK")
        ray.get(group.ready(), timeout=60)
        ray.get(_place_like_a_run.options(scheduling_strategy=PlacementGroupSchedulingStrategy(
            group, placement_group_capture_child_tasks=True)).remote([b["CPU"] for b in bundles]))
    finally:
        ray.shutdown()


@pytest.mark.parametrize("text", ["a: [", "", "just a string"])
def test_a_corrupt_config_snapshot_is_one_error_naming_the_file(tmp_path, text):
    from cdreamer.run import run_config
    (tmp_path / "config.yaml").write_text(text)
    with pytest.raises(ValueError, match=str(tmp_path / "config.yaml")):
        run_config(tmp_path)
