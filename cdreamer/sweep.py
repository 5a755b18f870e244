"""`cdreamer sweep --preset P --seeds 0-9 --variants fifo,reservoir [--single-task-refs]`:
every (variant, seed) as a trial on a Ray cluster, then the report.

    cdreamer sweep --preset minigrid3-cpu --seeds 0-2 --variants fifo,reservoir+recent,p2e+reservoir
    cdreamer sweep ... --ray-address 10.0.0.1:6379 --dir sweeps/mg3

A variant is `+`-joined parts, each a replay admission (fifo, reservoir, coverage,
random-evict), a replay sampling (uniform, recent, reward, uncertainty) or a preset (p2e,
impala, clear); `-xK` at its end runs K times the preset's env steps per task, evaluated K times
as far apart (`clear-x10`, the paper's 10x budget for the baselines); the variant is also the
trial's `method`. Each trial is a full run (its own replay server, learner,
workers, evaluator) in its own placement group holding what its parts ask for (learner CPUs/GPUs,
one bundle per worker), so Ray places it by its needs and queues the rest. Run dirs are
DIR/VARIANT/seedK (and DIR/single-task/TASK/seedK for the forward-transfer references), so
running the same command again skips finished trials and resumes interrupted ones. A trial whose
run dir holds a run of another config (other presets or --set values) is refused before any trial
starts, with the differing keys (exit status 2): it would be skipped or resumed with its old config
under the new label. A failed trial is retried once (resuming its run dir), then reported.
"""

import argparse
import logging
import re
import signal
import sys
from pathlib import Path

import ray
import yaml
from ray.util.placement_group import placement_group, placement_group_table, remove_placement_group
from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy
from tqdm import tqdm

from cdreamer import report
from cdreamer.records import read_records
from actors.envs import sequence_spec
from cdreamer.run import Run, RunError, check, check_spec, run_config, start_ray, trial_bundles
from learner.config import PRESETS, Config, config_changes, from_snapshot, load
from replay_server.admission import ADMISSIONS
from replay_server.sampling import SAMPLINGS

log = logging.getLogger("cdreamer.sweep")
RETRIES = 1
STOP_FILE = "STOP"  # written into a running trial's run dir to stop it


def parse_seeds(text: str) -> list[int]:
    """'0-9' or '0,3,5' or '0-2,7'."""
    seeds = []
    try:
        for part in text.split(","):
            low, _, high = part.partition("-")
            seeds += range(int(low), int(high or low) + 1)
    except ValueError:
        raise ValueError(f"--seeds: {text!r}; expected e.g. 0-9 or 0,3,5") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds: {text!r} is empty or repeats a seed")
    return seeds


BUDGET = re.compile(r"(?P<base>.+)-x(?P<times>[1-9][0-9]{0,3})")  # e.g. clear-x10


def budget_times(variant: str) -> tuple[str, int]:
    """(the variant without its budget suffix, the multiple of the preset's env steps)."""
    match = BUDGET.fullmatch(variant)
    return (match["base"], int(match["times"])) if match else (variant, 1)


def variant_overrides(variant: str) -> tuple[list[str], list[str]]:
    """(extra presets, overrides) of one variant name; `-xK` at its end (`clear-x10`) is
    applied by `trials`, which knows the steps it multiplies."""
    presets, overrides = [], [f"method={variant}"]
    for part in budget_times(variant)[0].split("+"):
        if part in ADMISSIONS:
            overrides.append(f"replay.admission={part}")
        elif part in SAMPLINGS:
            overrides.append(f"replay.sampling={part}")
        elif part in yaml.safe_load(PRESETS.read_text()):
            presets.append(part)
        else:
            raise ValueError(f"--variants: {part!r} in {variant!r} is not an admission "
                             f"{sorted(ADMISSIONS)}, a sampling {sorted(SAMPLINGS)} or a preset")
    return presets, overrides


