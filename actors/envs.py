"""Environment suite: Minigrid, MiniHack and generic Gymnasium tasks behind one step-dict API.

Every step dict follows the learner's episode layout: `obs` is what the agent saw, `action` the
float32 one-hot of the action that led to it (zeros on the first step), `reward` the float32
reward for arriving at it (0 on the first step), and `is_first`, `is_last`, `is_terminal`.
Hitting the time limit (ours or the env's own) is truncation: is_last without is_terminal.

NLE (MiniHack) environments are not thread-safe: give every worker thread its own env.
"""

import re
import shutil
import tempfile
from pathlib import Path
from typing import Callable, NamedTuple

import gymnasium as gym
import numpy as np
from PIL import Image

MINIHACK = {
    name: f"MiniHack-{name}-v0"
    for name in [
        "Room-Random-15x15", "Room-Monster-15x15", "Room-Trap-15x15", "Room-Ultimate-15x15",
        "River-Narrow", "River", "River-Monster", "HideNSeek",
    ]
}
DOORKEY_9X9 = "MiniGrid-DoorKey-9x9"  # ours: minigrid registers no 9x9 DoorKey
# Ours: MiniHack's River-Narrow (a river 2 wide, boulders to push in) shrunk to 10 x 5, alone
# and with one random monster; see _small_river.
SMALL_RIVERS = {"MiniHack-River-Narrow-10x5": 0, "MiniHack-River-Narrow-Monster-10x5": 1}
MINIGRID_CROSSINGS = ["MiniGrid-SimpleCrossingS9N1-v0", "MiniGrid-LavaCrossingS9N1-v0"]

TASK_SEQUENCES: dict[str, list[str]] = {
    "minigrid3": ["MiniGrid-DoorKey-8x8-v0", *MINIGRID_CROSSINGS],  # what the paper's code ran
    "minigrid3-9x9": [DOORKEY_9X9, *MINIGRID_CROSSINGS],
    "minihack4": [MINIHACK[n] for n in ["Room-Random-15x15", "Room-Trap-15x15", "River-Narrow", "River-Monster"]],
    "minihack8": list(MINIHACK.values()),
}
OBS_MODES = ("pixels", "symbolic")
IMAGE_SIZE = 64


def _resize(image: np.ndarray) -> np.ndarray:
    if image.shape[:2] == (IMAGE_SIZE, IMAGE_SIZE):
        return image
    resized = Image.fromarray(image).resize((IMAGE_SIZE, IMAGE_SIZE), Image.NEAREST)
    return np.asarray(resized, dtype=np.uint8)


def _custom_minigrid(task: str):
    """Layouts minigrid registers no id for: DoorKey-9x9 and crossings of size 5 and 7
    (`MiniGrid-SimpleCrossingS5N1`, `MiniGrid-LavaCrossingS7N1`, ...); None for any other id."""
    from minigrid.core.world_object import Lava, Wall
    from minigrid.envs import CrossingEnv, DoorKeyEnv

    if task == DOORKEY_9X9:
        return DoorKeyEnv(size=9)
    if match := re.fullmatch(r"MiniGrid-(Simple|Lava)CrossingS([57])N1", task):
        return CrossingEnv(size=int(match[2]), num_crossings=1,
                           obstacle_type=Lava if match[1] == "Lava" else Wall)
    return None


