"""metrics.jsonl: a run resumed after a torn last line keeps every later record."""

import json

from cdreamer.records import RunLog, read_records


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
