"""Named presets from presets.yaml plus dotted `key=value` overrides, checked against defaults.

    config = load(["dreamerv3", "XS"], ["behavior.horizon=10"])
    config.behavior.horizon  # 10
"""

import math
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import yaml

PRESETS = Path(__file__).with_name("presets.yaml")
IMPALA_ALGOS = ("impala", "clear")
QUEUE_TABLE = "unrolls"  # the replay table of fresh unrolls the IMPALA learner consumes


def fresh_unrolls(config) -> int:
    """IMPALA/CLEAR: the unrolls an update takes from the queue (the rest are replayed)."""
    return config.batch_size - round(config.batch_size * config.impala.replay_fraction)


def env_step_table(config) -> str:
    """The replay table whose steps count the run's env steps: the one every transition
    reaches (the default table of episodes; for IMPALA and CLEAR the queue of unrolls)."""
    return QUEUE_TABLE if config.algo in IMPALA_ALGOS else ""


class Config(Mapping):
    """A read-only nested mapping with attribute access."""

    def __init__(self, data: Mapping):
        self._data = {k: Config(v) if isinstance(v, Mapping) else v for k, v in data.items()}

    def __getattr__(self, name):
        try:
            return self._data[name]
        except KeyError:
            raise AttributeError(f"config has no key {name!r}") from None

    def __getitem__(self, key):
        return self._data[key]

    def __iter__(self):
        return iter(self._data)

    def __len__(self):
        return len(self._data)

    def to_dict(self) -> dict:
        return {k: v.to_dict() if isinstance(v, Config) else v for k, v in self._data.items()}

    def __repr__(self):
        return f"Config({self.to_dict()})"


def _merge(base: dict, update: Mapping, where: str) -> None:
    for key, value in update.items():
        path = f"{where}{key}"
        if key not in base:
            raise ValueError(f"{path}: unknown key")
        if isinstance(base[key], dict):
            if not isinstance(value, Mapping):
                raise ValueError(f"{path}: expected a mapping, got {value!r}")
            _merge(base[key], value, path + ".")
        else:
            base[key] = _coerce(base[key], value, path)


def _coerce(default, value, path: str):
    """The value in the default's type; ints are accepted where floats are expected, and a
    single value where a list is (`--set run.tasks=MiniGrid-Empty-5x5-v0`)."""
    if isinstance(default, list):
        return list(value) if isinstance(value, (list, tuple)) else [value]
    if isinstance(default, bool) or isinstance(value, bool):
        if not (isinstance(default, bool) and isinstance(value, bool)):
            raise ValueError(f"{path}: expected {type(default).__name__}, got {value!r}"
                             f"{_choices(path)}")
        return value
    if isinstance(default, float) and isinstance(value, (int, str)):
        try:  # YAML reads 1e-3 (no dot) as a string
            return float(value)
        except ValueError:
            pass
    if not isinstance(value, type(default)):
        raise ValueError(f"{path}: expected {type(default).__name__}, got {value!r}"
                         f"{_choices(path)}")
    return value


def parse_override(text: str) -> dict:
    """`a.b.c=value` (value parsed as YAML) -> {'a': {'b': {'c': value}}}."""
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise ValueError(f"--set {text!r}: expected key=value, e.g. behavior.horizon=10")
    value = yaml.safe_load(raw) if raw else ""
    for part in reversed(key.split(".")):
        value = {part: value}
    return value


def _apply(data: dict, table: dict, name: str, using: tuple[str, ...] = ()) -> None:
    """Merges preset `name` onto data: first the presets it starts from (`presets: [...]`)."""
    if name not in table or name == "defaults":
        choices = sorted(k for k in table if k != "defaults")
        raise ValueError(f"preset {name!r}: unknown; choose from {choices}")
    if name in using:
        raise ValueError(f"preset {name!r}: starts from itself ({' -> '.join(using + (name,))})")
    preset = dict(table[name])
    for base in preset.pop("presets", []):
        _apply(data, table, base, using + (name,))
    _merge(data, preset, "")


