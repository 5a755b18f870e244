"""The orchestrator: one continual run on a Ray cluster, driven from this process.

    run = Run.create(config, "runs/a")     # Run.open("runs/a") continues one
    run.start()                            # Ray, replay server, workers, learner, evaluator
    run.drive(should_stop=stop.is_set)     # until the schedule ends or should_stop()
    run.stop()

- The replay server counts env steps for everyone: the global count is its steps received
  minus episodes received (each episode has one first step no action led to). The task
  schedule, evaluations and resume all read that one count, so a resumed run counts no step
  twice (steps of episodes unfinished at a kill were never inserted, so never counted).
- Workers step their envs in calls of `run.chunk_steps`; Ray runs one actor's calls in order,
  so newer weights and a new task are taken between calls, never mid-step.
- Workers stay within `run.max_lead` env steps of what the learner's updates account for
  (prefill + replayed steps / train_ratio): the replay ratio holds when the learner is slower.
- At every multiple of `eval.every` env steps and at the end, the evaluator runs on every task;
  workers wait if they would pass the next evaluation point while one is still running.
- `run.lockstep`: the same parts take turns instead, in rounds: each worker one chunk, in
  order; the learner exactly the updates those env steps earn; the evaluator when a point is
  passed. A seed's run then repeats exactly on one machine (timings aside), at the cost of
  acting and learning no longer overlapping.
"""

import hashlib
import json
import logging
import re
import secrets
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import grpc
import ray
import yaml
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy, PlacementGroupSchedulingStrategy
from tqdm import tqdm

from actors.envs import SequenceSpec, sequence_spec
from actors.evaluator import RemoteEvaluator
from actors.schedule import TaskSchedule, from_config
from actors.worker import RemoteEnvWorker
from cdreamer.records import RunLog, read_records
from learner.config import IMPALA_ALGOS, QUEUE_TABLE, Config, env_step_table, fresh_unrolls, from_snapshot
from learner.remote import RemoteLearner
from replay_server.admission import ADMISSIONS
from replay_server.cli import TOKEN_ENV
from replay_server.client import ReplayClient
from replay_server.process import launch, wait_listening
from replay_server.sampling import SAMPLINGS

log = logging.getLogger("cdreamer")
POLL_S = 0.1  # the loop's longest wait for a worker, the evaluator or the learner
LEARNER_POLL_S = 0.5
REPLAY_WAIT_S = 15.0  # how long an external replay server may take to answer (--replay-wait)
MAX_TRACEBACK = 256 * 1024  # characters of a failed learner's error kept in logs/learner.log


class RunError(RuntimeError):
    """A component failed; the message says which and why (no traceback cascade)."""


def method_label(config: Config) -> str:
    """config.method, or one derived from what distinguishes runs: algorithm, Plan2Explore,
    replay admission and sampling."""
    if config.method:
        return config.method
    if config.algo == "impala":  # it keeps no episodes: no replay rule to name
        return "impala"
    if config.algo == "clear":  # CLEAR's own rule is reservoir, uniform
        parts = ["clear"] + ([config.replay.admission] if config.replay.admission != "reservoir" else [])
        return "/".join(parts + ([config.replay.sampling] if config.replay.sampling != "uniform" else []))
    parts = [config.algo + ("+p2e" if config.plan2explore.enabled else ""), config.replay.admission]
    return "/".join(parts + ([config.replay.sampling] if config.replay.sampling != "uniform" else []))


def check(config: Config) -> TaskSchedule:
    """What config validation alone cannot see: task ids, replay rule names, their combinations."""
    schedule = from_config(config.run)
    for key, names in (("replay.admission", ADMISSIONS), ("replay.sampling", SAMPLINGS)):
        value = config.replay[key.split(".")[1]]
        if value not in names:
            raise ValueError(f"{key}: {value!r} unknown; choose from {sorted(names)}")
    if config.device.startswith("cuda") and not config.run.learner_gpus:
        raise ValueError(f"device: {config.device} needs run.learner_gpus > 0, or Ray places "
                         "the learner where it sees no GPU")
    if config.replay.sampling == "uncertainty" and config.algo in IMPALA_ALGOS:
        raise ValueError(f"replay.sampling: uncertainty needs Plan2Explore's scores, which "
                         f"{config.algo} has not (it has no world model)")
    if config.replay.sampling == "uncertainty" and not config.plan2explore.enabled:
        raise ValueError("replay.sampling: uncertainty needs Plan2Explore's scores "
                         "(add the p2e preset or plan2explore.enabled=true)")
    return schedule


