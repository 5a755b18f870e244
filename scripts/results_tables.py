"""Regenerates the results tables in the docs from the committed raw logs, so that no number in
them is typed by hand.

A doc marks each block of tables:

    <!-- results: NAME --runs DIR [--methods M,M...] [--against M] [--performance return]
                  [--reps N] [--seed S] -->
    (written by this script)
    <!-- /results -->

DIR, relative to the doc, holds runs as `--archive` writes them: METHOD/seedK/metrics.jsonl.gz,
and single-task/TASK/seedK/metrics.jsonl.gz for forward transfer's references. A block gets
`cdreamer report`'s tables of those runs (`--methods`: of those methods only; `--against`:
permutation tests of that method against each other one); a run the report would skip is an
error.

    python scripts/results_tables.py [DOC...]          rewrite the blocks (default: README.md
                                                       and docs/results/README.md)
    python scripts/results_tables.py --check [DOC...]  exit 1, printing a diff, where a block
                                                       differs from what its logs give
    python scripts/results_tables.py --archive RUN_DIR... --into docs/results/EXP/runs

Each archived experiment (docs/results/EXP with runs/ and a report.md) also gets its
`cdreamer report` rewritten from runs/ (report.md, report.html, metrics.json and the plots),
and `--check` compares its report.md and metrics.json with what the logs give.
"""

import argparse
import contextlib
import difflib
import gzip
import shutil
import re
import sys
from pathlib import Path

from cdreamer import report
from cdreamer.metrics import PERFORMANCE
from cdreamer.records import log_path, read_records

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "docs" / "results" / "README.md"]
RESULTS = ROOT / "docs" / "results"
CHECKED = ("report.md", "metrics.json")  # a report's text; its plots are drawn, not compared
BLOCK = re.compile(r"(?P<start><!-- results: (?P<args>[^\n]*?) -->\n)(?P<body>.*?)"
                   r"(?P<end><!-- /results -->)", re.DOTALL)
LOG = "metrics.jsonl.gz"
SINGLE_TASK = "single-task"  # `cdreamer sweep --single-task-refs`'s method


class BlockError(ValueError):
    """A block's marker or runs cannot give its tables; the message says which and why."""


class MarkerParser(argparse.ArgumentParser):
    def error(self, message: str):
        raise BlockError(message)


def block_parser() -> argparse.ArgumentParser:
    p = MarkerParser(prog="<!-- results:", add_help=False)
    p.add_argument("name")
    p.add_argument("--runs", required=True, type=Path)
    p.add_argument("--performance", default="success", choices=PERFORMANCE)
    p.add_argument("--reps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", type=lambda v: v.split(","))
    p.add_argument("--against")
    return p


def markers(text: str) -> list[argparse.Namespace]:
    """Every results block's marker, parsed."""
    out = []
    for match in BLOCK.finditer(text):
        try:
            out.append(block_parser().parse_args(match["args"].split()))
        except BlockError as e:
            raise BlockError(f"results block {match['args']!r}: {e}") from None
    return out


def run_dirs(root: Path) -> tuple[list[Path], list[Path]]:
    """(runs, single-task references) under an archive dir, in path order."""
    dirs = sorted({p.parent for p in root.rglob("metrics.jsonl*")
                   if p.name in ("metrics.jsonl", LOG)})
    refs = [d for d in dirs if SINGLE_TASK in d.relative_to(root).parts]
    return [d for d in dirs if d not in refs], refs


def block_tables(marker: argparse.Namespace, doc_dir: Path) -> str:
    root = doc_dir / marker.runs
    runs, refs = run_dirs(root)
    if marker.methods is not None:
        runs = [d for d in runs if d.relative_to(root).parts[0] in marker.methods]
    if not runs:
        raise BlockError(f"results block {marker.name}: no runs under {root}"
                         + (f" of methods {','.join(marker.methods)}" if marker.methods else ""))
    try:
        built, _ = report.build(runs, refs, marker.performance, marker.reps, marker.seed,
                                marker.against)
    except report.UnknownMethod as e:
        raise BlockError(f"results block {marker.name}: --{e}") from None
    if built["skipped"]:
        reasons = "; ".join(f"{s['run_dir']}: {s['reason']}" for s in built["skipped"])
        raise BlockError(f"results block {marker.name}: the report skips {reasons}")
    return report.to_markdown(report.tables(built))


def experiments(results: Path = RESULTS) -> list[Path]:
    """The archived experiments: dirs with runs/ and the report made from them."""
    return sorted(p.parent for p in results.glob("*/report.md") if (p.parent / "runs").is_dir())


