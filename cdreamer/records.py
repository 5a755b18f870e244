"""A run's `metrics.jsonl` (one JSON object per line, so a run dir describes itself) and its
TensorBoard events.

Record kinds and their keys:
    run     {kind, method, seed, tasks, steps_per_task}   the first line; tasks as trained,
                                                           repeated per cycle
    eval    {kind, env_step, task, task_index, episodes, success, return, policy_version,
             updates, actual_env_step}             env_step the nominal point; the env steps
                                                   reached and the learner's update count of
                                                   the weights used when it started
    replay  {kind, env_step, steps_by_task}                the buffer's composition at each eval
    collect {kind, env_step, task, episodes, return, success}  the actors' own episodes finished
                                                           since the previous eval (mean return,
                                                           success fraction), per task
    actors  {kind, env_step, version, task, pid}            each worker's latest, at each eval
    train   {kind, env_step, time, updates, ...learner metrics}  (time: Unix seconds)
    phase   {kind, env_step, task, phase}                   a task boundary was crossed
    status  {kind, env_step, event, ...}                    started / resumed (with `code`, the
                                                           commit: `git describe --dirty`) /
                                                           stopped / finished / failed / ...
"""

import gzip
import json
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

RECORD_KEYS = {
    "run": {"kind", "method", "seed", "tasks", "steps_per_task"},
    "eval": {"kind", "env_step", "task", "task_index", "episodes", "success", "return",
             "policy_version", "updates", "actual_env_step"},
    "replay": {"kind", "env_step", "steps_by_task"},
    "collect": {"kind", "env_step", "task", "episodes", "return", "success"},
}


def log_path(run_dir: Path) -> Path:
    """A run dir's metrics.jsonl, or the metrics.jsonl.gz it was archived as
    (docs/results/EXP/runs/...) where there is no plain one."""
    plain = Path(run_dir) / "metrics.jsonl"
    archived = plain.with_name("metrics.jsonl.gz")
    return archived if archived.exists() and not plain.exists() else plain


def read_records(path: Path) -> list[dict]:
    """Every whole record of a metrics.jsonl (or .jsonl.gz); a torn last line (a killed run) is
    skipped."""
    records = []
    with (gzip.open if Path(path).suffix == ".gz" else open)(path, "rt") as f:
        for line in f:
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return records


class RunLog:
    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / "metrics.jsonl"
        self._file = open(self.path, "a")
        if self._file.tell() and not self.path.read_bytes().endswith(b"\n"):
            self._file.write("\n")  # after a torn last line (a killed run): a new line
        self._tb = SummaryWriter(str(Path(run_dir) / "tb"))

    def write(self, record: dict) -> None:
        self.write_all([record])

    def write_all(self, records: list[dict]) -> None:
        """The records in one write, so a killed run leaves all of them or none (but a torn
        last line, which reading skips)."""
        for record in records:
            expected = RECORD_KEYS.get(record["kind"])
            assert expected is None or set(record) == expected, (record["kind"], sorted(record))
        self._file.write("".join(json.dumps(record) + "\n" for record in records))
        self._file.flush()
        for record in records:
            self._scalars(record)

    def _scalars(self, record: dict) -> None:
        kind, step = record["kind"], record.get("env_step", 0)
        if kind in ("eval", "collect"):
            for key in ("success", "return"):
                self._tb.add_scalar(f"{kind}_{key}/{record['task']}", record[key], step)
        elif kind == "replay":
            total = max(sum(record["steps_by_task"].values()), 1)
            for task, steps in record["steps_by_task"].items():
                self._tb.add_scalar(f"replay_share/{task}", steps / total, step)
        elif kind == "train":
            for key, value in record.items():
                if isinstance(value, (int, float)) and key not in ("env_step", "kind"):
                    self._tb.add_scalar(f"train/{key}", value, step)

    def close(self) -> None:
        self._file.close()
        self._tb.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
