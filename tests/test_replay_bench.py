"""`python -m replay_server.bench`'s headline ratios: `interleave` measures the baseline right
before the figure in every round and reports the median of the per-round ratios (not a ratio of
medians or means), checked on measurements that return set values."""

import os
import subprocess
import sys
import time

import pytest

from replay_server import bench, bench_cpu


def test_interleave_pairs_each_figure_with_the_baseline_just_before_it():
    calls = []
    baselines, figures = iter([100.0, 200.0, 400.0]), iter([80.0, 100.0, 360.0])

    def baseline():
        calls.append("baseline")
        return next(baselines)

    def figure():
        calls.append("figure")
        return next(figures)

    result = bench.interleave(baseline, figure, rounds=3)
    assert calls == ["baseline", "figure"] * 3
    assert result["rounds"] == [{"baseline_MBps": 100.0, "MBps": 80.0, "ratio": 0.8},
                                {"baseline_MBps": 200.0, "MBps": 100.0, "ratio": 0.5},
                                {"baseline_MBps": 400.0, "MBps": 360.0, "ratio": 0.9}]
    # per-round ratios 0.8, 0.5, 0.9: median 0.8; the ratio of medians would be 0.5
    assert result["ratio"] == pytest.approx(0.8)


def test_interleave_defaults_to_the_bench_rounds():
    assert len(bench.interleave(lambda: 2.0, lambda: 1.0)["rounds"]) == bench.ROUNDS == 3


def test_cpu_windows_count_the_cpu_this_process_spends():
    window = bench_cpu.Window(os.getpid())
    window.start()
    spent = time.process_time()
    while time.process_time() < spent + 0.3:
        pass
    spent = time.process_time() - spent
    result = window.stop()
    ticks = 2 / os.sysconf("SC_CLK_TCK")  # /proc counts whole clock ticks
    assert result["server_cores"] * result["window_s"] == pytest.approx(spent, abs=ticks + 0.02)
    assert result["busy_cores"] >= result["server_cores"] - ticks / result["window_s"]
    cpu = bench_cpu.with_cpu(500.0, {**result, "busy_cores": 1.5, "server_cores": 0.5})
    assert cpu["cpu_ms_per_MB"] == pytest.approx(3.0) and cpu["server_cpu_ms_per_MB"] == 1.0


def test_the_process_tree_counts_a_childs_cpu():
    child = subprocess.Popen([sys.executable, "-c", "import time\nend = time.process_time() + 0.5\n"
                              "while time.process_time() < end: pass\ntime.sleep(30)"])
    try:
        deadline = time.monotonic() + 20
        while bench_cpu.process_seconds(child.pid) < 0.45 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert bench_cpu.tree_seconds(os.getpid()) >= bench_cpu.process_seconds(child.pid) >= 0.45
    finally:
        child.kill()
        child.wait()


def test_bench_cpu_refuses_too_short_a_window(capsys):
    with pytest.raises(SystemExit):
        bench_cpu.main(["--seconds", "1"])
    assert "--seconds must be >= 2" in capsys.readouterr().err