def trials(args) -> list[tuple[Path, Config]]:
    out, specs = [], {}  # (tasks, obs mode) -> their SequenceSpec, made once
    for variant in args.variants:
        presets, overrides = variant_overrides(variant)
        times = budget_times(variant)[1]
        if times > 1:  # K x every task's steps, and evaluations K x as far apart
            base = load(args.preset + presets, args.overrides + overrides)
            steps = [s * times for s in base.run.steps_per_task]
            overrides = overrides + [f"run.steps_per_task={steps}",
                                     f"eval.every={base.eval.every * times}"]
        for seed in args.seeds:
            config = load(args.preset + presets, args.overrides + overrides + [f"seed={seed}"])
            spec_key = (tuple(check(config).tasks), config.run.obs_mode)
            if spec_key not in specs:
                specs[spec_key] = sequence_spec(list(spec_key[0]), spec_key[1])
            check_spec(config, specs[spec_key])
            out.append((args.dir / variant / f"seed{seed}", config))
    if args.single_task_refs:
        lengths = {}  # each task once, with the length of its first phase
        for task, start, end in check(load(args.preset, args.overrides)).phases:
            lengths.setdefault(task, end - start)
        for task, steps in lengths.items():
            for seed in args.seeds:
                config = load(args.preset, args.overrides + [
                    f"seed={seed}", "method=single-task", f"run.tasks=[{task}]",
                    f"run.steps_per_task=[{steps}]", "run.cycles=1"])
                out.append((args.dir / "single-task" / task / f"seed{seed}", config))
    return out


def finished(run_dir: Path) -> bool:
    path = run_dir / "metrics.jsonl"
    return path.exists() and any(r.get("event") == "finished" for r in read_records(path))


def config_mismatch(run_dir: Path, old: Config, new: Config) -> str | None:
    """Why the run in `run_dir`, made with `old`, must not be skipped or resumed as a trial of
    `new`; None when the two are equal. No key is exempt: a resumed trial runs on `old` whatever
    `new` says, and a skipped one is reported under `new`'s label."""
    changes = config_changes(old.to_dict(), new.to_dict())
    if not changes:
        return None
    more = f" and {len(changes) - 5} more" if len(changes) > 5 else ""
    return (f"{run_dir} already holds a run made with another config ({'; '.join(changes[:5])}"
            f"{more}); rerun with its original presets and --set values to skip or resume it, "
            "or give another --dir for the new ones")


def refuse_changed(todo: list[tuple[Path, Config]]) -> None:
    """Raises ValueError at the first trial whose run dir holds a run of another config."""
    for run_dir, config in todo:
        if (run_dir / "config.yaml").exists() and (run_dir / "metrics.jsonl").exists():
            old = run_config(run_dir)  # ValueError naming the file: resuming it would fail too
            mismatch = config_mismatch(run_dir, old, config)
            if mismatch:
                raise ValueError(mismatch)


@ray.remote(num_cpus=0, max_retries=0)
def run_trial(run_dir: str, config: dict) -> str:
    """One full run in the caller's placement group; resumes its run dir when it has one.
    It stops (cleanly, between steps) once `RUN_DIR/STOP` exists: the sweep was interrupted."""
    run_dir = Path(run_dir)
    run = Run.open(run_dir) if (run_dir / "metrics.jsonl").exists() else \
        Run.create(from_snapshot(config), run_dir)
    event = "failed"
    try:
        run.start()
        run.drive(should_stop=(run_dir / STOP_FILE).exists, progress=False)
        event = "finished" if run.done else "stopped"
    except KeyboardInterrupt:  # ray.cancel of a trial that was only just starting
        event = "stopped"
        raise
    finally:
        run.stop(event)
    return event


def sweep(args) -> dict[str, str]:
    """Runs every unfinished trial; returns {run dir: finished | skipped | failed: why}."""
    todo, outcome = [], {}
    for run_dir, config in trials(args):
        if finished(run_dir):
            outcome[str(run_dir)] = "skipped"
        else:
            todo.append((run_dir, config))
    pending = {}

    def submit(run_dir, config, attempt):
        group = placement_group(trial_bundles(config), strategy="STRICT_PACK")  # one node: loopback
        ref = run_trial.options(scheduling_strategy=PlacementGroupSchedulingStrategy(
            group, placement_group_capture_child_tasks=True)).remote(str(run_dir), config.to_dict())
        pending[ref] = (run_dir, config, attempt, group)

    for run_dir, config in todo:
        (run_dir / STOP_FILE).unlink(missing_ok=True)  # left by an interrupted sweep
        submit(run_dir, config, 0)
    with tqdm(total=len(todo), unit="trial", disable=not args.progress) as bar:
        bar.set_postfix_str(f"{len(outcome)} skipped")
        try:
            _collect(pending, outcome, submit, bar)
        except KeyboardInterrupt:
            _stop(pending)
            raise
    return outcome


