"""The environment suite on real Minigrid and MiniHack environments."""

import tempfile

import numpy as np
import pytest

from actors.envs import SMALL_RIVERS, TASK_SEQUENCES, PrivateTempdir, _small_river, collect, make_env, sequence_spec

MINIGRID_TASKS = sorted(set(TASK_SEQUENCES["minigrid3"] + TASK_SEQUENCES["minigrid3-9x9"]))
SHAPES = {
    ("minigrid", "pixels"): ((64, 64, 3), "uint8"),
    ("minigrid", "symbolic"): ((7, 7, 3), "uint8"),
    ("minihack", "pixels"): ((64, 64, 3), "uint8"),
    ("minihack", "symbolic"): ((9, 9, 2), "uint8"),  # (character, colour) per cell
}


def random_policy(num_actions: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return lambda _step: int(rng.integers(num_actions))


def check_layout(episode: dict, num_actions: int) -> None:
    T = len(episode["obs"])
    assert episode["action"].shape == (T, num_actions) and episode["action"].dtype == np.float32
    assert episode["reward"].shape == (T,) and episode["reward"].dtype == np.float32
    assert episode["is_first"].tolist() == [True] + [False] * (T - 1)
    assert episode["is_last"].tolist() == [False] * (T - 1) + [True]
    assert not episode["is_terminal"][:-1].any()
    assert not episode["action"][0].any() and episode["reward"][0] == 0
    assert (episode["action"][1:].sum(axis=1) == 1).all()
    assert set(np.unique(episode["action"][1:])) <= {0.0, 1.0}


SUITE_TASKS = [("minigrid", t, 7, 10) for t in MINIGRID_TASKS] + \
    [("minihack", t, 8, 5) for t in TASK_SEQUENCES["minihack4"] + list(SMALL_RIVERS)]


@pytest.mark.parametrize("obs_mode", ["pixels", "symbolic"])
@pytest.mark.parametrize("suite,task,actions,time_limit", SUITE_TASKS)
def test_suite_tasks_build(suite, task, actions, time_limit, obs_mode):
    env = make_env(task, obs_mode, time_limit=time_limit, seed=0)
    shape, dtype = SHAPES[suite, obs_mode]
    assert env.num_actions == actions and env.obs_space == (shape, dtype)
    episode = collect(env, random_policy(actions), seed=0)
    assert episode["obs"].shape[1:] == shape and episode["obs"].dtype == dtype
    if obs_mode == "symbolic":  # within the value bounds the model is sized from
        assert episode["obs"].max() < env.obs_values == (11 if suite == "minigrid" else 128)
    check_layout(episode, actions)
    if "DoorKey" in task:
        assert env._env.unwrapped.width == (9 if task == "MiniGrid-DoorKey-9x9" else 8)
    env.close()


def test_minihack8_all_build():
    for task in TASK_SEQUENCES["minihack8"]:
        env = make_env(task, "symbolic")
        assert env.num_actions == 8 and env.reset(seed=1)["obs"].shape == (9, 9, 2)
        env.close()


@pytest.mark.parametrize("monsters", [0, 1])
def test_small_river_layout(monsters):
    des = _small_river(monsters)
    rows = des.split("\nMAP\n")[1].split("\nENDMAP")[0].split("\n")
    assert rows == [".....WW..."] * 5  # 10 x 5: a bank of 5, a river 2 wide, a goal bank of 3
    assert des.count('OBJECT:(\'`\',"boulder")') == 4 and "STAIR:(9, 2),down" in des
    assert "BRANCH:(0,0,4,4)" in des and "fillrect (1,1,4,3)" in des  # start bank; boulders off the water
    assert des.count("MONSTER") == monsters


@pytest.mark.parametrize("monsters", [0, 1])
def test_small_river_monster_appears(monsters):
    from minihack import MiniHackNavigation

    env = MiniHackNavigation(des_file=_small_river(monsters), observation_keys=("chars",))
    seen = 0
    for seed in range(10):
        env.seed(seed, seed, False)
        chars = env.reset()[0]["chars"]
        seen += bool(set(chars.ravel().tolist()) - set(b" .`}>@"))  # beside map, goal, agent
    env.close()
    assert seen >= 3 if monsters else seen == 0  # 5 of these 10: out of sight behind boulders at times


@pytest.mark.parametrize("task", list(SMALL_RIVERS))
def test_small_river_is_crossable_and_keeps_rivers_step_limit(task):
    """Random walks (fixed seeds) cross it sometimes (random success 0.14-0.15 in 100 steps);
    the others end by drowning, a monster, or River's own limit of 350 steps: truncation."""
    env = make_env(task, "symbolic", time_limit=400)
    policy = random_policy(8, seed=0)
    episodes = [collect(env, policy, seed=seed) for seed in range(40)]
    env.close()
    for episode in episodes:
        check_layout(episode, 8)
    won = [e for e in episodes if e["is_terminal"][-1] and e["reward"][-1] > 0]
    timed_out = [e for e in episodes if not e["is_terminal"][-1]]
    assert won and all(e["reward"][-1] == pytest.approx(1.0, abs=0.002) for e in won)
    assert timed_out and all(len(e["obs"]) == 351 for e in timed_out)  # 350 steps, not ours


def test_time_limit_is_truncation():
    env = make_env("MiniGrid-DoorKey-8x8-v0", "symbolic", time_limit=5)
    episode = collect(env, random_policy(7), seed=3)  # DoorKey needs far more than 5 steps
    assert len(episode["obs"]) == 6
    check_layout(episode, 7)
    assert not episode["is_terminal"].any()
    env.close()


def test_walking_into_lava_is_terminal():
    env = make_env("MiniGrid-LavaCrossingS9N1-v0", "symbolic", time_limit=20)
    forward = 2
    episodes = [collect(env, lambda _: forward, seed=seed) for seed in range(20)]
    terminal = [e for e in episodes if e["is_terminal"][-1]]
    assert terminal, "no seed put lava straight ahead of the agent"
    for episode in terminal:
        check_layout(episode, 7)
        assert episode["reward"][-1] == 0  # death, not success
    env.close()


def test_minihacks_own_step_limit_is_a_time_out_not_a_terminal_step():
    env = make_env("MiniHack-River-Narrow-v0", "symbolic", time_limit=1000)
    env._env.unwrapped._max_episode_steps = 6  # NLE's own limit (200 by default), reached first
    episode = collect(env, lambda _: 0, seed=1)  # action 0 waits: the river is never crossed
    assert len(episode["obs"]) == 7 and episode["is_last"][-1]
    assert not episode["is_terminal"].any()
    check_layout(episode, env.num_actions)
    env.close()


@pytest.mark.parametrize("task", ["MiniGrid-SimpleCrossingS9N1-v0", "MiniHack-Room-Random-15x15-v0",
                                  "MiniHack-River-Narrow-Monster-10x5"])
def test_same_seed_same_episode(task):
    env = make_env(task, "symbolic", time_limit=15)
    first, again, other = (collect(env, random_policy(env.num_actions, 7), seed=s) for s in (11, 11, 12))
    for key in first:
        np.testing.assert_array_equal(first[key], again[key])
    assert not np.array_equal(first["obs"], other["obs"]) or not np.array_equal(first["reward"], other["reward"])
    env.close()


def test_construction_seed_applies_to_first_reset():
    a, b = make_env("MiniGrid-LavaCrossingS9N1-v0", "symbolic", seed=4), make_env("MiniGrid-LavaCrossingS9N1-v0", "symbolic")
    np.testing.assert_array_equal(a.reset()["obs"], b.reset(seed=4)["obs"])


def test_sequence_spec_and_action_wrapping():
    assert sequence_spec(TASK_SEQUENCES["minigrid3"], "symbolic") == ((7, 7, 3), "uint8", 7, 11)
    assert sequence_spec(["MiniGrid-DoorKey-8x8-v0", "MiniHack-River-v0"]) == ((64, 64, 3), "uint8", 8, None)
    with pytest.raises(ValueError, match="run.tasks: the tasks' symbolic observations differ"):
        sequence_spec(["MiniGrid-DoorKey-8x8-v0", "MiniHack-River-v0"], "symbolic")
    with pytest.raises(ValueError, match="run.tasks: 'MiniGrid-Nope-v0' cannot be made"):
        sequence_spec(["MiniGrid-Nope-v0"])
    env = make_env("MiniGrid-DoorKey-8x8-v0", "symbolic", seed=0, action_dim=8)
    env.reset()
    step = env.step(7)  # executed as 7 % 7 = 0, recorded as index 7
    assert step["action"].shape == (8,) and step["action"][7] == 1
    env.close()


def test_generic_gymnasium_task():
    env = make_env("CartPole-v1", "pixels", time_limit=3)
    episode = collect(env, lambda _: 0, seed=0)
    assert episode["obs"].shape == (4, 64, 64, 3) and episode["obs"].dtype == np.uint8
    env.close()
    env = make_env("CartPole-v1", "symbolic", time_limit=3)
    assert env.obs_space == ((4,), "float32") and collect(env, lambda _: 1, seed=0)["obs"].shape == (4, 4)
    env.close()


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"task": "NoSuchTask-v0"}, "task"),
        ({"task": ""}, "task"),
        ({"task": "MiniGrid-DoorKey-8x8-v0", "obs_mode": "rgb"}, "obs_mode"),
        ({"task": "MiniGrid-DoorKey-8x8-v0", "time_limit": 0}, "time_limit"),
        ({"task": "MiniGrid-DoorKey-8x8-v0", "action_dim": 3}, "action_dim"),
    ],
)
def test_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_env(**kwargs)


