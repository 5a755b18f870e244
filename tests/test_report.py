"""Continual-RL metrics against hand-computed values on synthetic logs, and the report."""

import gzip
import itertools
import json
import math

import numpy as np
import pytest

from cdreamer import aggregate
from cdreamer.aggregate import curve_band, permutation_test, summarize
from cdreamer.metrics import IncompleteRun, curves_from_records, run_metrics, value_at
from cdreamer.report import build, main

A, B = "TaskA", "TaskB"


def log(curves: dict[str, list[float]], steps=(100, 100), method="m", seed=0, every=50,
        replay=True) -> list[dict]:
    """Records of a run over tasks A then B (or one task), evaluated every `every` steps."""
    tasks = list(curves)
    records = [{"kind": "run", "method": method, "seed": seed, "tasks": tasks,
                "steps_per_task": list(steps[:len(tasks)])}]
    for task_index, (task, values) in enumerate(curves.items()):
        for i, value in enumerate(values):
            if value is not None:
                records.append({"kind": "eval", "env_step": i * every, "task": task,
                                "task_index": task_index, "episodes": 10, "success": value,
                                "return": value / 2})
    if replay:
        for i in range(len(next(iter(curves.values())))):
            records.append({"kind": "replay", "env_step": i * every,
                            "steps_by_task": {A: 50 * min(i, 2), B: 50 * max(i - 2, 0)}})
    return records


RUN = {A: [0.0, 0.5, 1.0, 0.6, 0.4], B: [0.0, 0.0, 0.2, 0.6, 0.8]}
REFS = {A: [[0.0, 0.2, 0.4]], B: [[0.0, 0.5, 1.0]]}


def refs(values=REFS):
    return {task: [curves_from_records(log({task: v}, steps=(100,))) for v in runs]
            for task, runs in values.items()}


def test_metrics_match_hand_computed_values():
    m = run_metrics(curves_from_records(log(RUN)), refs())
    assert m["average_performance"] == pytest.approx((0.4 + 0.8) / 2)
    assert m["forgetting"] == pytest.approx(((1.0 - 0.4) + 0.0) / 2)  # the last task's is 0
    auc_a, auc_b = 0.5, (0.2 + 0.6 + 0.8) / 3
    assert m["forward_transfer_per_task"][A]["auc"] == pytest.approx(auc_a)
    assert m["forward_transfer_per_task"][B]["auc_ref"] == pytest.approx(0.5)
    assert m["forward_transfer_paper"] == pytest.approx(
        ((auc_a - 0.2) / (1 - auc_a) + (auc_b - 0.5) / (1 - auc_b)) / 2)
    assert m["forward_transfer_continual_world"] == pytest.approx(
        ((auc_a - 0.2) / (1 - 0.2) + (auc_b - 0.5) / (1 - 0.5)) / 2)


def test_best_in_own_phase_excludes_the_phase_start_and_later_phases():
    m = run_metrics(curves_from_records(log({A: [0.0, 0.9, 0.5, 1.0, 1.0],
                                             B: [0.3, 0.0, 0.95, 0.6, 0.8]})))
    assert m["per_task"][A]["own_phase_best"] == 0.9  # not the 1.0s after its phase
    assert m["per_task"][B]["own_phase_best"] == 0.8  # 0.95 came at step 100, before B trained


def test_return_performance_and_reference_seeds_are_averaged():
    m = run_metrics(curves_from_records(log(RUN), "return"), refs())
    assert m["average_performance"] == pytest.approx((0.2 + 0.4) / 2)
    two_seeds = refs({A: [[0.0, 0.2, 0.4], [0.0, 0.4, 0.8]], B: REFS[B]})
    m = run_metrics(curves_from_records(log(RUN)), two_seeds)
    assert m["forward_transfer_per_task"][A]["auc_ref"] == pytest.approx((0.2 + 0.4) / 2)


def test_a_task_never_learned_has_zero_forgetting_and_auc():
    m = run_metrics(curves_from_records(log({A: [0.0] * 5, B: [0.0] * 5})), refs())
    assert m["average_performance"] == 0 and m["forgetting"] == 0
    assert m["forward_transfer_per_task"][A]["auc"] == 0


def test_auc_of_one_leaves_the_paper_term_undefined_but_not_continual_worlds():
    m = run_metrics(curves_from_records(log({A: [1.0, 1.0, 1.0, 1.0, 1.0], B: RUN[B]})), refs())
    assert m["forward_transfer_paper_undefined"] == [A]
    assert m["forward_transfer_paper"] == pytest.approx(m["forward_transfer_per_task"][B]["ft_paper"])
    assert m["forward_transfer_continual_world_undefined"] == []
    assert m["forward_transfer_per_task"][A]["ft_continual_world"] == pytest.approx((1 - 0.2) / 0.8)


