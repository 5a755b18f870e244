"""`python -m replay_server.bench`'s headline ratios: `interleave` measures the baseline right
before the figure in every round and reports the median of the per-round ratios (not a ratio of
medians or means), checked on measurements that return set values."""

import pytest

from replay_server import bench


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