def experiment_report(exp: Path, root: Path = ROOT) -> tuple[dict, dict]:
    """`cdreamer report` of exp/runs as run from `root` (run dirs named relative to it)."""
    runs, refs = run_dirs(exp / "runs")
    with contextlib.chdir(root):
        built, groups = report.build([p.relative_to(root) for p in runs],
                                     [p.relative_to(root) for p in refs])
    if built["skipped"]:
        reasons = "; ".join(f"{s['run_dir']}: {s['reason']}" for s in built["skipped"])
        raise BlockError(f"report of {exp}: it skips {reasons}")
    return built, groups


def check_report(exp: Path, root: Path = ROOT) -> bool:
    built, groups = experiment_report(exp, root)
    texts = report.texts(built, report.image_plan(built, groups, exp))
    same = True
    for name in CHECKED:
        committed = (exp / name).read_text()
        diff = list(difflib.unified_diff(committed.splitlines(keepends=True),
                                         texts[name].splitlines(keepends=True),
                                         f"{exp / name} (as committed)", f"{exp / name} (from the raw logs)"))
        sys.stdout.writelines(diff[:200])
        if diff:
            print(f"{exp / name}: differs from its runs' report; run python "
                  "scripts/results_tables.py", file=sys.stderr)
            same = False
    return same


def fill(text: str, doc_dir: Path) -> str:
    """The doc with every results block's body replaced by its runs' tables."""
    def body(match: re.Match) -> str:
        [marker] = markers(match[0])
        return f"{match['start']}\n{block_tables(marker, doc_dir)}\n{match['end']}"
    return BLOCK.sub(body, text)


def archive_path(run_dir: Path, into: Path) -> Path:
    """INTO/METHOD/seedK/metrics.jsonl.gz (a single-task reference's INTO/single-task/TASK/seedK/),
    named from the run's run record."""
    records = read_records(log_path(run_dir))
    if not records or records[0].get("kind") != "run":
        raise ValueError(f"{log_path(run_dir)}: its first record is not the run record")
    run = records[0]
    task = run["tasks"] if run["method"] == SINGLE_TASK else []
    return into.joinpath(run["method"], *task, f"seed{run['seed']}", LOG)


def archive(run_dir: Path, path: Path) -> None:
    """The run's log, gzipped, at `path`, and its config.yaml beside it. The gzip header has
    no time stamp, so the same log always gives the same bytes."""
    source = log_path(run_dir)
    data = source.read_bytes()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(gzip.compress(gzip.decompress(data) if source.suffix == ".gz" else data,
                                   compresslevel=9, mtime=0))
    if (config := Path(run_dir) / "config.yaml").exists():
        shutil.copyfile(config, path.parent / "config.yaml")


def archive_all(dirs: list[Path], into: Path) -> int:
    paths = {}
    try:
        for run_dir in dirs:
            path = archive_path(run_dir, into)
            if path in paths:
                raise ValueError(f"{paths[path]} and {run_dir} would both be {path}: one run per "
                                 "method and seed")
            paths[path] = run_dir
    except (OSError, ValueError) as e:
        print(f"nothing archived: {e}", file=sys.stderr)
        return 1
    for path, run_dir in paths.items():
        archive(run_dir, path)
        print(f"{run_dir} -> {path}", file=sys.stderr)
    return 0


def check(doc: Path) -> bool:
    """Whether the doc's blocks are what their logs give; prints the diff where not."""
    text = doc.read_text()
    diff = list(difflib.unified_diff(text.splitlines(keepends=True),
                                     fill(text, doc.parent).splitlines(keepends=True),
                                     f"{doc} (as committed)", f"{doc} (from the raw logs)"))
    sys.stdout.writelines(diff)
    if diff:
        print(f"{doc}: results tables differ from the raw logs; run python "
              "scripts/results_tables.py", file=sys.stderr)
    return not diff


def write(doc: Path) -> None:
    text = doc.read_text()
    if (filled := fill(text, doc.parent)) != text:
        doc.write_text(filled)
        print(f"updated {doc}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("docs", nargs="*", type=Path, metavar="DOC")
    p.add_argument("--check", action="store_true",
                   help="only compare; exit 1 where a block differs")
    p.add_argument("--archive", nargs="+", type=Path, metavar="RUN_DIR",
                   help="archive these runs' logs into --into instead")
    p.add_argument("--into", type=Path, help="where --archive writes (docs/results/EXP/runs)")
    args = p.parse_args(argv)
    if args.archive:
        if args.into is None or args.docs or args.check:
            p.error("--archive RUN_DIR... takes --into DIR and nothing else")
        return archive_all(args.archive, args.into)
    try:
        if args.check:
            checks = [check(doc) for doc in args.docs or DOCS]
            checks += [] if args.docs else [check_report(exp) for exp in experiments()]
            return 0 if all(checks) else 1
        for doc in args.docs or DOCS:
            write(doc)
        for exp in [] if args.docs else experiments():
            report.write(*experiment_report(exp), exp)
            print(f"updated {exp}'s report", file=sys.stderr)
    except BlockError as e:
        print(f"{p.prog}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