def load(presets: Iterable[str] = (), overrides: Iterable[str] = (),
         path: Path = PRESETS) -> Config:
    table = yaml.safe_load(path.read_text())
    data = table["defaults"]
    method = None  # the preset that chose an IMPALA algo: a later task preset would undo it
    for name in presets:
        _apply(data, table, name)
        if data["algo"] in IMPALA_ALGOS:
            method = name
        elif method is not None:
            raise ValueError(f"preset {name!r}: sets algo {data['algo']} after preset {method!r} "
                             f"chose its own; put the method preset last (--preset {name} {method})")
    for text in overrides:
        _merge(data, parse_override(text), "")
    return validate(Config(data))


def _keys(data: Mapping, where: str = "") -> set[str]:
    return {k for key, value in data.items() for k in (
        _keys(value, f"{where}{key}.") if isinstance(value, Mapping) else [f"{where}{key}"])}


def config_changes(old: Mapping, new: Mapping, where: str = "",
                   ignore: Iterable[str] = ()) -> list[str]:
    """'key: old -> new' for every dotted key both hold whose value differs (a key only one
    holds is a setting of another version, left out; so are the dotted keys in `ignore`)."""
    out = []
    for key, value in new.items():
        if key not in old or f"{where}{key}" in ignore:
            continue
        if isinstance(value, Mapping) and isinstance(old[key], Mapping):
            out += config_changes(old[key], value, f"{where}{key}.", ignore)
        elif old[key] != value:
            out.append(f"{where}{key}: {old[key]!r} -> {value!r}")
    return out


# Settings added after runs were archived, with the value that reproduces those runs.
SETTINGS_ADDED_LATER = (("run", "learner_threads", 0),                   # issue 18
                        ("world_model", "head_inputs", "deter_stoch"))  # issue 19


def with_later_settings(snapshot: Mapping) -> dict:
    """A saved config with the settings added since in the form that reproduces its run."""
    snapshot = dict(snapshot)
    if isinstance(snapshot.get("compile"), bool):  # before it named a backend (issue 18)
        snapshot["compile"] = "inductor" if snapshot["compile"] else "none"
    for section, key, old_value in SETTINGS_ADDED_LATER:
        if isinstance(snapshot.get(section), Mapping) and key not in snapshot[section]:
            snapshot[section] = {**snapshot[section], key: old_value}
    return snapshot


def from_snapshot(snapshot: Mapping, overrides: Iterable[str] = (), path: Path = PRESETS) -> Config:
    """A config a run saved (`to_dict()`), checked again. It must hold every key: a snapshot
    without some was made by an older version, whose behaviour for them today's defaults
    need not reproduce (issue 16 added loss settings whose defaults are DreamerV2's)."""
    if not isinstance(snapshot, Mapping):
        raise ValueError(f"expected a mapping of settings, got {type(snapshot).__name__}")
    snapshot = with_later_settings(snapshot)
    data = yaml.safe_load(path.read_text())["defaults"]
    missing = sorted(_keys(data) - _keys(snapshot))
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise ValueError(f"made by an older version of continual-dreamer (no {', '.join(missing[:5])}"
                         f"{more}); this version cannot continue it")
    _merge(data, snapshot, "")
    for text in overrides:
        _merge(data, parse_override(text), "")
    return validate(Config(data))


