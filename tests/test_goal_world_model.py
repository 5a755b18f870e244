"""scripts/goal_world_model.py on a real MiniHack room: training, its table and JSON, bad flags."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from actors.envs import sequence_spec

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "goal_world_model.py"
spec = importlib.util.spec_from_file_location("goal_world_model", SCRIPT)
goal_world_model = importlib.util.module_from_spec(spec)
spec.loader.exec_module(goal_world_model)
ROOM = "MiniHack-Room-Random-5x5-v0"


def test_world_model_trains_alone_and_reports_the_goal_cells(tmp_path, capsys):
    out = tmp_path / "goal.json"
    result = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--task", ROOM, "--updates", "20",
                             "--every", "10", "--episodes", "20", "--set", "world_model.lr=1e-3"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    rows = report["rows"]
    assert (report["task"], report["episodes"], report["overrides"]) == (ROOM, 20, ["world_model.lr=1e-3"])
    assert [r["updates"] for r in rows] == [10, 20]
    assert rows[1]["recon_loss"] < rows[0]["recon_loss"]  # the updates train the decoder
    for row in rows:  # every held-out room has a goal; 20 updates are far too few to draw it
        cells, accuracy = row["decoded"][str(ord(">"))]
        assert cells >= 40 and row["goal_decoded"] == accuracy < 0.5
    assert f"| 20 | {rows[1]['seconds'] / 60:.1f} | {rows[1]['recon_loss']:.2f} |" in result.stdout
    goal_world_model.main(["--table", str(out)])
    printed = capsys.readouterr().out
    loss, drawn = rows[1]["recon_loss"], rows[1]["goal_decoded"]
    rate = rows[1]["updates"] / rows[1]["seconds"]
    assert f"| {ROOM} | minihack4-cpu | world_model.lr=1e-3 | {rate:.1f} | " in printed
    assert f"{loss:.2f} / {drawn:.2f} |" in printed


def test_held_out_episodes_are_not_training_episodes():
    room = sequence_spec([ROOM], "symbolic")
    seed = goal_world_model.MAX_SEED
    last = seed * goal_world_model.MAX_EPISODES + goal_world_model.MAX_EPISODES - 1
    assert last < goal_world_model.HELD_OUT_SEED  # the largest training seed the flags allow
    train = goal_world_model.episodes(ROOM, room, 20, range(0, 3))
    held = goal_world_model.episodes(ROOM, room, 20, range(goal_world_model.HELD_OUT_SEED, goal_world_model.HELD_OUT_SEED + 3))
    assert not any(np.array_equal(a["obs"][0], b["obs"][0]) for a in train for b in held)  # other rooms


def test_bad_flags_name_the_flag(tmp_path, capsys):
    out = tmp_path / "goal.json"
    malformed = tmp_path / "malformed.json"
    malformed.write_text('{"task": "x", "rows": [}')
    for args, message in [(["--updates", "15", "--every", "10"], "--updates"),
                          (["--every", "0"], "--every"),
                          (["--episodes", "0"], "--episodes"),
                          (["--episodes", str(10**6)], "--episodes"),
                          (["--seed", "-1"], "--seed"),
                          (["--seed", str(10**15)], "--seed"),
                          (["--time-limit", "0"], "--time-limit"),
                          (["--set", "model.nope=1"], "model.nope"),
                          (["--set", "run.time_limit=5"], "--set run.time_limit: not used"),
                          (["--task", "Nope-v9"], "--task: "),
                          (["--task", "CartPole-v1"], "--task: "),
                          (["--out", str(tmp_path / "missing" / "goal.json")], "--out"),
                          (["--out", str(tmp_path)], "--out"),
                          (["--table", str(malformed)], f"--table: {malformed}")]:
        argv = args if args[0] in ("--out", "--table") else ["--out", str(out), *args]
        with pytest.raises(SystemExit) as exit:
            goal_world_model.main(argv)
        stderr = capsys.readouterr().err
        assert exit.value.code == 2 and message in stderr, stderr
        assert not out.exists()
