"""A sampled batch: which rows it holds, read on demand from the episode files."""

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from replay_server.errors import ResourceExhausted
from replay_server.storage import episode_layout, read_rows
from replay_server.tensors import VALID_FIELD, Signature


def batch_specs(signature: Signature, length: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Each sampled field's dtype and [L, ...] shape, `valid` included."""
    specs = {n: (s.dtype, (length, *s.shape)) for n, s in signature.items()}
    return {**specs, VALID_FIELD: ("bool", (length,))}


class Budget:
    """A count shared by every table of a server (open episode files, cached bytes)."""

    def __init__(self, limit: int, flag: str):
        if limit < 0:
            raise ValueError(f"{flag.lstrip('-').replace('-', '_')}: must be >= 0, got {limit}")
        self.limit, self.held, self.flag = limit, 0, flag
        self._lock = threading.Lock()

    def try_take(self, count: int) -> bool:
        with self._lock:
            if self.held + count > self.limit:
                return False
            self.held += count
            return True

    def give_back(self, count: int) -> None:
        with self._lock:
            self.held -= count


class FileBudget(Budget):
    """The episode files batches in flight may hold open."""

    def __init__(self, limit: int = 4096):
        if limit <= 0:
            raise ValueError(f"max_sample_files: must be > 0, got {limit}")
        super().__init__(limit, "--max-sample-files")

    def take(self, count: int) -> None:
        if not self.try_take(count):
            raise ResourceExhausted(f"batch_size: batches in flight hold {self.held} episode "
                                    f"files; {count} more would pass {self.limit} "
                                    "(--max-sample-files)")


def cache_budget(megabytes: float = 256.0) -> Budget:
    """Bytes of stored episodes also held in memory, so sampling them reads no file."""
    return Budget(int(megabytes * 2**20), "--cache-mb")


@dataclass
class SampledRows:
    """The sequences of one batch, read on demand straight into the caller's memory."""

    signature: Signature
    length: int
    ids: list[int]  # per row: the episode's id
    # per row: an fd (rows of one episode share it) or the episode's arrays held in memory
    sources: list[int | dict[str, np.ndarray]]
    starts: list[int]
    steps: list[int]
    release: Callable[[], None]

    def specs(self) -> dict[str, tuple[str, tuple[int, ...]]]:
        return batch_specs(self.signature, self.length)

    def read(self, first: int, out: dict[str, np.ndarray]) -> None:
        """Fills out[name][i] ([L, ...]) with row first + i; zero padding past an episode's end."""
        valid = out[VALID_FIELD]
        for i in range(len(valid)):
            row = first + i
            start, source = self.starts[row], self.sources[row]
            n = min(self.length, self.steps[row] - start)
            if isinstance(source, dict):
                for name in self.signature:
                    out[name][i, :n] = source[name][start:start + n]
            else:
                read_rows(source, episode_layout(self.signature, self.steps[row]), start,
                          {name: out[name][i, :n] for name in self.signature})
            if n < self.length:
                for name in self.signature:
                    out[name][i, n:] = 0
            valid[i, :n] = True
            valid[i, n:] = False

    def arrays(self) -> dict[str, np.ndarray]:
        """The whole batch as new arrays [B, L, ...]."""
        out = {n: np.empty((len(self.ids), *shape), dtype) for n, (dtype, shape) in self.specs().items()}
        self.read(0, out)
        return out

    def close(self) -> None:
        """Closes the batch's files (idempotent)."""
        if self.sources:
            self.sources = []
            self.release()
