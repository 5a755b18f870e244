"""scripts/results_tables.py: the docs' results tables come from the committed raw logs."""

import gzip
import importlib.util
from pathlib import Path

import pytest

from cdreamer.records import RunLog, read_records
from cdreamer.report import build

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("results_tables", ROOT / "scripts" / "results_tables.py")
results_tables = importlib.util.module_from_spec(spec)
spec.loader.exec_module(results_tables)

TASKS = ["TaskA", "TaskB"]
CURVES = {"fifo": {"TaskA": [0.0, 0.6, 0.9, 0.2, 0.1], "TaskB": [0.0, 0.1, 0.3, 0.8, 0.9]},
          "reservoir": {"TaskA": [0.0, 0.5, 1.0, 0.9, 0.8], "TaskB": [0.0, 0.0, 0.2, 0.7, 0.9]}}


def live_run(run_dir: Path, method: str, seed: int, curves: dict[str, list[float]]) -> Path:
    """A run dir as `cdreamer train` leaves it (RunLog's records; no training): two tasks of
    100 steps, evaluated every 50."""
    run_dir.mkdir(parents=True)
    with RunLog(run_dir) as log:
        log.write({"kind": "run", "method": method, "seed": seed, "tasks": list(curves),
                   "steps_per_task": [100] * len(curves)})
        for task_index, (task, values) in enumerate(curves.items()):
            for i, value in enumerate(values):
                log.write({"kind": "eval", "env_step": 50 * i, "task": task, "task_index": task_index,
                           "episodes": 10, "success": min(1.0, value + 0.05 * seed),
                           "return": value, "policy_version": i, "updates": 10 * i,
                           "actual_env_step": 50 * i})
    return run_dir


@pytest.fixture
def experiment(tmp_path):
    """(doc, live run dirs): two methods x two seeds and a single-task reference per task,
    archived under docs/exp/runs, and a doc with an empty results block for them."""
    live = [live_run(tmp_path / "live" / f"{method}-{seed}", method, seed, curves)
            for method, curves in CURVES.items() for seed in range(2)]
    live += [live_run(tmp_path / "live" / f"ref-{task}", "single-task", 0, {task: [0.0, 0.4, 0.8]})
             for task in TASKS]
    docs = tmp_path / "docs"
    assert results_tables.main(["--archive", *map(str, live), "--into", str(docs / "exp" / "runs")]) == 0
    doc = docs / "README.md"
    doc.write_text("# Results\n\nSome words.\n\n<!-- results: exp --runs exp/runs --reps 200 -->\n"
                   "<!-- /results -->\n\nMore words.\n")
    return doc, live


def test_archive_names_runs_by_method_and_seed_and_gives_the_same_bytes_again(experiment, tmp_path):
    doc, live = experiment
    runs = doc.parent / "exp" / "runs"
    archived = sorted(str(p.relative_to(runs)) for p in runs.rglob("*.gz"))
    assert archived == ["fifo/seed0/metrics.jsonl.gz", "fifo/seed1/metrics.jsonl.gz",
                        "reservoir/seed0/metrics.jsonl.gz", "reservoir/seed1/metrics.jsonl.gz",
                        "single-task/TaskA/seed0/metrics.jsonl.gz",
                        "single-task/TaskB/seed0/metrics.jsonl.gz"]
    first = (runs / "fifo" / "seed0" / "metrics.jsonl.gz").read_bytes()
    assert gzip.decompress(first) == (live[0] / "metrics.jsonl").read_bytes()
    assert results_tables.main(["--archive", str(live[0]), "--into", str(runs)]) == 0
    assert (runs / "fifo" / "seed0" / "metrics.jsonl.gz").read_bytes() == first
    # an archived run archives to the same bytes too
    assert results_tables.main(["--archive", str(runs / "fifo" / "seed0"), "--into",
                                str(tmp_path / "again")]) == 0
    assert (tmp_path / "again" / "fifo" / "seed0" / "metrics.jsonl.gz").read_bytes() == first


