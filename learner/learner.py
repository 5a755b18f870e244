"""The learner process: replay batches in, updates, policy weights and checkpoints out.

    learner = Learner(config, run_dir, "127.0.0.1:50051")
    learner.run(max_updates=1000)

Runs as a plain process (`python -m learner`) or inside a Ray actor (issue 4). Updates are
paced against the env steps the replay server has received: at most
`train_ratio / (B * T)` updates per inserted step, so the replay ratio does not depend on
machine speed; the first `replay.prefill` steps (random acting) earn no updates. Policy weights go to a publisher every `publish_every` updates with a
monotonically increasing version; checkpoints hold model, optimisers, counters and RNGs.
"""

import contextlib
import json
import logging
import os
import time
from collections import defaultdict, deque
from collections.abc import Callable, Iterator
from pathlib import Path

import grpc
import numpy as np
import torch

from learner.agents import make_agent
from learner.config import IMPALA_ALGOS, Config, env_step_table
from replay_server.client import ReplayClient

log = logging.getLogger("learner")
KEEP_CHECKPOINTS = 2
MAX_PENDING = 1000  # train records kept for the driver to take (a plain `python -m learner` takes none)
QUEUE_WAIT_S = 1.0  # IMPALA: the longest wait for the queue before checking for a stop


class FilePublisher:
    """Writes the acting weights to DIR/policy.pt atomically: {"version", "state", "updates"}
    (the learner's update count when they were published)."""

    def __init__(self, directory: Path):
        self.path = Path(directory) / "policy.pt"
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def __call__(self, version: int, state: dict[str, torch.Tensor], updates: int) -> None:
        tmp = self.path.with_suffix(".tmp")
        torch.save({"version": version, "state": state, "updates": updates}, tmp)
        os.replace(tmp, self.path)


def batch_spec(signature: dict, algo: str = "dreamerv2") -> tuple[tuple[int, ...], str, int]:
    """(obs shape, obs dtype, action dim) from a replay server's signature, checked."""
    needed = ("obs", "action", "reward", "is_first", "is_terminal",
              *(("behaviour_logits", "behaviour_value") if algo in IMPALA_ALGOS else ()))
    missing = [k for k in needed if k not in signature]
    if missing:
        raise ValueError(f"replay signature: missing fields {missing}; the learner needs {list(needed)}")
    action = signature["action"]
    if len(action.shape) != 1 or not action.dtype.startswith("float"):
        raise ValueError(f"replay signature: 'action' must be float [A] one-hot per step, "
                         f"got {action.dtype} {list(action.shape)}")
    return signature["obs"].shape, signature["obs"].dtype, action.shape[0]


