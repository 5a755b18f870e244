"""One InsertEpisodes call: its episodes validated and written to incoming/ until commit.

What a stream may stage is bounded, so a client cannot fill the disk before
admission: `stage_factor` x the buffer's capacity in bytes plus one episode per
stream, twice that over all open streams (ReplayBuffer.reserve_staging).
"""

import functools
import threading
import uuid
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from replay_server.embedding import EpisodeEmbedder
from replay_server.errors import InvalidArgument, ResourceExhausted, Unavailable, disk_error
from replay_server.index import Entry
from replay_server.storage import episode_layout, remove_quietly, write_episode
from replay_server.tensors import Signature, check_episode, check_metadata, signature_of

if TYPE_CHECKING:
    from replay_server.buffer import Committed, ReplayBuffer

MAX_INSERT_ID_BYTES = 128
_READERS = {"coverage_field": "coverage admission embeds", "reward_field": "reward sampling sums"}


@dataclass(eq=False)
class StagedEpisode:
    path: Path
    entry: Entry  # id assigned at commit
    nbytes: int
    # A copy for the buffer's cache, its bytes taken from the cache budget while it has room
    # (so staged copies count against --cache-mb too); None once the buffer owns it.
    arrays: dict[str, np.ndarray] | None
    where: str  # its name in the stream, for errors found at commit
    synced: futures.Future | None  # the file's fdatasync (durable tables), under way


class InsertStream:
    """Use from one request at a time; `discard` may come from another thread and waits for a
    commit in progress (after a successful commit there is nothing left to discard)."""

    def __init__(self, buffer: "ReplayBuffer"):
        self.buffer = buffer
        self.signature = buffer.signature
        self.staged: list[StagedEpisode] = []
        self.insert_id = ""
        self.duplicate_of: "Committed | None" = None  # latched on the stream's first check
        self.staged_bytes = 0
        self.closed = False  # discarded: a late `add` (a cancelled call's) stages nothing
        # Set by `discard` before it waits for the lock, which an `add` loop over a long
        # request would otherwise keep taking: its next add stops at once.
        self.abandoned = False
        self._lock = threading.Lock()

    def set_insert_id(self, insert_id: str) -> None:
        if len(insert_id.encode()) > MAX_INSERT_ID_BYTES:
            raise InvalidArgument(f"insert_id: {len(insert_id.encode())} bytes, at most "
                                  f"{MAX_INSERT_ID_BYTES}")
        if self.insert_id and insert_id != self.insert_id:
            raise InvalidArgument(f"insert_id: {insert_id!r} differs from the stream's first "
                                  f"{self.insert_id!r}")
        if not self.insert_id:
            self.duplicate_of = self.buffer.duplicate_of(insert_id)
        self.insert_id = insert_id

    def add(self, fields: dict[str, np.ndarray], metadata: dict[str, str], score: float,
            where: str) -> None:
        config = self.buffer.config
        check_metadata(metadata, where, config.max_metadata_keys, config.max_metadata_bytes)
        steps = check_episode(fields, self.signature, where, config.allow_nonfinite)
        if steps > config.capacity_steps:
            raise InvalidArgument(f"{where}: T = {steps} exceeds capacity_steps "
                                  f"{config.capacity_steps}, so it could never be stored")
        if not np.isfinite(score) or (config.sampling == "uncertainty" and score < 0):
            raise InvalidArgument(f"{where}.score: must be finite"
                                  + (" and >= 0 for uncertainty sampling"
                                     if config.sampling == "uncertainty" else "")
                                  + f", got {score}")
        signature = self.signature or signature_of(fields)
        self._check_fields_read(signature)
        ret = _episode_return(fields[config.reward_field], config.reward_field, where) \
            if config.sampling == "reward" else 0.0
        layout = episode_layout(signature, steps)
        self._check_stream_bytes(signature, layout.size, where)
        embedder = _embedder(signature[config.coverage_field].shape, config.seed) \
            if config.admission == "coverage" else None
        entry = Entry(id=-1, steps=steps, metadata=dict(metadata), score=float(score), ret=ret,
                      embedding=embedder(fields[config.coverage_field]) if embedder else None)
        path = self.buffer.dir.incoming / f"{uuid.uuid4().hex}.tmp"
        with self._lock:
            if self.closed or self.abandoned:
                raise Unavailable("insert stream: already ended (cancelled or failed)")
            self.buffer.reserve_staging(layout.size, signature, where)
            # `closed`, not `abandoned`: a discard that comes while a commit is under way
            # waits for it, and that commit's files must still be synced.
            sync = functools.partial(self.buffer.syncer.sync_and_close,
                                     discarded=lambda: self.closed) if config.fsync else None
            try:
                synced = write_episode(path, fields, signature, layout, sync)
            except BaseException as e:
                self.buffer.release_staging(layout.size)
                if isinstance(e, OSError):
                    raise disk_error(f"{where}: staging", e) from e
                raise
            self.signature = signature
            arrays = {name: np.array(a) for name, a in fields.items()} \
                if self.buffer.cache.try_take(layout.size) else None
            self.staged.append(StagedEpisode(path, entry, layout.size, arrays, where, synced))
            self.staged_bytes += layout.size

    def _check_fields_read(self, signature: Signature) -> None:
        for name, option in self.buffer.config.fields_read().items():
            if name not in signature:
                raise InvalidArgument(f"fields: {_READERS[option]} field {name!r} "
                                      f"(--{option.replace('_', '-')}), which the episodes lack")

    def _check_stream_bytes(self, signature: Signature, nbytes: int, where: str) -> None:
        limit = self.buffer.config.stage_factor * self.buffer.capacity_bytes(signature)
        if self.staged_bytes > limit:
            raise ResourceExhausted(
                f"{where}: the stream has staged {self.staged_bytes} bytes, over {limit:.0f} "
                "(--stage-factor x the buffer's capacity in bytes); send fewer episodes per call")

    def commit(self) -> "Committed":
        """See ReplayBuffer.commit; the staged files are moved in or removed either way."""
        with self._lock:
            try:
                if self.closed:
                    raise Unavailable("insert stream: already ended (cancelled or failed)")
                if self.duplicate_of:  # decided once per stream, even if it leaves the window
                    return self.duplicate_of
                self._wait_synced()
                return self.buffer.commit(self)
            finally:
                self._discard_locked()

    def _wait_synced(self) -> None:
        for item in self.staged:
            try:
                if item.synced is not None:
                    item.synced.result()
            except OSError as e:
                raise disk_error(f"{item.where}: staging", e) from e

    def discard(self) -> None:
        self.abandoned = True
        with self._lock:
            self._discard_locked()

    def _discard_locked(self) -> None:
        self.closed = True
        for item in self.staged:
            remove_quietly(item.path)  # after a commit: already moved, nothing to remove
            if item.arrays is not None:
                self.buffer.cache.give_back(item.nbytes)
                item.arrays = None
        self.buffer.release_staging(self.staged_bytes)
        self.staged.clear()
        self.staged_bytes = 0


def _episode_return(reward: np.ndarray, reward_field: str, where: str) -> float:
    with np.errstate(over="ignore", invalid="ignore"):
        ret = float(np.sum(reward, dtype=np.float64))
    if not np.isfinite(ret):
        raise InvalidArgument(f"{where}.fields['{reward_field}']: the episode's return "
                              f"is {ret} (a sum beyond float64)")
    return ret


@functools.lru_cache(maxsize=8)
def _embedder(shape: tuple[int, ...], seed: int) -> EpisodeEmbedder:
    return EpisodeEmbedder(shape, seed)