def _small_river(monsters: int) -> str:
    """MiniHack's River-Narrow layout (minihack/envs/river.py, 25 x 7) at 10 x 5: start and 4
    boulders at random left of a river 2 wide, the goal at the middle of the far edge (a bank 3
    wide), `monsters` random monsters. Crossing takes at least two boulders pushed in (diagonal
    pushes count; a boulder may sink without filling). Deliberately unlike the original: 4
    boulders (its 5) on a far denser bank, and their area ends before the water (the
    original's reaches into the river's first column, where a boulder is lost)."""
    from minihack import LevelGenerator

    width, height, river = 10, 5, 2
    bank = width - 3 - river  # the start bank's width; the goal bank is 3 wide
    level = LevelGenerator(map="\n".join(["." * bank + "W" * river + "..."] * height))
    level.set_start_rect((0, 0), (bank - 1, height - 1))
    level.set_area_variable("$boulder_area", type="fillrect", x1=1, y1=1, x2=bank - 1, y2=height - 2)
    for _ in range(4):
        level.add_object_area("$boulder_area", name="boulder", symbol="`")
    for _ in range(monsters):
        level.add_monster()
    level.add_goal_pos((width - 1, height // 2))
    return level.get_des()


def _is_image(space: gym.Space) -> bool:
    return isinstance(space, gym.spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3


PIXELS = gym.spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
# MiniHack's symbolic view: the character and colour of each cell of the 9 x 9 crop around the
# agent, what a player sees. Its glyph ids would need a 5976-value embedding and decoder;
# NetHack's default symbols are ASCII, its colours 16.
MINIHACK_SYMBOLIC = gym.spaces.Box(0, np.broadcast_to(np.array([127, 15], np.uint8), (9, 9, 2)),
                                   (9, 9, 2), np.uint8)


def _minigrid_symbolic() -> gym.spaces.Box:
    """Minigrid's 7 x 7 x (object, colour, state) ids: bounded by its own tables (its space
    says 255)."""
    from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX

    high = np.array([max(t.values()) for t in (OBJECT_TO_IDX, COLOR_TO_IDX, STATE_TO_IDX)], np.uint8)
    return gym.spaces.Box(0, np.broadcast_to(high, (7, 7, 3)), (7, 7, 3), np.uint8)


def _gym_make(task: str, **options) -> gym.Env:
    try:
        return gym.make(task, **options)
    except gym.error.Error as error:
        raise ValueError(f"task: unknown task {task!r} ({error})") from error


def _build(task: str, obs_mode: str) -> tuple[gym.Env, Callable[[object], np.ndarray], gym.spaces.Box]:
    """The raw Gymnasium env, the function turning its observation into ours, and the space of
    ours (integer grids: their true value bounds)."""
    if task.startswith("MiniHack-"):
        import minihack  # noqa: F401  (registers the MiniHack ids)

        keys = ("pixel_crop",) if obs_mode == "pixels" else ("chars_crop", "colors_crop")
        options = dict(observation_keys=keys, reward_win=1, reward_lose=0, penalty_step=-0.001,
                       character="mon-hum-neu-mal")
        if task in SMALL_RIVERS:  # gym.make would take max_episode_steps for its own wrapper
            from minihack import MiniHackNavigation

            env = MiniHackNavigation(des_file=_small_river(SMALL_RIVERS[task]),
                                     max_episode_steps=350, **options)  # River's own limit
        else:
            env = _gym_make(task, **options)
        if obs_mode == "pixels":
            return env, lambda o: _resize(o["pixel_crop"]), PIXELS
        return env, lambda o: np.stack([o["chars_crop"], o["colors_crop"]], -1), MINIHACK_SYMBOLIC
    if task.startswith("MiniGrid-"):
        import minigrid  # noqa: F401  (registers the MiniGrid ids)
        from minigrid.wrappers import RGBImgPartialObsWrapper

        env = _custom_minigrid(task) or gym.make(task)
        if obs_mode == "pixels":
            return RGBImgPartialObsWrapper(env, tile_size=8), lambda o: _resize(o["image"]), PIXELS
        return env, lambda o: o["image"], _minigrid_symbolic()
    env = _gym_make(task, render_mode="rgb_array" if obs_mode == "pixels" else None)
    if obs_mode == "symbolic":
        if not isinstance(env.observation_space, gym.spaces.Box):
            env.close()
            raise ValueError(f"obs_mode: 'symbolic' needs a Box observation, {task!r} has {env.observation_space}")
        return env, np.asarray, env.observation_space
    if _is_image(env.observation_space):
        return env, _resize, PIXELS
    return env, lambda _: _resize(env.render()), PIXELS


class DreamerEnv:
    """One Gymnasium env stepping in the learner's episode layout.

    `action_dim` widens the one-hot to a sequence's union action count (see `sequence_spec`):
    an index a >= the task's own count n is executed as a % n, but recorded as a.
    """

    def __init__(self, task: str, obs_mode: str = "pixels", time_limit: int = 100,
                 seed: int | None = None, action_dim: int | None = None):
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode: must be one of {OBS_MODES}, got {obs_mode!r}")
        if not isinstance(time_limit, int) or time_limit < 1:
            raise ValueError(f"time_limit: must be a positive int, got {time_limit!r}")
        self.task, self.obs_mode, self.time_limit = task, obs_mode, time_limit
        self._env, self._convert, self._space = _build(task, obs_mode)
        if not isinstance(self._env.action_space, gym.spaces.Discrete):
            self._env.close()
            raise ValueError(f"task: {task!r} has no discrete action space")
        self.native_actions = int(self._env.action_space.n)
        if action_dim is not None and action_dim < self.native_actions:
            raise ValueError(f"action_dim: {action_dim} < {task!r}'s {self.native_actions} actions")
        self.num_actions = action_dim or self.native_actions
        self._seed, self._steps = seed, 0

    @property
    def obs_space(self) -> tuple[tuple[int, ...], str]:
        """(shape, dtype name) of `obs`."""
        return tuple(self._space.shape), np.dtype(self._space.dtype).name

    @property
    def obs_values(self) -> int | None:
        """Integer observations (grids) take values 0 .. obs_values - 1; None for others."""
        if self.obs_mode == "pixels" or not np.issubdtype(self._space.dtype, np.integer):
            return None
        return int(np.max(self._space.high)) + 1

    def _seed_env(self, seed: int) -> int | None:
        """NLE ignores reset(seed=...): its RNGs are seeded for the next reset via seed()."""
        base = self._env.unwrapped
        if hasattr(base, "nethack"):
            base.seed(seed, seed, False)
            return None
        return seed

    def reset(self, seed: int | None = None) -> dict:
        seed = self._seed if seed is None else seed
        self._seed = None  # the construction seed applies to the first reset only
        obs, _ = self._env.reset(seed=None if seed is None else self._seed_env(seed))
        self._steps = 0
        return self._step_dict(obs, None, 0.0, first=True, last=False, terminal=False)

    def step(self, action: int) -> dict:
        action = int(action)
        if not 0 <= action < self.num_actions:
            raise ValueError(f"action: {action} outside [0, {self.num_actions})")
        obs, reward, terminated, truncated, info = self._env.step(action % self.native_actions)
        self._steps += 1
        last = terminated or truncated or self._steps >= self.time_limit
        base = self._env.unwrapped
        if hasattr(base, "nethack") and info.get("end_status") == base.StepStatus.ABORTED:
            # NLE ends its own step limit as terminated (not truncated: it checks the limit
            # before counting the step) with end_status ABORTED: a time-out, not a terminal
            # state. Dying on that very step reads the same in NLE: a time-out too.
            terminated = False
        return self._step_dict(obs, action, reward, first=False, last=last, terminal=terminated)

    def _step_dict(self, obs, action, reward, first, last, terminal) -> dict:
        obs = np.array(self._convert(obs))
        one_hot = np.zeros(self.num_actions, np.float32)
        if action is not None:
            one_hot[action] = 1.0
        return {"obs": obs, "action": one_hot, "reward": np.float32(reward),
                "is_first": first, "is_last": bool(last), "is_terminal": bool(terminal)}

    def close(self) -> None:
        self._env.close()


def make_env(task: str, obs_mode: str = "pixels", time_limit: int = 100,
             seed: int | None = None, action_dim: int | None = None) -> DreamerEnv:
    """`task` is a TASK_SEQUENCES member, one of our layouts ("MiniGrid-DoorKey-9x9",
    SMALL_RIVERS, ...) or any Gymnasium id."""
    if not isinstance(task, str) or not task:
        raise ValueError(f"task: must be a non-empty string, got {task!r}")
    return DreamerEnv(task, obs_mode, time_limit, seed, action_dim)


class SequenceSpec(NamedTuple):
    obs_shape: tuple[int, ...]
    obs_dtype: str
    action_dim: int
    obs_values: int | None  # integer observations: the most values a cell takes (DreamerEnv)


def sequence_spec(tasks: list[str], obs_mode: str = "pixels") -> SequenceSpec:
    """What every task of a sequence shares: one observation space, and the largest action
    count (see DreamerEnv) and cell value count. Errors name the task."""
    specs = {}
    for task in dict.fromkeys(tasks):
        try:
            env = make_env(task, obs_mode)
        except gym.error.Error as e:
            raise ValueError(f"run.tasks: {task!r} cannot be made: {e}") from None
        specs[task] = (*env.obs_space, env.native_actions, env.obs_values)
        env.close()
    spaces = {spec[:2] for spec in specs.values()}
    if len(spaces) > 1:
        shown = ", ".join(f"{t}: {s[1]} {list(s[0])}" for t, s in specs.items())
        raise ValueError(f"run.tasks: the tasks' {obs_mode} observations differ ({shown}); "
                         "one agent needs one observation space")
    shape, dtype = spaces.pop()
    values = [spec[3] for spec in specs.values() if spec[3] is not None]
    return SequenceSpec(shape, dtype, max(spec[2] for spec in specs.values()),
                        max(values) if values else None)


class PrivateTempdir:
    """Points this process's temporary files at a fresh gettempdir()/name, first removing what
    a killed process of the same name left there: NLE keeps per-env files in temporary
    directories that only `close()` removes. For Ray actors, which may be killed and restarted
    with the same arguments. `close()` removes it and restores the previous temp dir."""

    def __init__(self, name: str):
        self.path, self._previous = Path(tempfile.gettempdir()) / name, tempfile.tempdir
        try:
            shutil.rmtree(self.path)
        except FileNotFoundError:
            pass
        except OSError as e:
            raise OSError(f"cannot clear the actor's temporary directory {self.path}: {e}") from None
        self.path.mkdir(parents=True)
        tempfile.tempdir = str(self.path)

    def close(self) -> None:
        tempfile.tempdir = self._previous
        shutil.rmtree(self.path, ignore_errors=True)


def collect(env: DreamerEnv, policy_fn: Callable[[dict], int], seed: int | None = None) -> dict[str, np.ndarray]:
    """Run one whole episode, `policy_fn(step_dict) -> action`, stacking each field to [T, ...]."""
    steps = [env.reset(seed=seed)]
    while not steps[-1]["is_last"]:
        steps.append(env.step(policy_fn(steps[-1])))
    return {key: np.stack([s[key] for s in steps]) for key in steps[0]}
