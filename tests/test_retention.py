"""`cdreamer retention` end to end on a small sequence: real Minigrid envs, a real replay server
process per admission rule; and its refusal of bad input."""

import json
import math

import pytest

from cdreamer.retention import main

# A random policy cannot finish any of these in 10 steps, so every episode is 10 env steps
# (11 stored rows) long and a task's share of stored steps equals its share of stored episodes.
TASKS = ["MiniGrid-DoorKey-5x5-v0", "MiniGrid-Unlock-v0", "MiniGrid-KeyCorridorS3R1-v0",
         "MiniGrid-SimpleCrossingS9N1-v0"]
STEPS, TIME_LIMIT = 2500, 10


def test_retention_end_to_end(tmp_path):
    out = tmp_path / "out"
    main(["--tasks", *TASKS, "--steps-per-task", str(STEPS), "--time-limit", str(TIME_LIMIT),
          "--record-every", "1000", "--seed", "0", "--out", str(out)])
    result = json.loads((out / "retention.json").read_text())
    assert set(result) == {"config", "command", "task_starts", "offered", "reservoir_expected",
                           "strategies"}
    assert result["config"]["tasks"] == TASKS and result["config"]["capacity_steps"] == STEPS
    assert list(result["strategies"]) == ["fifo", "random-evict", "reservoir", "coverage"]
    for run in result["strategies"].values():
        assert {"series", "final_shares", "final_episodes", "seconds"} <= set(run)
        steps = [r["env_step"] for r in run["series"]]
        assert steps == sorted(steps) and steps[-1] == len(TASKS) * STEPS
        assert math.isclose(sum(run["final_shares"].values()), 1.0)
    assert all(o["env_steps"] == o["episodes"] * TIME_LIMIT for o in result["offered"].values())

    # The last task alone is more rows than the capacity, so FIFO holds nothing older.
    fifo = result["strategies"]["fifo"]["series"][-1]["steps_by_task"]
    assert set(fifo) == {TASKS[-1]}

    # Reservoir keeps a uniform random sample of the offered episodes: n of N, a fraction q.
    # Each task offered the same number N/4 of equal-length episodes, so a task's count in the
    # sample is hypergeometric with p = 1/4, and its share has std sqrt(p (1 - p) (1 - q) / n).
    # With fixed seeds the outcome is one fixed draw; 4 std leave room for other library
    # versions' env streams without making the bound meaningless.
    reservoir = result["strategies"]["reservoir"]
    n = reservoir["final_episodes"]
    q = n / sum(o["episodes"] for o in result["offered"].values())
    tolerance = 4 * math.sqrt(0.25 * 0.75 * (1 - q) / n)  # n ~ 227: about 0.10
    for task, share in reservoir["final_shares"].items():
        assert abs(share - 0.25) <= tolerance, (task, share, tolerance)

    assert (out / "composition.png").read_bytes()[:4] == b"\x89PNG"
    report = (out / "retention.md").read_text()
    assert result["command"] in report and "| reservoir |" in report


@pytest.mark.parametrize("flags, field", [
    (["--strategies", "fifo,lru"], "--strategies"),
    (["--steps-per-task", "0"], "--steps-per-task"),
    (["--seed", "-1"], "--seed"),
    (["--tasks", "MiniGrid-Nope-v0", "MiniGrid-DoorKey-5x5-v0"], "--tasks"),
])
def test_bad_input_names_the_field_and_writes_nothing(tmp_path, capsys, flags, field):
    out = tmp_path / "out"
    with pytest.raises(SystemExit):
        main([*flags, "--out", str(out)])
    assert field in capsys.readouterr().err
    assert not out.exists()