def test_improving_after_its_phase_is_negative_forgetting():
    m = run_metrics(curves_from_records(log({A: [0.0, 0.1, 0.2, 0.5, 0.9], B: RUN[B]})))
    assert m["per_task"][A]["forgetting"] == pytest.approx(0.2 - 0.9)
    assert m["forgetting"] == pytest.approx((0.2 - 0.9) / 2)


def test_missing_evaluations_use_the_latest_before_and_a_missing_end_is_incomplete():
    run = curves_from_records(log({A: [0.0, 0.5, None, 0.6, 0.4], B: RUN[B]}))
    assert value_at(run.curves[A], 100) == 0.5  # no eval at 100: the one at 50
    assert math.isnan(value_at(curves_from_records(log({A: [None, 0.5, 1, 1, 1], B: RUN[B]})).curves[A], 0))
    assert run_metrics(run)["per_task"][A]["forgetting"] == pytest.approx(0.5 - 0.4)
    with pytest.raises(IncompleteRun, match="no evaluation at the final step 200"):
        run_metrics(curves_from_records(log({A: RUN[A][:4], B: RUN[B][:4]})))
    with pytest.raises(IncompleteRun, match="no single-task reference run .* for \\[.TaskB.\\]"):
        run_metrics(curves_from_records(log(RUN)), {A: refs()[A]})
    with pytest.raises(IncompleteRun, match="no run record"):
        curves_from_records([{"kind": "eval"}])


def test_runs_of_unequal_length_thin_the_curve_band_out():
    long = curves_from_records(log(RUN)).curves[A]
    short = curves_from_records(log({A: [0.0, 0.3, 0.6]}, steps=(100,))).curves[A]
    band = curve_band([long, short])
    assert list(band["steps"]) == [0, 50, 100, 150, 200] and list(band["n"]) == [2, 2, 2, 1, 1]
    assert band["median"][1] == pytest.approx(0.4) and band["median"][3] == pytest.approx(0.6)
    assert band["q25"][1] == pytest.approx(0.35) and band["q75"][1] == pytest.approx(0.45)


def test_summary_iqm_ci_and_mean_std():
    values = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 10.0]
    s = summarize(values, reps=1000, seed=0)
    assert s["iqm"] == pytest.approx(np.mean([0.2, 0.3, 0.4, 0.5]))  # the middle half
    assert s["mean"] == pytest.approx(np.mean(values)) and s["std"] == pytest.approx(np.std(values, ddof=1))
    assert s["ci"][0] <= s["iqm"] <= s["ci"][1] and s["ci"][1] - s["ci"][0] > 0.05
    aggregate._iqm_interval.cache_clear()  # bootstrapped again, not remembered
    assert summarize(values, reps=1000, seed=0) == s  # seeded ...
    assert summarize(values, reps=1000, seed=1)["ci"] != s["ci"]  # ... by this seed
    assert summarize([math.nan, 0.5])["n"] == 1 and summarize([math.nan])["n"] == 0


def test_the_ci_of_at_most_four_runs_is_their_range():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 4):
        x = rng.random(n)
        s = summarize(x)
        assert s["ci_is_range"] and s["ci"] == pytest.approx([x.min(), x.max()])
    assert not summarize(rng.random(5))["ci_is_range"]
    tied = summarize([1.0] * 5)  # five equal runs: a true interval of no width, not "a range"
    assert not tied["ci_is_range"] and tied["ci"] == [1.0, 1.0]


def test_permutation_test_against_hand_counted_splits():
    # [4, 5, 6] vs [1, 2, 3]: of the C(6, 3) = 20 splits only the observed one has a sum >= 15
    assert permutation_test([4, 5, 6], [1, 2, 3]) == {"p": 1 / 20, "exact": True, "splits": 20}
    assert permutation_test([1, 2, 3], [4, 5, 6])["p"] == 1.0
    # [1, 3] vs [2]: group sums of the 3 splits 4, 3, 5; the observed 4 or more twice
    assert permutation_test([1, 3], [2])["p"] == pytest.approx(2 / 3)
    assert permutation_test([0.5, 0.5], [0.5, 0.5])["p"] == 1.0  # ties count as extreme
    assert math.isnan(permutation_test([math.nan], [1.0])["p"])


