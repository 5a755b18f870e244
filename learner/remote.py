"""The Learner as a Ray actor: trains in one thread while other calls are served beside it.

    learner = RemoteLearner.options(num_cpus=1).remote(config.to_dict(), run_dir, address)
    done = learner.run.remote()                      # returns when stopped
    status = ray.get(learner.status.remote())        # counters, last metrics, weights
    version, weights, updates = status["weights"]    # weights: an ObjectRef
    learner.stop.remote()

Each published version is put into the object store once; actors receive it by reference, so
a broadcast to A actors is one copy out of the learner.
"""

import ray
import torch

from learner.config import Config
from learner.learner import Learner


class LearnerActor:
    def __init__(self, config: dict, run_dir: str, replay_address: str, token: str | None = None,
                 connect_timeout: float = 60.0, threads: int = 1):
        torch.set_num_threads(threads)
        self._latest: tuple[int, ray.ObjectRef | None, int] = (0, None, 0)
        self._stopping = False
        self.learner = Learner(Config(config), run_dir, replay_address, token=token,
                               publisher=self._publish, connect_timeout=connect_timeout)

    def _publish(self, version: int, state: dict[str, torch.Tensor], updates: int) -> None:
        self._latest = (version, ray.put(state), updates)  # one assignment: readers see it whole

    def run(self, max_updates: int | None = None, phase: int = 0) -> dict:
        """Trains until stopped, in task `phase` (the L2 baseline's boundaries)."""
        self.learner.task_boundary(phase)
        last = self.learner.run(max_updates, should_stop=lambda: self._stopping)
        self.learner.close()
        return last

    def train(self, until: int, env_steps: int, phase: int) -> dict:
        """Lockstep: the updates that bring the count to `until` (Learner.train; none if it
        is there already, e.g. resumed past it); the status after them, with the train
        records they logged as `records`."""
        records = self.learner.train(until - self.learner.counters["updates"], env_steps, phase)
        return {**self.status(), "records": records}

    def finish(self) -> None:
        """Lockstep's end of `run`: a checkpoint, and the replay connection closed."""
        self.learner.save_checkpoint()
        self.learner.close()

    def status(self) -> dict:
        """Counters, the last logged metrics, `records` (every train record logged since the
        last call) and `weights`: [version, ObjectRef of the acting weights, the update count
        they were published at] (0, None, 0 before the first)."""
        return {**self.learner.counters, "last_metrics": self.learner.last_metrics,
                "records": self.learner.take_records(),
                "weights": list(self._latest)}

    def task_boundary(self, phase: int) -> None:
        self.learner.task_boundary(phase)

    def stop(self) -> None:
        """Ends `run` after the current update (it saves a checkpoint first)."""
        self._stopping = True


RemoteLearner = ray.remote(max_concurrency=4)(LearnerActor)
