"""scripts/random_success.py on real environments: its table and JSON, and bad flags."""

import json
import subprocess
import sys


def run(*args):
    return subprocess.run([sys.executable, "scripts/random_success.py", *args],
                          capture_output=True, text=True, timeout=120)


def test_random_success_of_a_task_a_random_policy_always_solves_and_one_it_cannot(tmp_path):
    out = tmp_path / "random.json"
    # Empty-5x5 in 1 step: never reached; in 1000 steps a random walk finds the goal (within
    # Minigrid's own 100-step limit it mostly does: success is between).
    result = run("--tasks", "MiniGrid-Empty-5x5-v0", "--time-limits", "1,1000",
                 "--episodes", "20", "--out", str(out))
    assert result.returncode == 0, result.stderr
    rows = json.loads(out.read_text())["rows"]
    assert [(r["time_limit"], r["episodes"]) for r in rows] == [(1, 20), (1000, 20)]
    assert rows[0]["success"] == 0 and rows[0]["length"] == 1
    assert rows[1]["success"] > 0.3 and rows[1]["return"] > 0
    assert "| MiniGrid-Empty-5x5-v0 | 1000 |" in result.stdout


def test_bad_flags_name_the_flag():
    for args, message in [(["--tasks", "MiniGrid-Empty-5x5-v0", "--time-limits", "a"], "--time-limits"),
                          (["--tasks", "MiniGrid-Empty-5x5-v0", "--episodes", "0"], "--episodes"),
                          (["--tasks", "Nope-v9"], "--tasks")]:
        result = run(*args)
        assert result.returncode == 2 and message in result.stderr, result.stderr
        assert "Traceback" not in result.stderr