# Keys that must be > 0; counts and sizes, and the `%` divisors of the update loop.
POSITIVE = (
    "batch_size", "train_ratio", "behavior.slow_critic_every",
    "learner.publish_every", "learner.checkpoint_every", "learner.log_every",
    "replay.capacity_steps", "eval.every", "eval.episodes", "run.learner_cpus",
    *(f"run.{k}" for k in ("cycles", "time_limit", "actors", "envs_per_actor", "chunk_steps",
                            "max_lead", "worker_recovery_s")),
    *(f"model.{k}" for k in ("deter", "stoch", "classes", "hidden", "units", "layers",
                              "cnn_depth", "embed", "grid_embed", "grid_values")),
    "plan2explore.layers", "plan2explore.units",
    *(f"impala.{k}" for k in ("lr", "rms_alpha", "rms_eps", "clip", "queue_steps")),
    *(f"world_model.{k}" for k in ("lr", "eps", "clip")),
    *(f"behavior.{k}" for k in ("actor_lr", "critic_lr", "eps", "clip")),
    "plan2explore.lr", "learner.prefetch",
)
NON_NEGATIVE = (
    *(f"world_model.{k}" for k in ("kl_scale", "kl_free", "kl_dyn", "kl_rep", "reward_scale",
                                    "cont_scale")),
    "behavior.entropy", "behavior.slowreg", "plan2explore.intrinsic", "plan2explore.extrinsic",
    "l2.lam", "replay.prefill", "run.actor_cpus", "run.learner_gpus",
    *(f"impala.{k}" for k in ("entropy", "baseline_cost", "policy_cloning", "value_cloning")),
)
MAX_LEARNER_THREADS = 256  # torch starts that many OpenMP threads at its first parallel op
# What the error adds where "invalid value" alone would not say why.
WHY = {
    "run.learner_threads": f" (0 to {MAX_LEARNER_THREADS}; 0: run.learner_cpus rounded down, at least 1)",
    "behavior.horizon": " (at least 1; 2 with behavior.returns=arrival, which pairs R_t+1 "
                        "with v_t, so 1 would leave the actor no target)",
    "plan2explore.separate_policies": " (needs plan2explore.enabled=true)",
}
# Settings with a fixed set of values, and those values (named in the error).
CHOICES = {
    "algo": ("dreamerv2", "dreamerv3", *IMPALA_ALGOS),
    "precision": ("float32", "bf16"),
    "compile": ("none", "inductor", "aot_eager"),
    "model.act": ("elu", "silu"),
    "model.init": ("glorot_uniform", "trunc_normal", "torch"),
    "world_model.kl": ("balance", "free_bits"),
    "world_model.recon": ("gaussian", "mse"),
    "world_model.reward_head": ("mse", "symlog_twohot"),
    "world_model.reward_clip": ("tanh", "identity"),
    "world_model.head_inputs": ("deter_stoch", "deter"),
    "behavior.critic_head": ("mse", "symlog_twohot"),
    "behavior.critic_target": ("slow", "fast"),
    "behavior.returns": ("arrival", "next"),
    "run.obs_mode": ("pixels", "symbolic"),
}


def _choices(key: str) -> str:
    return f"; choose from {list(CHOICES[key])}" if key in CHOICES else ""


