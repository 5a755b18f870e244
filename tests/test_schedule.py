"""The global task schedule."""

import pytest

from actors.schedule import TaskSchedule


def test_phases_unroll_cycles_and_map_env_steps_to_tasks():
    schedule = TaskSchedule(("a", "b", "c"), (100, 50, 25), cycles=2)
    assert schedule.total_steps == 350
    assert schedule.phases[:4] == [("a", 0, 100), ("b", 100, 150), ("c", 150, 175),
                                   ("a", 175, 275)]
    assert [schedule.task_at(s) for s in (0, 99, 100, 149, 150, 174, 175, 349)] == \
        ["a", "a", "b", "b", "c", "c", "a", "c"]
    assert schedule.phase_at(10_000) == 5 and schedule.task_at(10_000) == "c"


@pytest.mark.parametrize("args,message", [
    (((), ()), "tasks"), ((("a",), (1, 2)), "steps_per_task"), ((("a",), (0,)), "steps_per_task"),
    ((("a",), (5,), 0), "cycles"),
])
def test_bad_schedules_name_the_field(args, message):
    with pytest.raises(ValueError, match=message):
        TaskSchedule(*args)