def check_spec(config: Config, spec: SequenceSpec) -> SequenceSpec:
    """Raises ValueError when the model cannot take the tasks' observations."""
    if spec.obs_values is not None and spec.obs_values > config.model.grid_values:
        raise ValueError(f"model.grid_values: {config.model.grid_values}, but the tasks' "
                         f"{config.run.obs_mode} observations take {spec.obs_values} values per "
                         f"cell; it must be at least that (cdreamer train --set "
                         f"model.grid_values={spec.obs_values})")
    return spec


class Run:
    def __init__(self, run_dir: Path, config: Config, spec: SequenceSpec | None = None):
        self.dir, self.config = Path(run_dir), config
        self.schedule = check(config)
        spec = spec or sequence_spec(list(self.schedule.tasks), config.run.obs_mode)
        self.action_dim = check_spec(config, spec).action_dim
        self.settings = json.loads((self.dir / "run.json").read_text())
        # The actors' temporary directories, named after the run so that a restarted actor
        # removes what its killed predecessor left (actors.envs.PrivateTempdir); runs made
        # before run ids existed are named by their directory.
        key = self.settings.get("id") or hashlib.sha1(str(self.dir.resolve()).encode()).hexdigest()[:12]
        self.tempdir_prefix = f"cdreamer-{key}"
        self.server: subprocess.Popen | None = None
        self.replay: ReplayClient | None = None
        self.log: RunLog | None = None
        self._ray_started = False

    @classmethod
    def create(cls, config: Config, run_dir: str | Path, replay_address: str | None = None,
               token: str | None = None, replay_wait: float = REPLAY_WAIT_S) -> "Run":
        run_dir = Path(run_dir)
        if (run_dir / "metrics.jsonl").exists():
            raise ValueError(f"--run-dir: {run_dir} already holds a run; continue it with "
                             f"`cdreamer resume {run_dir}` or choose another directory")
        schedule = check(config)
        spec = check_spec(config, sequence_spec(list(schedule.tasks), config.run.obs_mode))
        if replay_address is not None:
            _probe(replay_address, token, replay_wait).close()
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.yaml").write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))
        (run_dir / "run.json").write_text(json.dumps({"replay_address": replay_address,
                                                      "token": token, "id": secrets.token_hex(6)}))
        run = cls(run_dir, config, spec)
        run.settings["replay_wait"] = replay_wait
        phases = schedule.phases
        with RunLog(run_dir) as records:
            records.write({"kind": "run", "method": method_label(config), "seed": config.seed,
                           "tasks": [p[0] for p in phases],
                           "steps_per_task": [p[2] - p[1] for p in phases]})
        return run

    @classmethod
    def open(cls, run_dir: str | Path) -> "Run":
        run_dir = Path(run_dir)
        if not (run_dir / "config.yaml").exists() or not (run_dir / "metrics.jsonl").exists():
            raise ValueError(f"RUN_DIR: {run_dir} holds no run (no config.yaml and metrics.jsonl)")
        return cls(run_dir, run_config(run_dir))

    # ----- start and stop

    def start(self, ray_address: str | None = None, num_cpus: int | None = None) -> None:
        cfg, run = self.config, self.config.run
        self.log = RunLog(self.dir)
        address = self._start_replay(cluster=ray_address is not None)
        self.env_steps = self._env_steps()
        if not ray.is_initialized():
            start_ray(ray_address, num_cpus)
            self._ray_started = True
        config, token = cfg.to_dict(), self.settings["token"]
        self.phase = self.schedule.phase_at(self.env_steps)
        task = self.schedule.phases[self.phase][0]
        self.workers = [RemoteEnvWorker.options(
            num_cpus=run.actor_cpus, max_restarts=-1, max_task_retries=0,
            scheduling_strategy=bundle_strategy(1 + i if run.actor_cpus else -1)).remote(
                task, config, address, num_envs=run.envs_per_actor, obs_mode=run.obs_mode,
                time_limit=run.time_limit, action_dim=self.action_dim, seed=cfg.seed * 100 + i,
                token=token, score_episodes=cfg.replay.sampling == "uncertainty",
                tempdir=f"{self.tempdir_prefix}-worker{i}")
            for i in range(run.actors)]
        # In the sweep trial's bundle for it, or on this node (checkpoints go to the run dir).
        here = bundle_strategy(0) or NodeAffinitySchedulingStrategy(
            ray.get_runtime_context().get_node_id(), soft=False)
        self.learner = RemoteLearner.options(
            num_cpus=run.learner_cpus, num_gpus=run.learner_gpus, scheduling_strategy=here).remote(
                config, str(self.dir), address, token=token, connect_timeout=600.0,
                threads=run.learner_threads or max(1, int(run.learner_cpus)))
        self.evaluator = RemoteEvaluator.options(num_cpus=0).remote(
            list(self.schedule.tasks), config, run.obs_mode, run.time_limit, self.action_dim,
            cfg.eval.episodes, cfg.seed, tempdir=f"{self.tempdir_prefix}-eval")
        # The phase is announced again at every start: a kill may have cut a boundary short.
        self.learner_done = None if run.lockstep else self.learner.run.remote(phase=self.phase)
        evals = complete_points(read_records(self.log.path), len(set(self.schedule.tasks)))
        self.next_eval = max(evals) + cfg.eval.every if evals else 0
        self.version, self.weights, self.weights_updates, self.pending_eval = 0, None, 0, None
        self.done = bool(evals) and max(evals) >= self.schedule.total_steps
        self.runs = {} if run.lockstep else {
            w.run.remote(run.chunk_steps): i for i, w in enumerate(self.workers)}
        self.poll, self.next_poll = None, 0.0  # the learner's status, asked every LEARNER_POLL_S
        self.status, self.latest_success, self.worker_state = {}, {}, [{} for _ in self.workers]
        if run.lockstep and self.env_steps:  # resumed: its learner's weights and update count
            self._take_status(self._learner_call(self.learner.status.remote()))
        self.collected: dict[str, list] = {}  # task -> [episodes, return sum, successes] since the last eval
        self.died_at: list[float | None] = [None for _ in self.workers]  # since the last finished call
        self.death_cause: dict[int, str] = {}  # each worker's latest failure
        self.log.write({"kind": "status", "env_step": self.env_steps,
                        "event": "resumed" if evals else "started", "code": code_version(),
                        "replay_address": address,
                        "replay_pid": self.server.pid if self.server else None,
                        "time": time.time()})

    def _start_replay(self, cluster: bool) -> str:
        address = self.settings["replay_address"]
        if address is None:
            cfg = self.config.replay
            flags = ["--capacity-steps", str(cfg.capacity_steps), "--admission", cfg.admission,
                     "--sampling", cfg.sampling, "--seed", str(self.config.seed),
                     *(["--host", "0.0.0.0"] if cluster else []),
                     *([] if cfg.fsync else ["--no-fsync"])]
            if self.config.algo in IMPALA_ALGOS:  # the fresh unrolls, each learned from once;
                # and CLEAR's replayed half waits for a first episode rather than failing
                flags += ["--table", f"{QUEUE_TABLE}:capacity_steps={self.config.impala.queue_steps},"
                                     "admission=fifo,sampling=queue", "--min-steps", "1"]
            token = {TOKEN_ENV: self.settings["token"]} if self.settings["token"] else {}
            (self.dir / "logs").mkdir(exist_ok=True)
            with open(self.dir / "logs" / "replay_server.log", "a") as err:  # token not in argv
                self.server = launch(self.dir / "replay", *flags, env=token, stderr=err,
                                     new_session=True)
            try:
                address = wait_listening(self.server, timeout=120)
            except (RuntimeError, TimeoutError) as e:
                raise RunError(f"{e} (log: {self.dir / 'logs' / 'replay_server.log'})") from None
            if cluster:  # reachable from the other nodes
                address = f"{ray.util.get_node_ip_address()}:{address.rsplit(':', 1)[1]}"
        self.replay = _probe(address, self.settings["token"], self.settings.get("replay_wait", REPLAY_WAIT_S))
        return address

    def _env_steps(self) -> int:
        """Env steps received; also notes the queue's backlog (IMPALA: the transitions of the
        unrolls not yet handed out)."""
        info = self.replay.info(table=env_step_table(self.config))
        self.backlog = (info["num_steps"] - info["num_episodes"], info["num_episodes"])
        return info["steps_received"] - info["episodes_received"]

    def stop(self, event: str = "stopped") -> None:
        """Stops every component, learner checkpoint and replay data first; resumable."""
        if self.log is None:
            return
        if hasattr(self, "learner"):
            self.learner.stop.remote()
            done = self.learner_done or self.learner.finish.remote()
            try:  # a learner still starting (waiting for episodes) has nothing to save
                ray.get(done, timeout=300 if self.status else 5)
            except (ray.exceptions.RayError, TimeoutError) as e:
                if self.status:
                    log.warning("learner did not stop cleanly: %s", cause(e))
            # Closed first: a killed worker leaves its environments' temp dirs (NLE's) behind.
            closing = [actor.close.remote() for actor in [*self.workers, self.evaluator]]
            try:
                ray.get(closing, timeout=10)
            except (ray.exceptions.RayError, TimeoutError) as e:
                log.warning("actors did not close cleanly: %s", cause(e))
            for actor in [*self.workers, self.evaluator, self.learner]:
                ray.kill(actor, no_restart=True)
            # What an actor killed mid-restart left; actors on other nodes clean theirs on
            # their next start (the same names).
            for path in Path(tempfile.gettempdir()).glob(f"{self.tempdir_prefix}-*"):
                shutil.rmtree(path, ignore_errors=True)
        if self.replay is not None:
            self._stop_replay(event)
        if self.server is not None and self.server.poll() is None:
            self.server.terminate()
            self.server.wait(60)
        if self._ray_started:
            ray.shutdown()
        self.log.close()
        self.log = None

    def _stop_replay(self, event: str) -> None:
        """The status record and a replay checkpoint; a replay server that is gone (the
        reason the run may be failing) costs the checkpoint, never the rest of `stop`."""
        try:
            env_step = self._env_steps()
        except grpc.RpcError as e:
            env_step = self.env_steps  # the last count the server gave
            log.warning("replay server unreachable while stopping: %s", e.code().name)
        self.log.write({"kind": "status", "env_step": env_step, "event": event, "time": time.time()})
        try:
            if self.server is not None and env_step is not None:
                self.replay.checkpoint()
        except grpc.RpcError as e:
            log.warning("replay checkpoint failed while stopping: %s", e.code().name)
        finally:
            self.replay.close()

    # ----- the loop

    def drive(self, should_stop=lambda: False, progress: bool = True) -> None:
        total = self.schedule.total_steps
        with tqdm(total=total, initial=min(self.env_steps, total), unit="step", smoothing=0.1,
                  mininterval=1.0, disable=not progress, dynamic_ncols=True) as bar:
            while not self.done and not should_stop():
                before = self.env_steps
                self._step()
                bar.update(min(self.env_steps, total) - min(before, total))
                bar.set_postfix_str(self._postfix(), refresh=False)

    def _step(self) -> None:
        if self.config.run.lockstep:
            self._round()
            return
        self.env_steps = self._env_steps()
        self._check_recovery()
        self._poll_learner()
        self._follow_schedule()
        self._evaluate()
        self._submit_runs()
        waiting = [*self.runs, self.learner_done, *([self.pending_eval[1]] if self.pending_eval else [])]
        ready, _ = ray.wait(waiting, num_returns=1, timeout=POLL_S)
        for ref in ready:
            if ref in self.runs:
                self._finish_run(ref)

    def _round(self) -> None:
        """Lockstep: each worker one chunk, in order; then the updates those steps earn;
        then an evaluation if a point was passed, waited for."""
        for i, worker in enumerate(self.workers):
            ref = worker.run.remote(self.config.run.chunk_steps)
            self.runs[ref] = i
            if not ray.wait([ref], timeout=self.config.run.worker_recovery_s)[0]:
                raise RunError(f"worker {i} did not finish a chunk in "
                               f"{self.config.run.worker_recovery_s:g} s (run.worker_recovery_s)")
            self._finish_run(ref)
        self.env_steps = self._env_steps()
        self._follow_schedule()
        cfg = self.config
        if cfg.algo in IMPALA_ALGOS:  # every whole batch of fresh unrolls the queue holds
            earned = self.status.get("updates", 0) + self.backlog[1] // fresh_unrolls(cfg)
        else:
            earned = int(max(0, self.env_steps - cfg.replay.prefill) * cfg.train_ratio
                         // (cfg.batch_size * cfg.batch_length))
        # Nothing earned yet: the learner may still be waiting for a first episode.
        if earned > self.status.get("updates", 0):
            self._take_status(self._learner_call(self.learner.train.remote(
                earned, self.env_steps, self.phase)))
        self._evaluate()
        while self.pending_eval:  # one per point this round passed
            ray.wait([self.pending_eval[1]])
            self._evaluate()

    def _learner_call(self, ref) -> dict:
        """Lockstep: the learner's status from `ref`, its train records logged."""
        try:
            status = ray.get(ref)
        except ray.exceptions.RayError as e:
            raise self._learner_stopped(e) from None
        for record in status.pop("records", []):
            self._log_train(record)
        return status

    def _learner_stopped(self, error: ray.exceptions.RayError) -> RunError:
        """The one-line error; the learner's traceback (its last MAX_TRACEBACK characters) goes
        to logs/learner.log."""
        path = self.dir / "logs" / "learner.log"
        text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", str(error))[-MAX_TRACEBACK:]  # Ray's colours
        try:
            path.parent.mkdir(exist_ok=True)
            with open(path, "a", encoding="utf-8", errors="backslashreplace") as f:
                f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} the learner stopped:\n{text}\n")
        except OSError as e:
            log.warning("cannot write %s: %s", path, e)
            return RunError(f"the learner stopped: {cause(error)}")
        return RunError(f"the learner stopped: {cause(error)} (traceback: {path})")

    def _log_train(self, record: dict) -> None:
        self.log.write({**record, "kind": "train", "env_step": self.env_steps, "time": time.time()})

    def _take_status(self, status: dict) -> None:
        """Newer weights to every worker."""
        version, weights, updates = status["weights"]
        if version > self.version:
            self.version, self.weights, self.weights_updates = version, weights, updates
            for worker in self.workers:
                worker.set_weights.remote(version, weights)
        self.status = status

    def _poll_learner(self) -> None:
        """Newer weights to every worker and train records, from one status call at a time
        (asking more often would only take the learner's time)."""
        if _ready(self.learner_done):
            try:
                ray.get(self.learner_done)
            except ray.exceptions.RayError as e:
                raise self._learner_stopped(e) from None
            raise RunError("the learner stopped: it returned early")
        if self.poll is not None and _ready(self.poll):
            status = ray.get(self.poll)
            self.poll = None
            for record in status.pop("records"):  # every one since the last poll
                self._log_train(record)
            self._take_status(status)
        if self.poll is None and time.monotonic() >= self.next_poll:
            self.poll = self.learner.status.remote()
            self.next_poll = time.monotonic() + LEARNER_POLL_S

    def _follow_schedule(self) -> None:
        phase = self.schedule.phase_at(self.env_steps)
        if phase != self.phase:
            self.phase, task = phase, self.schedule.phases[phase][0]
            for worker in self.workers:
                worker.set_task.remote(task)
            if not self.config.run.lockstep:  # lockstep: told with the next updates
                self.learner.task_boundary.remote(phase)
            self.log.write({"kind": "phase", "env_step": self.env_steps, "task": task, "phase": phase})

    def _evaluate(self) -> None:
        total = self.schedule.total_steps
        if self.pending_eval and _ready(self.pending_eval[1]):
            point, ref, groups, launched, actors = self.pending_eval
            self.pending_eval = None
            try:
                results = ray.get(ref)
            except ray.exceptions.RayError as e:
                raise RunError(f"the evaluator failed: {cause(e)}") from None
            records = [{"kind": "replay", "env_step": point, "steps_by_task": groups},
                       {"kind": "actors", "env_step": point, **actors}]
            for task, (episodes, total_return, successes) in self.collected.items():
                records.append({"kind": "collect", "env_step": point, "task": task,
                                "episodes": episodes, "return": total_return / episodes,
                                "success": successes / episodes})
            records += [{"kind": "eval", "env_step": point, **record, **launched}
                        for record in results]
            self.log.write_all(records)  # a point is logged whole or not at all
            self.collected = {}
            for record in results:
                self.latest_success[record["task"]] = record["success"]
            if point >= total:
                self.done = True
        point = min(self.next_eval, total)
        # Not before the learner's first status: after a resume, a point already due would
        # otherwise be evaluated with the fresh evaluator's untrained policy (lockstep asks
        # for it at a resume's start, so a fresh run's first points are the untrained policy's).
        ready = self.status or self.config.run.lockstep
        if self.pending_eval is None and ready and self.env_steps >= point and not self.done:
            groups = self.replay.info(group_by="task")["steps_by_group"]
            # The actors as they are at the point, not when the evaluation ends (by then a
            # worker may have taken newer weights).
            actors = {key: [w.get(key) for w in self.worker_state]
                      for key in ("version", "task", "pid")}
            # env_step is the nominal point; what the run had reached, and the weights' age,
            # show the lag.
            launched = {"policy_version": self.version, "updates": self.weights_updates,
                        "actual_env_step": self.env_steps}
            self.pending_eval = (point, self.evaluator.evaluate.remote(self.weights), groups,
                                 launched, actors)
            self.next_eval = (point // self.config.eval.every + 1) * self.config.eval.every
            if point >= total:
                self.next_eval = total + 1  # only the final one is left

    def _submit_runs(self) -> None:
        cfg = self.config
        learned = cfg.replay.prefill + self.status.get("replayed_steps", 0) / cfg.train_ratio
        if cfg.algo in IMPALA_ALGOS:  # what left the queue, learned or lost (a stop's prefetch)
            learned = self.env_steps - self.backlog[0]
        # Not past the current phase's end: the driver switches task before more runs start,
        # so a phase overshoots by at most one run per worker and the episodes then unfinished.
        limit = min(self.schedule.phases[self.phase][2], learned + cfg.run.max_lead)
        if self.pending_eval:  # do not pass the next evaluation point while one runs
            limit = min(limit, self.next_eval)
        busy = set(self.runs.values())
        if self.env_steps < limit:
            for i, worker in enumerate(self.workers):
                if i not in busy:
                    self.runs[worker.run.remote(cfg.run.chunk_steps)] = i

    def _check_recovery(self) -> None:
        """A worker dead for run.worker_recovery_s without finishing a call fails the run, also
        when its calls neither fail nor return (a restart that hangs)."""
        limit = self.config.run.worker_recovery_s
        for i, died in enumerate(self.died_at):
            if died is not None and time.monotonic() - died > limit:
                raise RunError(f"worker {i} died and has not finished a call in the {limit:g} s "
                               f"since (run.worker_recovery_s): {self.death_cause[i]}")

    def _finish_run(self, ref) -> None:
        i = self.runs.pop(ref)
        try:
            self.worker_state[i] = state = ray.get(ref)
        except ray.exceptions.RayActorError as e:  # Ray restarts it
            # Calls made while Ray restarts it fail too: the first failure starts the clock.
            self.death_cause[i] = cause(e)
            if self.died_at[i] is None:
                self.died_at[i] = time.monotonic()
                log.warning("worker %d died (%s); Ray restarts it", i, cause(e))
                self.log.write({"kind": "status", "env_step": self.env_steps,
                                "event": "worker_died", "worker": i})
            self._check_recovery()
            # Queued before its next run call: the restarted actor starts on the current task
            # with the current weights (both calls are idempotent).
            if self.weights is not None:
                self.workers[i].set_weights.remote(self.version, self.weights)
            self.workers[i].set_task.remote(self.schedule.phases[self.phase][0])
            return
        except ray.exceptions.RayTaskError as e:
            raise RunError(f"worker {i} failed: {cause(e)}") from None
        for task, counts in state["finished"].items():
            total = self.collected.setdefault(task, [0, 0.0, 0])
            for k, value in enumerate(counts):
                total[k] += value
        if self.died_at[i] is not None:
            self.died_at[i] = None
            self.log.write({"kind": "status", "env_step": self.env_steps,
                            "event": "worker_restarted", "worker": i,
                            "pid": self.worker_state[i]["pid"]})

    def _postfix(self) -> str:
        task = self.schedule.phases[self.phase][0].removeprefix("MiniGrid-").removeprefix("MiniHack-")
        rate = self.status.get("last_metrics", {}).get("updates_per_s", 0.0)
        success = " ".join(f"{s:.2f}" for s in self.latest_success.values())
        return (f"task {task} | updates {self.status.get('updates', 0)} ({rate:.1f}/s) "
                f"| success [{success}]")


def code_version() -> str | None:
    """The commit this code is (`git describe --always --dirty`: "-dirty" when the tree has
    changes), or None outside a git checkout; each start and resume records it."""
    try:
        done = subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), "describe",
                               "--always", "--dirty", "--abbrev=12"],
                              capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() or None if done.returncode == 0 else None


