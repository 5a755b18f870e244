"""A sampled batch: which rows it holds, read on demand from the episode files."""

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from replay_server.errors import ResourceExhausted
from replay_server.storage import EpisodeLayout, read_rows
from replay_server.tensors import VALID_FIELD, Signature


def batch_specs(signature: Signature, length: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Each sampled field's dtype and [L, ...] shape, `valid` included."""
    specs = {n: (s.dtype, (length, *s.shape)) for n, s in signature.items()}
    return {**specs, VALID_FIELD: ("bool", (length,))}


class FileBudget:
    """The episode files batches in flight may hold open, over every table of a server."""

    def __init__(self, limit: int = 4096):
        if limit <= 0:
            raise ValueError(f"max_sample_files: must be > 0, got {limit}")
        self.limit, self.held = limit, 0
        self._lock = threading.Lock()

    def take(self, count: int) -> None:
        with self._lock:
            if self.held + count > self.limit:
                raise ResourceExhausted(f"batch_size: batches in flight hold {self.held} episode "
                                        f"files; {count} more would pass {self.limit} "
                                        "(--max-sample-files)")
            self.held += count

    def give_back(self, count: int) -> None:
        with self._lock:
            self.held -= count


@dataclass
class SampledRows:
    """The sequences of one batch, read on demand straight into the caller's memory."""

    signature: Signature
    length: int
    ids: list[int]  # per row: the episode's id
    fds: list[int]  # per row (rows of one episode share an fd)
    layouts: list[EpisodeLayout]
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
            n = min(self.length, self.steps[row] - self.starts[row])
            read_rows(self.fds[row], self.layouts[row], self.starts[row],
                      {name: out[name][i, :n] for name in self.signature})
            if n < self.length:
                for name in self.signature:
                    out[name][i, n:] = 0
            valid[i, :n] = True
            valid[i, n:] = False

    def arrays(self) -> dict[str, np.ndarray]:
        """The whole batch as new arrays [B, L, ...]."""
        out = {n: np.empty((len(self.fds), *shape), dtype) for n, (dtype, shape) in self.specs().items()}
        self.read(0, out)
        return out

    def close(self) -> None:
        """Closes the batch's files (idempotent)."""
        if self.fds:
            self.fds = []
            self.release()