def test_permutation_test_ignores_order_and_the_directions_sum_to_one_plus_ties():
    rng = np.random.default_rng(0)
    a, b = rng.random(5), rng.random(6) + 0.2
    p = permutation_test(a, b)["p"]
    for _ in range(5):
        assert permutation_test(rng.permutation(a), rng.permutation(b))["p"] == pytest.approx(p)
    pooled = np.concatenate([a, b])
    ties = np.mean([math.isclose(pooled[list(g)].sum(), a.sum())
                    for g in itertools.combinations(range(11), 5)])
    assert p + permutation_test(b, a)["p"] == pytest.approx(1 + ties)


def test_permutation_test_samples_seeded_splits_where_there_are_too_many():
    rng = np.random.default_rng(1)
    a, b = rng.random(12) + 0.3, rng.random(12)  # C(24, 12) = 2.7 million splits
    sampled = permutation_test(a, b)
    assert not sampled["exact"] and sampled["splits"] == 100_000
    assert sampled == permutation_test(a, b) and 1 / 100_001 <= sampled["p"] < 0.05
    assert permutation_test(a, b, seed=1)["p"] != sampled["p"]


def test_an_archived_gzip_log_reads_as_the_plain_one(tmp_path):
    plain = write_run(tmp_path / "plain", log(RUN))
    archived = tmp_path / "archived"
    archived.mkdir()
    text = (plain / "metrics.jsonl").read_text()
    (archived / "metrics.jsonl.gz").write_bytes(gzip.compress((text + '{"kind": "ev').encode()))
    assert without_run_dirs(build([archived])[0]) == without_run_dirs(build([plain])[0])  # torn line skipped
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "metrics.jsonl.gz").write_bytes(gzip.compress(text.encode())[:-20])
    report, _ = build([plain, cut])
    assert [s["run_dir"] for s in report["skipped"]] == [str(cut)]


def test_eval_records_with_the_actual_step_and_update_count_read_the_same():
    records = log(RUN)
    extended = [{**r, "actual_env_step": r["env_step"] + 7, "updates": 3} if r["kind"] == "eval"
                else r for r in records]
    assert run_metrics(curves_from_records(extended)) == run_metrics(curves_from_records(records))


def test_an_unfinished_or_short_reference_is_not_used(tmp_path):
    run = write_run(tmp_path / "run", log(RUN))
    good = [write_run(tmp_path / f"ref-{t}", log({t: v[0]}, steps=(100,), method="single-task"))
            for t, v in REFS.items()]
    killed = write_run(tmp_path / "killed", log({A: [0.0, 1.0, None]}, steps=(100,),
                                                method="single-task"))
    short = write_run(tmp_path / "short", log({A: [0.0, 1.0]}, steps=(50,), method="single-task"))
    expected, _ = build([run], good)
    report, _ = build([run], good + [killed, short])
    ft = "forward_transfer_continual_world"
    assert report["methods"]["m"]["runs"][0][ft] == expected["methods"]["m"]["runs"][0][ft]
    assert report["references"] == {A: 2, B: 1}  # the short one loads, but is not used for A
    assert [s["run_dir"] for s in report["skipped"]] == [str(killed)]


def test_a_run_of_a_method_on_other_tasks_is_skipped_by_name(tmp_path):
    first = write_run(tmp_path / "ab", log(RUN, method="fifo"))
    other = write_run(tmp_path / "cd", log({"TaskC": RUN[A], "TaskD": RUN[B]}, method="fifo"))
    report, _ = build([first, other])
    assert len(report["methods"]["fifo"]["runs"]) == 1
    assert report["skipped"][0]["run_dir"] == str(other) and "TaskC" in report["skipped"][0]["reason"]


def test_runs_of_one_method_label_with_other_settings_are_not_pooled(tmp_path):
    """A label names a config only as far as `method_label` looks: two runs whose config.yaml
    differ beyond the seed (and keys only one version has) are not seeds of one method."""
    runs = [write_run(tmp_path / f"s{seed}", log(RUN, method="dreamerv3/fifo", seed=seed))
            for seed in range(4)]
    base = {"seed": 0, "method": "", "behavior": {"returns": "next", "horizon": 15}}
    (runs[0] / "config.yaml").write_text(json.dumps(base))
    (runs[1] / "config.yaml").write_text(json.dumps({**base, "seed": 1, "impala": {"lr": 1.0}}))
    (runs[2] / "config.yaml").write_text(json.dumps({**base, "seed": 2,
                                                     "behavior": {"returns": "arrival", "horizon": 15}}))
    (runs[3] / "config.yaml").write_text("[not, a, mapping]")
    report, _ = build(runs)
    assert [r["run_dir"] for r in report["methods"]["dreamerv3/fifo"]["runs"]] == [str(runs[0]), str(runs[1])]
    reasons = {s["run_dir"]: s["reason"] for s in report["skipped"]}
    assert "behavior.returns: 'next' -> 'arrival'" in reasons[str(runs[2])]
    assert "not a mapping" in reasons[str(runs[3])]


