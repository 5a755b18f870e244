"""`python -m learner.bench`'s sheeprl run (`--sheeprl-python`, scripts/bench_sheeprl.py), without
sheeprl: a bad interpreter is refused before any worker starts, and the round-robin, ratio and
report are checked on fake workers that speak the workers' protocol with set times."""

import json
import subprocess
import sys

import pytest

from learner import bench

XS = ["--preset", "XS", "--algo", "dreamerv3", "--obs", "pixels", "--runs", "full"]
# A worker that answers the protocol: its sizes, then the time given for each update index.
FAKE_WORKER = """import json, sys
times = json.loads(sys.argv[1])
print(json.dumps({"params": {"world_model": 3, "total": 3}, "rss_base_mb": 1.0}), flush=True)
for line in sys.stdin:
    print(json.dumps({"s": times[int(line)], "rss_peak_mb": 2.0}), flush=True)
"""
# One warm-up, then 3 timed rounds: per-round full/sheeprl ratios 0.5, 1, 0.25 (median 0.5),
# where the ratio of the medians would be 1.
TIMES = {"full": [9.0, 1.0, 2.0, 3.0], "sheeprl": [9.0, 2.0, 2.0, 12.0]}


@pytest.fixture
def no_process(monkeypatch):
    """Fails the test if anything starts a process."""
    def refuse(*args, **kwargs):
        raise AssertionError(f"a process was started: {args}")
    monkeypatch.setattr(subprocess, "Popen", refuse)
    monkeypatch.setattr(bench, "bench", refuse)


@pytest.fixture
def fake_workers(monkeypatch, tmp_path):
    """Workers replaced by FAKE_WORKER with TIMES; yields the commands the bench started, and
    a stand-in sheeprl interpreter (an executable file) that reports sheeprl 0.8.4."""
    started, real_popen = [], subprocess.Popen
    python = tmp_path / "sheeprl-venv" / "python"
    python.parent.mkdir()
    python.write_text("#!/bin/sh\nexit 1\n")
    python.chmod(0o755)

    def popen(cmd, **kwargs):
        started.append(cmd)
        run = "sheeprl" if cmd[0] == str(python) else cmd[-1]
        return real_popen([sys.executable, "-c", FAKE_WORKER, json.dumps(TIMES[run])], **kwargs)

    monkeypatch.setattr(subprocess, "Popen", popen)
    monkeypatch.setattr(bench, "sheeprl_version", lambda path: "0.8.4")
    yield started, python


@pytest.mark.parametrize("make_path", [lambda tmp: "/nonexistent",
                                       lambda tmp: str(tmp / "not-executable")])
def test_a_bad_sheeprl_python_fails_before_any_worker(make_path, tmp_path, no_process, capsys):
    (tmp_path / "not-executable").write_text("")  # mode 644: not executable, even for root
    path = make_path(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        bench.main([*XS, "--sheeprl-python", path, "--out", str(tmp_path / "out.json")])
    assert exit_.value.code == 2
    assert f"--sheeprl-python {path}: no such executable file" in capsys.readouterr().err
    assert not (tmp_path / "out.json").exists()


def test_an_interpreter_without_sheeprl_fails_before_any_worker(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(bench, "bench", lambda args: pytest.fail("a worker was started"))
    with pytest.raises(SystemExit) as exit_:  # this venv's interpreter has no sheeprl
        bench.main([*XS, "--sheeprl-python", sys.executable])
    assert exit_.value.code == 2
    assert "that interpreter has no sheeprl" in capsys.readouterr().err


def test_sheeprl_takes_turns_in_the_same_run(fake_workers, tmp_path, capsys):
    started, python = fake_workers
    out = tmp_path / "out.json"
    bench.main([*XS, "--warmup", "1", "--updates", "3", "--sheeprl-python", str(python),
                "--out", str(out)])
    full, sheeprl = started
    assert full[:3] == [sys.executable, "-m", "learner.bench"] and full[-2:] == ["--worker", "full"]
    assert sheeprl == [str(python), "-P", str(bench.SHEEPRL_WORKER), "--threads", "2",
                       "--actions", "7", "--batch", "16", "--length", "64"]
    result = json.loads(out.read_text())
    assert result["runs"]["sheeprl"]["times_s"] == TIMES["sheeprl"][1:]
    assert result["full_over_sheeprl"] == 0.5  # the median of the per-round ratios
    assert result["sheeprl"]["version"] == "0.8.4" and result["sheeprl"]["measured"] is True
    assert result["sheeprl"]["python"] == str(python)
    assert "full / sheeprl 0.8.4 (measured in this run, alternated)  0.50" in capsys.readouterr().out


def test_without_sheeprl_the_bench_says_so(fake_workers, monkeypatch, tmp_path, capsys):
    started, _ = fake_workers
    monkeypatch.setattr(bench, "SHEEPRL_PYTHON", tmp_path / "no-venv" / "bin" / "python")
    out = tmp_path / "out.json"
    bench.main([*XS, "--warmup", "1", "--updates", "3", "--out", str(out)])
    assert [cmd[-1] for cmd in started] == ["full"]
    result = json.loads(out.read_text())
    assert "full_over_sheeprl" not in result and "sheeprl" not in result["runs"]
    assert result["sheeprl"]["measured"] is False
    assert "full / sheeprl: not measured, no ratio" in capsys.readouterr().out
