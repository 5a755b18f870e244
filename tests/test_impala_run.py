"""IMPALA and CLEAR as methods of `cdreamer train | resume | report`: the same workers, replay
server (a queue table of unrolls beside the episodes), evaluator and records as Dreamer."""

from cdreamer.records import RECORD_KEYS
from cdreamer.report import build
from tests.test_train import SHORT, STEPS, TASKS, cdreamer, log, output, records, stop_and_resume  # noqa: F401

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
    assert updates == sorted(set(updates)) and updates[-1] > updates[0]
    assert all({"policy_cloning_loss", "value_cloning_loss", "importance_ratio"} <= set(r) for r in trains)
    # each update: 8 fresh unrolls of 20 transitions (the train ratio 2 counts the replayed 8 too)
    assert all(r["train_ratio"] <= 2 * (1 + 320 / r["env_step"]) for r in trains)
    final = records(run_dir, "replay")[-1]["steps_by_task"]
    assert set(final) == set(TASKS)  # the reservoir still holds the first task's episodes
    report, _ = build([run_dir])
    assert not report["skipped"] and list(report["methods"]) == ["clear"]