def test_a_run_saved_before_a_setting_existed_is_compared_as_it_ran(tmp_path):
    """world_model.head_inputs came with issue 19: a run without it ran deter_stoch, so it
    pools with deter_stoch runs and not with deter ones."""
    runs = [write_run(tmp_path / f"s{seed}", log(RUN, method="dreamerv3/fifo", seed=seed))
            for seed in range(3)]
    before = {"seed": 0, "method": "", "world_model": {"kl": "free_bits"}}
    (runs[0] / "config.yaml").write_text(json.dumps(before))
    for seed, inputs in ((1, "deter_stoch"), (2, "deter")):
        (runs[seed] / "config.yaml").write_text(json.dumps(
            {**before, "seed": seed, "world_model": {"kl": "free_bits", "head_inputs": inputs}}))
    report, _ = build(runs)
    assert [r["run_dir"] for r in report["methods"]["dreamerv3/fifo"]["runs"]] == [str(runs[0]), str(runs[1])]
    assert "world_model.head_inputs: 'deter_stoch' -> 'deter'" in report["skipped"][0]["reason"]


def without_run_dirs(report):
    return {method: {**m, "runs": [{k: v for k, v in r.items() if k != "run_dir"} for r in m["runs"]]}
            for method, m in report["methods"].items()}