def complete_points(records: list[dict], tasks: int) -> list[int]:
    """The evaluation points with a record for every task (one torn by a crash is redone)."""
    per_point: dict[int, set] = {}
    for r in records:
        if r["kind"] == "eval":
            per_point.setdefault(r["env_step"], set()).add(r["task"])
    return [point for point, done in per_point.items() if len(done) == tasks]


def run_config(run_dir: Path) -> Config:
    """The config snapshot a run dir holds (config.yaml); ValueError naming the file if it is
    not one this version can continue."""
    path = Path(run_dir) / "config.yaml"
    try:
        return from_snapshot(yaml.safe_load(path.read_text()))
    except (yaml.YAMLError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path}: {first}") from None


def trial_bundles(config: Config) -> list[dict]:
    """A sweep trial's placement-group bundles: 0 the learner's, 1 + i worker i's (none when
    workers ask for no CPU). Each actor is put in its own bundle (`bundle_strategy`): left to choose,
    Ray may pack both 0.5-CPU workers into the learner's 1-CPU bundle, and the learner then
    waits forever for a bundle it fits in."""
    run = config.run
    learner = {"CPU": run.learner_cpus, **({"GPU": run.learner_gpus} if run.learner_gpus else {})}
    return [learner] + [{"CPU": run.actor_cpus}] * run.actors if run.actor_cpus else [learner]