def _stop(pending: dict) -> None:
    """Stops every trial cleanly, each leaving a resumable run dir: a running one (its placement
    group is created) through its STOP file, so it ends between steps and returns; a queued one
    by cancelling it before it starts. Waits for the running ones to return."""
    running = []
    for ref, (run_dir, _, _, group) in pending.items():
        if placement_group_table(group)["state"] == "CREATED":
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / STOP_FILE).touch()
            running.append(ref)
        else:
            ray.cancel(ref)
    ray.wait(running, num_returns=len(running), timeout=300)


def _collect(pending: dict, outcome: dict, submit, bar) -> None:
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        run_dir, config, attempt, group = pending.pop(ready[0])
        remove_placement_group(group)
        try:
            outcome[str(run_dir)] = ray.get(ready[0])
        except ray.exceptions.RayError as e:
            cause = str(getattr(e, "cause", e)).strip().splitlines()[-1]
            if attempt < RETRIES:
                tqdm.write(f"trial {run_dir} failed ({cause}); retrying it once", file=sys.stderr)
                submit(run_dir, config, attempt + 1)
                continue
            outcome[str(run_dir)] = f"failed: {cause}"
        tqdm.write(f"trial {run_dir}: {outcome[str(run_dir)]}", file=sys.stderr)
        bar.update()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="cdreamer sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", nargs="+", required=True)
    p.add_argument("--seeds", required=True, help="e.g. 0-9 or 0,3,5")
    p.add_argument("--variants", required=True, help="comma-separated, e.g. fifo,reservoir+recent")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", dest="overrides")
    p.add_argument("--single-task-refs", action="store_true",
                   help="also run each task alone (the references forward transfer needs)")
    p.add_argument("--dir", type=Path, help="default: sweeps/<first preset>")
    p.add_argument("--ray-address", help="a running Ray cluster (default: start one locally)")
    p.add_argument("--num-cpus", type=int, help="CPUs of a locally started Ray")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    args = p.parse_args(argv)
    args.dir = args.dir or Path("sweeps") / args.preset[0]
    try:
        args.seeds = parse_seeds(args.seeds)
        args.variants = [v for v in args.variants.split(",") if v]
        if not args.variants or len(set(args.variants)) != len(args.variants):
            raise ValueError(f"--variants: {','.join(args.variants)!r} is empty or repeats a "
                             "variant (each has one run dir per seed)")
        todo = trials(args)
        refuse_changed(todo)  # before any trial starts, so nothing in DIR changes
    except ValueError as e:
        p.exit(2, f"{p.prog}: error: {e}\n")
    print(f"{len(todo)} trials in {args.dir}", file=sys.stderr)
    try:
        start_ray(args.ray_address, args.num_cpus)
    except RunError as e:
        p.exit(1, f"{p.prog}: error: {e}\n")
    # After Ray's start, which installs its own: SIGTERM (`kill`, a scheduler's stop, and the
    # only way to stop a sweep run in the background, whose SIGINT is ignored) acts as Ctrl-C.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        outcome = sweep(args)
    except KeyboardInterrupt:
        p.exit(130, f"{p.prog}: interrupted; every trial stopped and resumes when the same "
                    "command runs again\n")
    finally:
        ray.shutdown()
    runs = [Path(d) for d in outcome if "single-task" not in Path(d).parts]
    refs = [Path(d) for d in outcome if "single-task" in Path(d).parts]
    result, groups = report.build(runs, refs)
    report.write(result, groups, args.dir / "report")
    failed = {d: o for d, o in outcome.items() if o.startswith("failed")}
    print(f"{len(outcome) - len(failed)} of {len(outcome)} trials done "
          f"({sum(o == 'skipped' for o in outcome.values())} skipped as finished); "
          f"report: {args.dir / 'report' / 'report.md'}", file=sys.stderr)
    if failed:
        sys.exit("failed trials:\n" + "\n".join(f"  {d}: {o}" for d, o in failed.items()))
