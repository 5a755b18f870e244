"""scripts/goal_world_model.py on a real MiniHack room: its table and JSON, and bad flags."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "goal_world_model.py"
spec = importlib.util.spec_from_file_location("goal_world_model", SCRIPT)
goal_world_model = importlib.util.module_from_spec(spec)
spec.loader.exec_module(goal_world_model)
ROOM = "MiniHack-Room-Random-5x5-v0"


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args],
                          capture_output=True, text=True, timeout=300)


def test_world_model_trains_alone_and_reports_the_goal_cells(tmp_path, capsys):
    out = tmp_path / "goal.json"
    result = run("--out", str(out), "--task", ROOM, "--updates", "20", "--every", "10", "--episodes", "20")
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    rows = report["rows"]
    assert (report["task"], report["episodes"]) == (ROOM, 20) and [r["updates"] for r in rows] == [10, 20]
    assert rows[1]["recon_loss"] < rows[0]["recon_loss"]  # the updates train the decoder
    for row in rows:  # every held-out room has a goal; an untrained model does not draw it
        cells, accuracy = row["decoded"][str(ord(">"))]
        assert cells >= 40 and row["goal_decoded"] == accuracy and 0 <= accuracy <= 1
    assert "| 20 |" in result.stdout and "'>'" in result.stdout
    goal_world_model.main(["--table", str(out)])
    printed = capsys.readouterr().out
    loss, drawn = rows[1]["recon_loss"], rows[1]["goal_decoded"]
    assert f"| {ROOM} | minihack4-cpu | - | " in printed and f"{loss:.2f} / {drawn:.2f} |" in printed


def test_bad_flags_name_the_flag(tmp_path, capsys):
    out = tmp_path / "goal.json"
    for args, message in [(["--updates", "15", "--every", "10"], "--updates"),
                          (["--every", "0"], "--every"),
                          (["--episodes", "0"], "--episodes"),
                          (["--set", "model.nope=1", "--updates", "10", "--every", "10"], "model.nope"),
                          (["--task", "Nope-v9"], "Nope-v9"),
                          (["--table", str(tmp_path)], "--table")]:
        with pytest.raises(SystemExit) as exit:
            goal_world_model.main(["--out", str(out), *args])
        stderr = capsys.readouterr().err
        assert exit.value.code == 2 and message in stderr, stderr
        assert not out.exists()