def bundle_strategy(index: int) -> PlacementGroupSchedulingStrategy | None:
    """Bundle `index` (-1: any) of the placement group this run is in; None outside one."""
    group = ray.util.get_current_placement_group()
    return None if group is None else PlacementGroupSchedulingStrategy(
        group, placement_group_bundle_index=index)


def _probe(address: str, token: str | None, wait: float = REPLAY_WAIT_S) -> ReplayClient:
    client = ReplayClient(address, token=token)
    try:
        client.wait_ready(wait)
    except TimeoutError:
        client.close()
        raise ConnectionError(f"--replay-address: replay server at {address} unreachable "
                              f"(waited {wait:g} s, --replay-wait)") from None
    return client


def _ready(ref) -> bool:
    return bool(ray.wait([ref], timeout=0)[0])


def cause(error: Exception) -> str:
    """The innermost message of a Ray error, without the remote traceback."""
    cause = getattr(error, "cause", None)
    if isinstance(cause, BaseException):  # one line: a cause Ray could not pickle carries a
        lines = str(cause).strip().splitlines()  # traceback after its first line
        return f"{type(cause).__name__}: {lines[0] if lines else ''}"
    return str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__


def start_ray(ray_address: str | None, num_cpus: int | None, tries: int = 3) -> None:
    """Joins `ray_address`, or starts a local Ray of its own ("local": never one that `ray start`
    left running here); a local start is retried, as its GCS sometimes misses its start-up
    deadline on a busy machine ("timed out during startup")."""
    for attempt in range(1 if ray_address else tries):
        try:
            ray.init(address=ray_address or "local", num_cpus=None if ray_address else num_cpus,
                     include_dashboard=False, log_to_driver=False)
            return
        except Exception as e:  # Ray raises plain Exception / ConnectionError here
            error = e
            ray.shutdown()
    raise RunError(f"Ray did not start{f' at {ray_address}' if ray_address else ''}: "
                   f"{error}") from None