def write_run(path, records):
    path.mkdir(parents=True)
    with open(path / "metrics.jsonl", "w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
    return path


def test_report_renders_every_section_and_skips_bad_run_dirs(tmp_path, capsys):
    rng = np.random.default_rng(0)
    runs = []
    for method, level in (("fifo", 0.3), ("reservoir", 0.7)):
        for seed in range(3):
            curves = {t: list(np.clip(np.array(v) * level + rng.normal(0, 0.05, 5), 0, 1))
                      for t, v in RUN.items()}
            runs.append(write_run(tmp_path / f"{method}-{seed}", log(curves, method=method, seed=seed)))
    ref_dirs = [write_run(tmp_path / f"ref-{t}", log({t: v[0]}, steps=(100,), method="single-task"))
                for t, v in REFS.items()]
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metrics.jsonl").write_text('{"kind": "eval"}\n')
    incomplete = write_run(tmp_path / "incomplete", log({A: RUN[A][:3], B: RUN[B][:3]}))
    missing = tmp_path / "missing"
    out = tmp_path / "report"
    main([*map(str, runs + [broken, incomplete, missing]), "--refs", *map(str, ref_dirs),
          "--out", str(out), "--reps", "200"])

    report = json.loads((out / "metrics.json").read_text())
    assert set(report["methods"]) == {"fifo", "reservoir"}
    assert {s["run_dir"] for s in report["skipped"]} == {str(broken), str(incomplete), str(missing)}
    md = (out / "report.md").read_text()
    for section in ("## fifo (3 runs)", "## reservoir (3 runs)", "## All methods", "## Skipped",
                    "forward transfer (paper)", "forward transfer (CW)", str(incomplete)):
        assert section in md, section
    for method in ("fifo", "reservoir"):
        s = report["methods"][method]["summary"]["average_performance"]
        assert f"| {method} | average performance | 3 | {s['mean']:.2f} ± {s['std']:.2f} |" in md
        assert s["ci_is_range"] and f"{s['iqm']:.2f} [range {s['ci'][0]:.2f}, {s['ci'][1]:.2f}]" in md
        finals = [r["average_performance"] for r in report["methods"][method]["runs"]]
        assert s["mean"] == pytest.approx(np.mean(finals))
        best = report["methods"][method]["per_task"][A]["own_phase_best"]
        assert best["n"] == 3 and f"| {method} | {A} | 3 | {best['iqm']:.2f} [range {best['ci'][0]:.2f}," in md
        first = min(report["methods"][method]["runs"], key=lambda r: r["seed"])
        assert f"| {method} | 0 | {first['average_performance']:.2f} |" in md  # a row per seed
    assert "[range low, high]: with this few runs" in md
    [compared] = [c for c in report["comparisons"] if c["metric"] == "average_performance"]
    assert (compared["a"], compared["b"], compared["n_a"], compared["n_b"]) == ("fifo", "reservoir", 3, 3)
    assert compared["p_b_greater"] == pytest.approx(1 / 20) and compared["exact"]  # all reservoir's higher
    assert "| average performance | fifo vs reservoir |" in md and "| 20 (all) |" in md
    fifo = report["methods"]["fifo"]["summary"]["average_performance"]["mean"]
    assert fifo < report["methods"]["reservoir"]["summary"]["average_performance"]["mean"]
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["average.png", "curves_0.png", "curves_1.png", "metrics.png", "replay_0.png",
                    "replay_1.png", "seeds.png"]
    assert all(f"({name})" in md for name in pngs)
    assert all((out / name).stat().st_size > 5000 for name in pngs)
    assert "<table>" in (out / "report.html").read_text()
    assert "skipped" in capsys.readouterr().err


def test_report_without_refs_has_no_forward_transfer(tmp_path, capsys):
    run = write_run(tmp_path / "a", log(RUN))
    report, groups = build([run])
    assert set(report["methods"]["m"]["summary"]) == {"average_performance", "forgetting"}
    main([str(run), "--out", str(tmp_path / "report"), "--reps", "50"])
    md = (tmp_path / "report" / "report.md").read_text()
    assert "## m (1 run)" in md and "forward transfer" not in md
    assert "(1 method, 1 run)" in capsys.readouterr().err


def test_a_report_with_no_usable_run_fails_and_writes_nothing(tmp_path, capsys):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metrics.jsonl").write_text('{"kind": "eval"}\n')
    with pytest.raises(SystemExit) as exit_:
        main([str(broken), str(tmp_path / "missing"), "--out", str(tmp_path / "report")])
    assert exit_.value.code not in (0, None) and "none of the 2 run dirs" in str(exit_.value.code)
    assert not (tmp_path / "report").exists()
    assert "skipped" in capsys.readouterr().err


def test_against_compares_one_method_with_each_other_and_an_unknown_one_writes_nothing(tmp_path):
    runs = [write_run(tmp_path / f"{method}-{seed}", log(RUN, method=method, seed=seed))
            for method in ("a", "b", "c") for seed in range(2)]
    every, _ = build(runs, reps=50)
    assert {(c["a"], c["b"]) for c in every["comparisons"]} == {("a", "b"), ("a", "c"), ("b", "c")}
    against, _ = build(runs, reps=50, against="c")
    assert {(c["a"], c["b"]) for c in against["comparisons"]} == {("c", "a"), ("c", "b")}
    assert len(against["comparisons"]) == 2 * 2  # both compared metrics
    with pytest.raises(SystemExit) as exit_:
        main([*map(str, runs), "--against", "d", "--out", str(tmp_path / "report")])
    assert "--against: no usable run of method 'd' (methods: a, b, c)" in str(exit_.value.code)
    assert not (tmp_path / "report").exists()


def _png_width(path) -> int:
    return int.from_bytes(path.read_bytes()[16:20], "big")


def test_a_method_that_stores_no_episodes_has_no_buffer_plot_and_a_longer_budget_its_own_panel(tmp_path):
    empty = [{**r, "steps_by_task": {}} if r["kind"] == "replay" else r
             for r in log(RUN, method="impala")]  # IMPALA's runs: replay records, no episodes
    longer = log(RUN, steps=(1000, 1000), every=500, method="impala-x10")
    runs = [write_run(tmp_path / "dreamer", log(RUN, method="dreamer")),
            write_run(tmp_path / "impala", empty)]
    main([*map(str, runs), "--out", str(tmp_path / "one"), "--reps", "20"])
    assert sorted(p.name for p in (tmp_path / "one").glob("replay_*.png")) == ["replay_0.png"]
    runs.append(write_run(tmp_path / "impala-x10", longer))
    main([*map(str, runs), "--out", str(tmp_path / "two"), "--reps", "20"])
    for name in ("average.png", "seeds.png"):
        one, two = _png_width(tmp_path / "one" / name), _png_width(tmp_path / "two" / name)
        assert (two > 1.5 * one) if name == "average.png" else (abs(two - one) < 0.1 * one), name
    seeds_height = lambda d: int.from_bytes((d / "seeds.png").read_bytes()[20:24], "big")
    assert seeds_height(tmp_path / "two") > 1.5 * seeds_height(tmp_path / "one")  # a row per budget


def test_a_small_p_keeps_its_significant_digits():
    from cdreamer.report import _p
    assert [_p(p) for p in (1.0, 0.05, 0.01, 1 / 252, 1e-5)] == ["1.00", "0.05", "0.01", "0.004", "1e-05"]
