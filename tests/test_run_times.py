"""scripts/run_times.py: a run's wall time, updates and final success from its records."""

import gzip
import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "run_times.py"
spec = importlib.util.spec_from_file_location("run_times", SCRIPT)
run_times = importlib.util.module_from_spec(spec)
spec.loader.exec_module(run_times)


def script(*args):
    """The script as a command, in its own process."""
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)],
                          capture_output=True, text=True, timeout=60)


@pytest.fixture
def run(capsys):
    """run(*args): the script's main in this process (each command would spend a second or
    two importing), as a result like script()'s."""
    def call(*args):
        returncode = run_times.main(list(map(str, args)))
        out, err = capsys.readouterr()
        return SimpleNamespace(returncode=returncode, stdout=out, stderr=err)
    return call


def write_log(path, records):
    path.mkdir(parents=True)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def test_a_finished_run_gives_its_row_and_an_unfinished_one_an_error(tmp_path, run):
    records = [
        {"kind": "run", "method": "fifo", "seed": 3},
        {"kind": "status", "event": "started", "env_step": 0, "time": 1000.0},
        {"kind": "train", "updates": 100, "env_step": 100, "time": 1100.0},
        {"kind": "train", "updates": 600, "env_step": 500, "time": 1300.0},
        {"kind": "status", "event": "resumed", "env_step": 500, "time": 1400.0},
        {"kind": "eval", "env_step": 1000, "task": "a", "success": 1.0},
        {"kind": "eval", "env_step": 1000, "task": "b", "success": 0.5},
        {"kind": "train", "updates": 1200, "env_step": 1000, "time": 1600.0},
        {"kind": "status", "event": "finished", "env_step": 1000, "time": 1600.0},
    ]
    write_log(tmp_path / "done", records)
    result = script(tmp_path / "done")
    assert result.returncode == 0, result.stderr
    # started to finished: 600 s = 10.0 min; 1100 updates in the 500 s between train records;
    # the mean of the last evaluation's successes
    row = (f"| {tmp_path / 'done'} | fifo | 3 | 1 | start to finish | 10.0 | 1000 | 1200 | 2.2 "
           f"| 0.750 |")
    assert row in result.stdout
    assert run(tmp_path / "done").stdout == result.stdout
    # a log from before status records had their time: the train records' span
    untimed = [{k: v for k, v in r.items() if r["kind"] == "train" or k != "time"} for r in records]
    write_log(tmp_path / "old", untimed)
    assert "| train records (updates 100-1200) | 8.3 |" in run(tmp_path / "old").stdout

    curve = run("--curve", tmp_path / "done").stdout.splitlines()
    assert curve[0].endswith("| mean success at each evaluation |") and curve[1].count("---") == 11
    assert curve[2].endswith("| 0.750 | 0.75 |")
    entropies = {100: 2.0, 600: 1.7, 1200: 1.2}
    write_log(tmp_path / "entropy", [{**r, "task_actor_entropy": entropies[r["updates"]]}
                                     if r["kind"] == "train" else r for r in records])
    for below, cell in ((1.8, "600"), (1.0, "never")):
        lines = run("--entropy-below", below, tmp_path / "entropy", tmp_path / "done").stdout.splitlines()
        assert lines[0].endswith(f"| first update with actor entropy < {below:g} |")
        assert lines[2].endswith(f"| 0.750 | {cell} |") and lines[3].endswith("| 0.750 | - |")

    write_log(tmp_path / "no-evals", [r for r in records if r["kind"] != "eval"])
    result = run(tmp_path / "no-evals")
    assert result.returncode == 1 and "no evaluation" in result.stderr
    write_log(tmp_path / "running", records[:-1])
    result = run(tmp_path / "done", tmp_path / "running")
    assert result.returncode == 1 and "has not finished" in result.stderr and not result.stdout
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "metrics.jsonl.gz").write_bytes(gzip.compress(b"{}\n" * 100)[:40])
    result = run(tmp_path / "cut")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    write_log(tmp_path / "null", [{**r, "success": None} if r["kind"] == "eval" else r
                                  for r in records])
    result = run(tmp_path / "null")
    assert result.returncode == 1 and "malformed record" in result.stderr
    result = run(tmp_path / "nowhere")
    assert result.returncode == 1 and "no metrics.jsonl" in result.stderr