def _get(config: Config, key: str):
    for part in key.split("."):
        config = config[part]
    return config


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def validate(config: Config) -> Config:
    # A list, not a dict: a key checked twice (rms_alpha: positive, and below 1) gets both.
    checks = [
        ("seed", config.seed >= 0),
        ("device", re.fullmatch(r"cpu|cuda(:\d+)?", config.device) is not None),
        ("batch_length", config.batch_length > 1),
        ("model.unimix", 0 <= config.model.unimix < 1),
        ("model.weight_decay", 0 <= config.model.weight_decay < 1),
        ("world_model.kl_balance", 0 <= config.world_model.kl_balance <= 1),
        ("behavior.discount", 0 < config.behavior.discount <= 1),
        ("behavior.lam", 0 <= config.behavior.lam <= 1),
        ("behavior.slow_critic_mix", 0 < config.behavior.slow_critic_mix <= 1),
        ("behavior.horizon", config.behavior.horizon >= (1 if config.behavior.returns == "next" else 2)),
        ("plan2explore.ensemble", config.plan2explore.ensemble > 1),
        ("plan2explore.separate_policies", config.plan2explore.enabled
         or not config.plan2explore.separate_policies),
        ("run.tasks", len(config.run.tasks) > 0 and all(isinstance(t, str) for t in config.run.tasks)),
        ("run.steps_per_task", all(isinstance(s, int) and s > 0 for s in config.run.steps_per_task)),
        ("impala.replay_fraction", 0 <= config.impala.replay_fraction < 1),
        ("impala.discount", 0 < config.impala.discount <= 1),
        ("impala.rms_alpha", 0 < config.impala.rms_alpha < 1),
        ("run.learner_threads", 0 <= config.run.learner_threads <= MAX_LEARNER_THREADS),
        *((key, _get(config, key) in choices) for key, choices in CHOICES.items()),
        *((key, _finite(_get(config, key)) and _get(config, key) > 0) for key in POSITIVE),
        *((key, _finite(_get(config, key)) and _get(config, key) >= 0) for key in NON_NEGATIVE),
    ]
    for key, ok in checks:
        if not ok:
            raise ValueError(f"{key}: invalid value {_get(config, key)!r}"
                             f"{_choices(key) or WHY.get(key, '')}")
    if config.algo in IMPALA_ALGOS:
        _check_impala(config)
    # Workers stop max_lead env steps past what the updates account for, and the learner's
    # next update needs batch_size x batch_length / train_ratio more: below that both wait.
    per_update = config.batch_size * config.batch_length / config.train_ratio
    if config.run.max_lead < per_update:
        raise ValueError(f"run.max_lead: {config.run.max_lead} is below the {per_update:g} env "
                         "steps one update needs (batch_size x batch_length / train_ratio); "
                         "the workers would wait for the learner and the learner for them")
    return config


def _check_impala(config: Config) -> None:
    cfg, run = config.impala, config.run
    fresh = config.batch_size * (1 - cfg.replay_fraction)
    if abs(fresh - round(fresh)) > 1e-9 or (config.algo == "clear") != (cfg.replay_fraction > 0):
        raise ValueError(f"impala.replay_fraction: {cfg.replay_fraction:g} must split batch_size "
                         f"{config.batch_size} into whole unrolls, and be > 0 exactly for clear")
    # Each update consumes `fresh` unrolls of batch_length transitions: that is its ratio.
    ratio = config.batch_size / round(fresh)
    if abs(config.train_ratio - ratio) > 1e-9:
        raise ValueError(f"train_ratio: {config.algo} replays batch_size / fresh unrolls = "
                         f"{ratio:g} steps per env step (impala.replay_fraction "
                         f"{cfg.replay_fraction:g}), got {config.train_ratio:g}")
    for key in ("l2.enabled", "plan2explore.enabled", "compile"):
        if _get(config, key) not in (False, "none"):
            raise ValueError(f"{key}: the Dreamer learner's; {config.algo} has none")
    if config.replay.prefill:
        raise ValueError(f"replay.prefill: {config.algo} learns from the first unrolls on (it "
                         f"acts with its own policy from the start), got {config.replay.prefill}")
    # Unconsumed transitions: at most the workers' lead, one chunk per env and the open
    # unrolls. The queue counts steps, one more than transitions per unroll, and an unroll may
    # hold a single transition (an episode's last): twice the transitions bounds the steps.
    held = 2 * (run.max_lead + run.actors * run.envs_per_actor * (run.chunk_steps + config.batch_length))
    if cfg.queue_steps < held:
        raise ValueError(f"impala.queue_steps: {cfg.queue_steps} cannot hold the {held} steps the "
                         "workers may put in the queue ahead of the learner (2 x (run.max_lead + "
                         "actors x envs_per_actor x (chunk_steps + batch_length)): an unroll holds "
                         "one step more than its transitions, and may hold one); the queue would "
                         "drop unrolls")
    if config.precision != "float32":
        raise ValueError(f"precision: {config.algo} trains in float32 (V-trace's importance "
                         f"ratios and targets in {config.precision} would differ), got "
                         f"{config.precision}")