class Learner:
    def __init__(self, config: Config, run_dir: str | Path, replay_address: str,
                 token: str | None = None, publisher: Callable | None = None,
                 connect_timeout: float = 30.0):
        self.config, self.run_dir = config, Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "learner_config.json").write_text(json.dumps(config.to_dict(), indent=2))
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        self.device = torch.device(config.device)
        self.replay = ReplayClient(replay_address, token=token)
        try:
            self.replay.wait_ready(connect_timeout)
            signature = self._wait_for_signature(connect_timeout)
        except (TimeoutError, grpc.RpcError) as e:
            raise ConnectionError(f"replay server at {replay_address} unreachable: {e}") from None
        obs_shape, obs_dtype, action_dim = batch_spec(signature, config.algo)
        self.agent = make_agent(obs_shape, obs_dtype, action_dim, config).to(self.device)
        self.publish = publisher or FilePublisher(self.run_dir / "weights")
        # phase: the task phase the L2 anchor was taken in (0: none yet)
        self.counters = {"updates": 0, "version": 0, "replayed_steps": 0, "phase": 0}
        self._env_steps = 0  # env steps the replay server had received when last asked
        self._phase = 0  # the latest phase announced, from another thread; applied between updates
        self.last_metrics: dict = {}  # the latest logged record
        self.last_window: dict = {}  # its metrics
        self.records: deque[dict] = deque(maxlen=MAX_PENDING)  # logged, not yet taken
        self._window, self._window_start, self._waited = defaultdict(list), time.monotonic(), 0.0
        self.checkpoints = self.run_dir / "checkpoints"
        self.checkpoints.mkdir(exist_ok=True)
        self._resume()
        log.info("parameters: %s", self.agent.num_parameters())

    def _wait_for_signature(self, timeout: float) -> dict:
        end = time.monotonic() + timeout
        while not (signature := self.replay.info(table=env_step_table(self.config))["signature"]):
            if time.monotonic() > end:
                raise TimeoutError("no episodes (and so no signature) arrived in time")
            time.sleep(0.2)
        return signature

    # ----- the loop

    def run(self, max_updates: int | None = None, should_stop: Callable[[], bool] = lambda: False
            ) -> dict[str, float]:
        """Trains until max_updates (total, across resumes) or should_stop(); returns the last
        logged window's metrics."""
        cfg = self.config
        steps_per_batch = cfg.batch_size * cfg.batch_length
        impala = cfg.algo in IMPALA_ALGOS
        more = lambda: not should_stop() and (  # noqa: E731
            max_updates is None or self.counters["updates"] < max_updates)
        while more():
            # IMPALA learns each unroll as the queue hands it out, so the queue paces it; it
            # waits for one in turns of QUEUE_WAIT_S, so that a stop is seen while it waits.
            try:
                with self._batches(timeout_seconds=QUEUE_WAIT_S if impala else 0.0) as batches:
                    while more():
                        t0 = time.monotonic()
                        if impala:  # counted once the batch is here: its unrolls were received
                            batch = next(batches)
                            env_steps = self._env_step_count()
                        else:
                            env_steps = self._wait_for_ratio(steps_per_batch, should_stop)
                            if env_steps is None:
                                break
                            batch = next(batches)
                        batch = self._to_device(batch)
                        self._waited += time.monotonic() - t0
                        self._update(batch, env_steps)
            except grpc.RpcError as e:
                if not impala or e.code() != grpc.StatusCode.DEADLINE_EXCEEDED:
                    raise
        self.save_checkpoint()
        return self.last_window

    def train(self, updates: int, env_steps: int, phase: int) -> list[dict]:
        """Lockstep (`run.lockstep`): exactly `updates` updates now, on batches drawn after
        the call starts, with no pacing of its own (the caller counts what `env_steps` earn),
        in task `phase`. Returns the train records logged meanwhile."""
        self.task_boundary(phase)
        if updates > 0:
            with self._batches(updates) as batches:
                for batch in batches:
                    self._update(self._to_device(batch), env_steps)
        return self.take_records()

    def take_records(self) -> list[dict]:
        """The train records logged since the last take (at most MAX_PENDING); safe from
        another thread while the learner logs."""
        return [self.records.popleft() for _ in range(len(self.records))]

    @contextlib.contextmanager
    def _batches(self, num_batches: int = 0, timeout_seconds: float = 0.0
                 ) -> Iterator[Iterator[dict[str, np.ndarray]]]:
        """Batches as the agent's `sources()` ask (num_batches of them; 0: no end): one table's
        batch as the server sends it, or the parts of several stacked along B with `source`
        [B], each row's part. `timeout_seconds` bounds the wait for each of the first part's
        (DEADLINE_EXCEEDED; 0: none)."""
        (table, rows, length), *others = self.agent.sources()
        with contextlib.ExitStack() as stack:
            first = stack.enter_context(self.replay.sample(
                rows, length, num_batches=num_batches, prefetch=self.config.learner.prefetch,
                timeout_seconds=timeout_seconds, table=table))
            yield first if not others else self._stacked(first, others, stack)

    def _stacked(self, first: Iterator, others: list, stack: contextlib.ExitStack) -> Iterator[dict]:
        """The first source's batches with the others' rows stacked under them (`source` [B]);
        until every other table holds an episode, the first's alone (as CLEAR's learner uses
        its fresh batch alone while its replay buffer is empty)."""
        streams = None
        for batch in first:
            if streams is None and all(self.replay.info(table=t)["num_episodes"] for t, _, _ in others):
                streams = [stack.enter_context(self.replay.sample(
                    rows, length, prefetch=self.config.learner.prefetch, table=t))
                    for t, rows, length in others]
            if streams is None:
                yield batch
                continue
            parts = [batch, *(next(s) for s in streams)]
            source = np.repeat(np.arange(len(parts)), [len(p["valid"]) for p in parts])
            yield {**{k: np.concatenate([p[k] for p in parts]) for k in batch}, "source": source}

    def _update(self, batch: dict[str, torch.Tensor], env_steps: int) -> None:
        """One update, then whatever falls due after it: publishing, a checkpoint, a log."""
        lcfg = self.config.learner
        if self._phase > self.counters["phase"]:
            self.counters["phase"] = self._phase
            self.agent.task_boundary()
        for k, v in self._train(batch).items():
            self._window[k].append(v)
        self.counters["updates"] += 1
        self.counters["replayed_steps"] += self.config.batch_size * self.config.batch_length
        updates = self.counters["updates"]
        if updates % lcfg.publish_every == 0:
            self.publish_weights()
        if updates % lcfg.checkpoint_every == 0:
            self.save_checkpoint()
        if updates % lcfg.log_every == 0:
            elapsed = time.monotonic() - self._window_start
            last = {k: float(np.mean(v)) for k, v in self._window.items()}
            window_updates = len(next(iter(self._window.values())))  # one entry per update
            last.update(updates_per_s=window_updates / elapsed,
                        replay_wait_fraction=self._waited / elapsed,
                        train_ratio=self.counters["replayed_steps"] / max(env_steps, 1))
            self._log(last)
            self.last_window = last
            self._window, self._window_start, self._waited = defaultdict(list), time.monotonic(), 0.0

    def _env_step_count(self) -> int:
        info = self.replay.info(table=env_step_table(self.config))
        self._env_steps = info["steps_received"] - info["episodes_received"]
        return self._env_steps

    def _wait_for_ratio(self, steps_per_batch: int, should_stop) -> int | None:
        """Blocks until one more update keeps replayed <= train_ratio x env steps received;
        returns the env steps received (None if asked to stop while waiting). Env steps are
        the server's steps minus its episodes (an episode's first step has no action), the
        count the run's schedule and the workers' lead use too."""
        cfg = self.config
        needed = cfg.replay.prefill + (self.counters["replayed_steps"] + steps_per_batch) / cfg.train_ratio
        while self._env_steps < needed:  # ask the server only once the known count is used up
            if should_stop():
                return None
            if self._env_step_count() < needed:
                time.sleep(0.05)
        return self._env_steps

    def _to_device(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {k: torch.tensor(v, device=self.device) for k, v in batch.items()}

    def _train(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        with torch.autocast(self.device.type, torch.bfloat16,
                            enabled=self.config.precision == "bf16"):
            try:
                return self.agent.update(batch)
            except FloatingPointError as e:
                last = self._checkpoint_paths()[-1:] or ["none yet"]
                raise FloatingPointError(f"{e}; the last finite checkpoint is {last[0]}") from None

    def _log(self, metrics: dict[str, float]) -> None:
        record = {"kind": "train", "updates": self.counters["updates"],
                  "version": self.counters["version"], **metrics}
        with open(self.run_dir / "learner_metrics.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        self.last_metrics = record
        self.records.append(record)
        log.info("update %d: wm %.3f, imagined return %.3f, %.2f updates/s", record["updates"],
                 metrics.get("world_model_loss", float("nan")),
                 metrics.get("task_imagined_return", float("nan")), metrics["updates_per_s"])

    # ----- weights and checkpoints

    def acting_weights(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu().clone() for k, v in self.agent.policy().state_dict().items()}

    def publish_weights(self) -> int:
        self.counters["version"] += 1
        self.publish(self.counters["version"], self.acting_weights(), self.counters["updates"])
        return self.counters["version"]

    def task_boundary(self, phase: int) -> None:
        """The orchestrator's word that training is in task `phase` (only the L2 baseline
        uses it): a phase past the anchor's takes a new anchor before the next update. Said
        again at every start, so a boundary a kill cut short is taken on resume (the anchor's
        phase is checkpointed). Safe from another thread."""
        self._phase = max(self._phase, phase)

    def _checkpoint_paths(self) -> list[Path]:
        return sorted(self.checkpoints.glob("learner-*.pt"))

    def save_checkpoint(self) -> Path:
        path = self.checkpoints / f"learner-{self.counters['updates']:09d}.pt"
        tmp = path.with_suffix(".tmp")
        torch.save({"agent": self.agent.state_dict(),
                    "optimizers": {k: o.state_dict() for k, o in self.agent.optimizers.items()},
                    "anchor": self.agent.anchor, "counters": dict(self.counters),
                    "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state()}, tmp)
        os.replace(tmp, path)
        for old in self._checkpoint_paths()[:-KEEP_CHECKPOINTS]:
            old.unlink()
        return path

    def _resume(self) -> None:
        paths = self._checkpoint_paths()
        if not paths:
            return
        state = torch.load(paths[-1], map_location=self.device, weights_only=False)
        self.agent.load_state_dict(state["agent"])
        for name, optimizer in self.agent.optimizers.items():
            made = [group.get("foreach") for group in optimizer.param_groups]
            optimizer.load_state_dict(state["optimizers"][name])
            for group, foreach in zip(optimizer.param_groups, made):  # this code's, not the saver's
                group["foreach"] = foreach
        self.agent.anchor = state["anchor"]
        self.counters.update(state["counters"])
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])
        log.info("resumed from %s at update %d", paths[-1], self.counters["updates"])
        if self.counters["updates"]:  # actors act with the resumed policy (none yet: at random)
            self.publish_weights()

    def close(self) -> None:
        self.replay.close()