def test_archive_refuses_two_runs_of_one_method_and_seed(experiment, tmp_path, capsys):
    _, live = experiment
    twin = live_run(tmp_path / "twin", "fifo", 0, CURVES["fifo"])
    assert results_tables.main(["--archive", str(live[0]), str(twin), "--into", str(tmp_path / "x")]) == 1
    assert "would both be" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_blocks_are_filled_from_the_logs_and_checked(experiment, capsys):
    doc, _ = experiment
    assert results_tables.main([str(doc)]) == 0
    text = doc.read_text()
    assert text.startswith("# Results\n\nSome words.\n\n<!-- results: exp --runs exp/runs --reps 200 -->\n")
    assert text.endswith("<!-- /results -->\n\nMore words.\n")
    runs = doc.parent / "exp" / "runs"
    report, _ = build(sorted(runs.glob("[!s]*/seed*")), sorted(runs.glob("single-task/*/seed*")),
                      reps=200)
    assert not report["skipped"] and report["references"] == {"TaskA": 1, "TaskB": 1}
    for method, m in report["methods"].items():
        s = m["summary"]["average_performance"]
        assert (f"| {method} | average performance | 2 | {s['mean']:.2f} ± {s['std']:.2f} | "
                f"{s['iqm']:.2f} [range {s['ci'][0]:.2f}, {s['ci'][1]:.2f}] |") in text
        assert f"| {method} | forward transfer (CW) | 2 |" in text
        best = m["per_task"]["TaskA"]["own_phase_best"]
        assert f"| {method} | TaskA | 2 | {best['iqm']:.2f} [range {best['ci'][0]:.2f}," in text
        for r in m["runs"]:
            assert (f"| {method} | {r['seed']} | {r['average_performance']:.2f} | "
                    f"{r['forgetting']:.2f} |") in text
    [compared] = [c for c in report["comparisons"] if c["metric"] == "forgetting"]
    assert (f"| forgetting | fifo vs reservoir | {compared['difference']:.2f} | "
            f"{compared['p_a_greater']:.2f} |") in text
    assert results_tables.main(["--check", str(doc)]) == 0
    assert capsys.readouterr().out == ""

    a_number = f"{report['methods']['fifo']['runs'][0]['average_performance']:.2f}"
    doc.write_text(text.replace(f"| fifo | 0 | {a_number} |", "| fifo | 0 | 0.99 |"))
    assert results_tables.main(["--check", str(doc)]) == 1
    out, err = capsys.readouterr()
    assert "-| fifo | 0 | 0.99 |" in out and f"+| fifo | 0 | {a_number} |" in out
    assert "differ from the raw logs" in err
    assert results_tables.main([str(doc)]) == 0 and doc.read_text() == text


def test_a_block_with_a_run_the_report_skips_or_a_bad_marker_fails(experiment, capsys):
    doc, _ = experiment
    torn = doc.parent / "exp" / "runs" / "fifo" / "seed0" / "metrics.jsonl.gz"
    records = b"".join(gzip.decompress(torn.read_bytes()).splitlines(keepends=True)[:-3])
    torn.write_bytes(gzip.compress(records))  # its last evaluations lost: incomplete
    assert read_records(torn)[0]["kind"] == "run"
    assert results_tables.main(["--check", str(doc)]) == 1
    assert "the report skips" in capsys.readouterr().err
    doc.write_text("<!-- results: exp --runz exp/runs -->\n<!-- /results -->\n")
    assert results_tables.main([str(doc)]) == 1
    assert "results block" in capsys.readouterr().err


def test_a_block_of_some_methods_shows_only_theirs_and_names_a_method_it_lacks(experiment, capsys):
    doc, _ = experiment
    doc.write_text("<!-- results: exp --runs exp/runs --methods reservoir --reps 50 -->\n"
                   "<!-- /results -->\n")
    assert results_tables.main([str(doc)]) == 0
    text = doc.read_text()
    assert "| reservoir | average performance | 2 |" in text and "| fifo |" not in text
    assert "permutation" not in text  # one method: nothing to compare
    doc.write_text("<!-- results: exp --runs exp/runs --methods fifo,reservoir --against reservoir "
                   "--reps 50 -->\n<!-- /results -->\n")
    assert results_tables.main([str(doc)]) == 0
    assert "| average performance | reservoir vs fifo |" in doc.read_text()
    for marker, message in (("--methods dqn", "no runs under"),
                            ("--methods fifo --against reservoir", "no usable run of method 'reservoir'")):
        doc.write_text(f"<!-- results: exp --runs exp/runs {marker} -->\n<!-- /results -->\n")
        assert results_tables.main([str(doc)]) == 1
        assert message in capsys.readouterr().err, marker


def test_an_experiments_report_is_rewritten_from_its_runs_and_a_stale_one_fails_the_check(
        experiment, tmp_path, capsys):
    doc, _ = experiment
    exp = doc.parent / "exp"
    report_text = lambda: (exp / "report.md").read_text()
    (exp / "report.md").write_text("")
    assert results_tables.experiments(doc.parent) == [exp]
    from cdreamer import report
    report.write(*results_tables.experiment_report(exp, root=tmp_path), exp)
    assert "| fifo | average performance | 2 |" in report_text()
    assert (exp / "seeds.png").stat().st_size > 0
    assert results_tables.check_report(exp, root=tmp_path)
    # a seed archived after the report was made: the report's n is stale
    results_tables.archive(exp / "runs" / "fifo" / "seed1", exp / "runs" / "fifo" / "seed2" / "metrics.jsonl.gz")
    capsys.readouterr()
    assert not results_tables.check_report(exp, root=tmp_path)
    out, err = capsys.readouterr()
    assert "-| fifo | average performance | 2 |" in out and "differs from its runs' report" in err


def test_the_repos_docs_are_what_their_raw_logs_give():
    """CI's check against hand edits: every block in README.md and docs/results/README.md, and
    every archived experiment (docs/results/EXP/runs) in a block."""
    named = {(doc.parent / m.runs).resolve() for doc in results_tables.DOCS
             for m in results_tables.markers(doc.read_text())}
    archived = {p.resolve() for p in (ROOT / "docs" / "results").glob("*/runs")}
    assert archived <= named, f"archived runs in no results block: {sorted(archived - named)}"
    assert results_tables.main(["--check"]) == 0
