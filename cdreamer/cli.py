"""`cdreamer <command> ...`: dispatches to each component's own command line."""

import sys

COMMANDS = {
    "replay-server": ("replay_server.cli", "run the standalone replay server"),
    "learner": ("learner.cli", "train the Dreamer learner from a replay server"),
}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        lines = "\n".join(f"  {name:<16}{doc}" for name, (_, doc) in COMMANDS.items())
        print(f"usage: cdreamer <command> [options]\n\ncommands:\n{lines}", file=sys.stderr)
        if argv and argv[0] not in ("-h", "--help"):
            sys.exit(f"cdreamer: unknown command {argv[0]!r}")
        sys.exit(0 if argv else 2)
    module = __import__(COMMANDS[argv[0]][0], fromlist=["main"])
    module.main(argv[1:])
