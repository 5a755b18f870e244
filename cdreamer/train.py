"""`cdreamer train` and `cdreamer resume`: one continual run, every component started here.

    cdreamer train --preset minigrid3-cpu --run-dir runs/minigrid3-cpu-s0
    cdreamer train --preset minigrid3 p2e --set replay.admission=reservoir seed=1
    cdreamer resume runs/minigrid3-cpu-s0

Ctrl-C or SIGTERM stops every component cleanly (learner checkpoint, replay data) and leaves a
run dir that `cdreamer resume` continues.
"""

import argparse
import datetime
import logging
import math
import signal
import sys
import threading
from pathlib import Path

import grpc
import ray

from cdreamer.run import REPLAY_WAIT_S, Run, RunError, cause
from learner.config import load


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ray-address", help="join this Ray cluster (default: start Ray locally)")
    p.add_argument("--replay-address", help="use this external replay server HOST:PORT "
                   "(default: start one, storing its data in RUN_DIR/replay)")
    p.add_argument("--num-cpus", type=int, help="CPUs of a locally started Ray (default: all)")
    p.add_argument("--no-progress", dest="progress", action="store_false",
                   help="no progress bar (logs only)")
    p.add_argument("--replay-wait", type=_seconds, default=REPLAY_WAIT_S, metavar="SECONDS",
                   help="how long to wait for the --replay-address server to answer before "
                   "failing (default: 15)")
    p.add_argument("--log-level", default="WARNING", type=str.upper,
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cdreamer train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", nargs="+", default=["minigrid3-cpu"],
                   help="presets from learner/presets.yaml, applied left to right")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="dotted overrides, e.g. replay.admission=reservoir seed=3")
    p.add_argument("--run-dir", type=Path, help="default: runs/<first preset>-<time>")
    p.add_argument("--actors", type=int, help="actor workers (same as --set run.actors=A)")
    p.add_argument("--token", help="bearer token of the replay server")
    _common(p)
    return p


def _seconds(value: str) -> float:
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if not 0 < seconds < math.inf:  # also rejects nan
        raise argparse.ArgumentTypeError(f"expected finite seconds > 0, got {value!r}")
    return seconds


def resume_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cdreamer resume", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    _common(p)
    return p


def train(argv: list[str] | None = None) -> None:
    p = train_parser()
    args = p.parse_args(argv)
    overrides = args.overrides + ([f"run.actors={args.actors}"] if args.actors is not None else [])
    run_dir = args.run_dir or Path("runs") / (
        f"{args.preset[0]}-{datetime.datetime.now():%Y%m%d-%H%M%S}")
    try:
        config = load(args.preset, overrides)
        run = Run.create(config, run_dir, replay_address=args.replay_address, token=args.token,
                         replay_wait=args.replay_wait)
    except (ValueError, ConnectionError) as e:
        p.exit(2, f"{p.prog}: error: {e}\n")  # the message names the field; no usage dump
    _drive(p, run, args)


def resume(argv: list[str] | None = None) -> None:
    p = resume_parser()
    args = p.parse_args(argv)
    try:
        run = Run.open(args.run_dir)
    except ValueError as e:
        p.exit(2, f"{p.prog}: error: {e}\n")
    if args.replay_address:
        run.settings["replay_address"] = args.replay_address
    run.settings["replay_wait"] = args.replay_wait
    _drive(p, run, args)


def _drive(p: argparse.ArgumentParser, run: Run, args) -> None:
    """Starts, drives and stops `run`; a failure is one message and exit status 1."""
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()

    def on_signal():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())

    on_signal()
    event, error = "stopped", None
    try:
        run.start(ray_address=args.ray_address, num_cpus=args.num_cpus)
        on_signal()  # again: starting Ray may install its own handlers
        run.drive(should_stop=stop.is_set, progress=args.progress)
        event = "finished" if run.done else "stopped"
    except (RunError, ConnectionError, ValueError, grpc.RpcError,
            ray.exceptions.RayError) as e:
        event, error = "failed", e
    finally:
        run.stop(event)
    if error is not None:
        sys.exit(f"cdreamer: error: {_message(error)}")
    print(f"cdreamer: run {event}: {run.dir}" + ("" if event == "finished" else
          f" (continue with `cdreamer resume {run.dir}`)"), file=sys.stderr)


def _message(error: Exception) -> str:
    if isinstance(error, grpc.RpcError):
        return f"replay server: {error.code().name}: {error.details()}"
    if isinstance(error, ray.exceptions.RayError):
        return cause(error)
    return str(error)
