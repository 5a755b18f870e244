"""The global task schedule: which task the whole system is on after a number of env steps.

Env steps are counted across every actor; the schedule is a pure function of that count, so
actors, the learner (task-boundary signal) and the run's records all agree on it.
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

from actors.envs import TASK_SEQUENCES


@dataclass(frozen=True)
class TaskSchedule:
    tasks: tuple[str, ...]            # one cycle, in training order
    steps_per_task: tuple[int, ...]   # env steps of each task within a cycle
    cycles: int = 1

    def __post_init__(self):
        if not self.tasks:
            raise ValueError("tasks: the sequence is empty")
        if len(self.steps_per_task) != len(self.tasks):
            raise ValueError(f"steps_per_task: {len(self.steps_per_task)} values for "
                             f"{len(self.tasks)} tasks")
        if any(s <= 0 for s in self.steps_per_task):
            raise ValueError(f"steps_per_task: must be positive, got {list(self.steps_per_task)}")
        if self.cycles <= 0:
            raise ValueError(f"cycles: must be positive, got {self.cycles}")

    @cached_property
    def phases(self) -> list[tuple[str, int, int]]:
        """(task, first env step, end env step) of every phase, cycles unrolled."""
        out, start = [], 0
        for _ in range(self.cycles):
            for task, steps in zip(self.tasks, self.steps_per_task):
                out.append((task, start, start + steps))
                start += steps
        return out

    @property
    def total_steps(self) -> int:
        return self.cycles * sum(self.steps_per_task)

    def phase_at(self, env_step: int) -> int:
        """Index into `phases` of the phase env_step falls in (the last one past the end)."""
        for index, (_, start, end) in enumerate(self.phases):
            if start <= env_step < end:
                return index
        return len(self.phases) - 1

    def task_at(self, env_step: int) -> str:
        return self.phases[self.phase_at(env_step)][0]


def expand_tasks(names: Sequence[str]) -> list[str]:
    """Sequence names (TASK_SEQUENCES) replaced by their tasks; Gymnasium ids kept."""
    return [task for name in names for task in TASK_SEQUENCES.get(name, [name])]


def from_config(run: Mapping) -> TaskSchedule:
    """The schedule of a config's `run` section (errors name the key)."""
    tasks = expand_tasks(run["tasks"])
    steps = list(run["steps_per_task"])
    if len(steps) == 1:
        steps *= len(tasks)
    if len(steps) != len(tasks):
        raise ValueError(f"run.steps_per_task: {len(steps)} values for {len(tasks)} tasks "
                         f"{tasks}; give one value or one per task")
    return TaskSchedule(tuple(tasks), tuple(steps), run["cycles"])