def test_bad_action():
    env = make_env("MiniGrid-DoorKey-8x8-v0", "symbolic")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(7)
    env.close()


@pytest.mark.parametrize("task,size,obstacle", [("MiniGrid-SimpleCrossingS5N1", 5, "wall"),
                                                 ("MiniGrid-LavaCrossingS7N1", 7, "lava")])
def test_small_crossings_that_minigrid_does_not_register(task, size, obstacle):
    env = make_env(task, "symbolic", time_limit=10, seed=0)
    env.reset()
    grid = env._env.unwrapped.grid
    inner = [grid.get(x, y) for x in range(1, size - 1) for y in range(1, size - 1)]
    assert env._env.unwrapped.width == size
    assert any(cell is not None and cell.type == obstacle for cell in inner)  # the crossing
    assert any(cell is not None and cell.type == "goal" for cell in inner)
    env.close()


def test_private_tempdir_clears_a_predecessors_files_and_restores_on_close(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    left = tmp_path / "cdreamer-x-worker0" / "nleabc"
    left.mkdir(parents=True)
    private = PrivateTempdir("cdreamer-x-worker0")
    assert not left.exists() and tempfile.gettempdir() == str(private.path)
    made = tempfile.mkdtemp(prefix="nle")
    assert made.startswith(str(private.path))
    private.close()
    assert not private.path.exists() and tempfile.gettempdir() == str(tmp_path)
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "cdreamer-x-worker1").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(OSError, match="cannot clear the actor's temporary directory"):
        PrivateTempdir("cdreamer-x-worker1")
    assert (tmp_path / "elsewhere").exists()
