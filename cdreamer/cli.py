"""`cdreamer <command> ...`: dispatches to each component's own command line."""

import importlib
import sys

COMMANDS = {
    "train": ("cdreamer.train:train", "train on a task sequence: every component, one command"),
    "resume": ("cdreamer.train:resume", "continue a stopped or killed run from its run dir"),
    "report": ("cdreamer.report:main", "metrics, curves and plots of many runs, by method"),
    "sweep": ("cdreamer.sweep:main", "every (variant, seed) as a trial on a Ray cluster, then the report"),
    "retention": ("cdreamer.retention:main", "replay composition per admission rule over a task sequence"),
    "probe": ("cdreamer.probe:main", "each run's world-model losses on every task of its sequence"),
    "replay-server": ("replay_server.cli:main", "run the standalone replay server"),
    "learner": ("learner.cli:main", "train the Dreamer learner from a replay server"),
}

# Top-level modules of the `agent` extra (and what they are installed as). A plain
# `pip install continual-dreamer` has the replay server's dependencies alone.
AGENT_MODULES = {
    "torch": "torch", "ray": "ray", "gymnasium": "gymnasium", "minigrid": "minigrid",
    "minihack": "minihack", "nle": "nle", "yaml": "pyyaml",
    "tensorboard": "tensorboard", "matplotlib": "matplotlib", "PIL": "pillow",
    "rliable": "rliable", "pkg_resources": "setuptools<80",
}
AGENT_INSTALL = 'pip install "continual-dreamer[agent]"'


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        lines = "\n".join(f"  {name:<16}{doc}" for name, (_, doc) in COMMANDS.items())
        print(f"usage: cdreamer <command> [options]\n\ncommands:\n{lines}", file=sys.stderr)
        if argv and argv[0] not in ("-h", "--help"):
            sys.exit(f"cdreamer: unknown command {argv[0]!r}")
        sys.exit(0 if argv else 2)
    module, function = COMMANDS[argv[0]][0].split(":")
    try:
        command = getattr(importlib.import_module(module), function)
    except ModuleNotFoundError as e:
        missing = (e.name or "").partition(".")[0]
        if missing not in AGENT_MODULES:
            raise
        package = AGENT_MODULES[missing]
        what = repr(e.name) + (f" ({package})" if package != missing else "")
        print(f"cdreamer {argv[0]}: module {what} is not installed; it is in the agent extra: "
              f"{AGENT_INSTALL} (from a checkout: pip install -c constraints.txt -e \".[agent]\")",
              file=sys.stderr)
        sys.exit(2)
    command(argv[1:])
