"""metrics.jsonl: a run resumed after a torn last line keeps every later record, and an
evaluation point a crash cut short is redone."""

import json

from cdreamer.metrics import curves_from_records
from cdreamer.records import RunLog, read_records
from cdreamer.run import complete_points


def test_a_record_after_a_torn_last_line_starts_a_new_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text(json.dumps({"kind": "note", "n": 1}) + "\n" + '{"kind": "note", "n"')
    with RunLog(tmp_path) as log:  # a killed run resumed: the torn record is the only loss
        log.write({"kind": "note", "n": 2})
        log.write({"kind": "note", "n": 3})
    assert [r["n"] for r in read_records(path)] == [1, 2, 3]
    with RunLog(tmp_path) as log:  # an intact file gets no blank line
        log.write({"kind": "note", "n": 4})
    assert path.read_text().count("\n\n") == 0
    assert [r["n"] for r in read_records(path)] == [1, 2, 3, 4]


def eval_record(point: int, task: str) -> dict:
    return {"kind": "eval", "env_step": point, "task": task, "task_index": 0, "episodes": 1,
            "success": 1.0, "return": 1.0, "policy_version": 1, "updates": 1,
            "actual_env_step": point}


def test_a_point_torn_by_a_crash_is_not_counted_as_done_and_its_redo_wins(tmp_path):
    with RunLog(tmp_path) as log:
        log.write_all([eval_record(0, "a"), eval_record(0, "b")])
        log.write_all([eval_record(10, "a"), eval_record(10, "b")])
    path = tmp_path / "metrics.jsonl"
    whole = path.read_text()
    path.write_text(whole[:whole.rindex('{"kind"') + 20])  # killed inside point 10's write
    records = read_records(path)
    assert [(r["env_step"], r["task"]) for r in records] == [(0, "a"), (0, "b"), (10, "a")]
    assert complete_points(records, tasks=2) == [0]  # a resume evaluates point 10 again
    with RunLog(tmp_path) as log:
        log.write_all([eval_record(10, "a") | {"success": 0.0}, eval_record(10, "b")])
    records = read_records(path)
    assert complete_points(records, tasks=2) == [0, 10]
    curves = curves_from_records([{"kind": "run", "method": "m", "seed": 0, "tasks": ["a", "b"],
                          "steps_per_task": [5, 5]}, *records])
    assert list(curves.curves["a"][1]) == [1.0, 0.0]  # the redone record is the one read
