"""examples/dqn_cartpole.py trains for a few thousand steps with either replay, for real."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TINY = ["--total-steps", "3000", "--learning-starts", "500", "--buffer-size", "5000",
        "--epsilon-decay-steps", "2000", "--no-progress"]


@pytest.mark.parametrize("replay", ["server", "ring"])
def test_dqn_cartpole_trains(replay, tmp_path):
    run_dir = tmp_path / replay
    result = subprocess.run(
        [sys.executable, "-m", "examples.dqn_cartpole", "--replay", replay, "--seed", "3",
         "--run-dir", str(run_dir), *TINY],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr

    config = json.loads((run_dir / "config.json").read_text())
    assert (config["replay"], config["seed"], config["total_steps"]) == (replay, 3, 3000)
    episodes = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert len(episodes) >= 10
    assert {"step", "return", "length", "time", "avg100", "replay_share"} <= set(episodes[0])
    assert [e["step"] for e in episodes] == sorted(e["step"] for e in episodes)
    assert all(e["return"] == e["length"] > 0 for e in episodes)  # CartPole: +1 per step

    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["steps"] == 3000 and summary["episodes"] == len(episodes)
    assert 0 < summary["replay_share"] < 1 and summary["replay_sample_s"] > 0
    assert f"{100 * summary['replay_share']:.1f} % of wall time" in result.stdout
    if replay == "server":
        assert summary["server_exit_code"] == 0  # SIGTERM: drained, snapshot, exit 0
        assert summary["server_episodes_received"] == len(episodes)  # every episode arrived
        assert summary["server_batches_sampled"] >= (3000 - 500) // 4  # train_every 4
        with pytest.raises(ProcessLookupError):
            os.kill(summary["server_pid"], 0)  # the server is gone
