"""`python -m learner` / `cdreamer learner`: train from a running replay server."""

import argparse
import logging
import signal
import sys
import threading

from learner.config import load
from learner.learner import Learner


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="learner", description=__doc__)
    p.add_argument("--replay", required=True, help="replay server address HOST:PORT")
    p.add_argument("--run-dir", required=True, help="checkpoints, weights and metrics go here")
    p.add_argument("--preset", nargs="*", default=["dreamerv2", "tiny"],
                   help="presets from learner/presets.yaml, applied left to right")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="dotted overrides, e.g. behavior.horizon=10")
    p.add_argument("--updates", type=int, help="stop after this many updates in total")
    p.add_argument("--token", help="the replay server's bearer token")
    p.add_argument("--connect-timeout", type=float, default=30.0,
                   help="seconds to wait for the replay server and its first episodes")
    p.add_argument("--log-level", default="INFO", type=str.upper,
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        config = load(args.preset, args.overrides)
        learner = Learner(config, args.run_dir, args.replay, token=args.token,
                          connect_timeout=args.connect_timeout)
    except (ValueError, ConnectionError) as e:
        p.error(str(e))
    learner.run(args.updates, should_stop=stop.is_set)
    learner.close()
