"""The replay buffer: admission, sampling and rate limiting over a durable data dir.

Inserts arrive as streams (`InsertStream`): each episode is validated and
written to incoming/ as it arrives, outside the lock; `commit` then runs the
admission rule over the stream's episodes, moves the survivors into
episodes/, and syncs one journal record before it returns. Validation
happens before anything shared changes, so a rejected stream stores nothing.
"""

import functools
import json
import logging
import os
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from replay_server.admission import ADMISSIONS
from replay_server.embedding import EpisodeEmbedder
from replay_server.errors import (DeadlineExceeded, FailedPrecondition, InvalidArgument,
                                   ResourceExhausted, Unavailable)
from replay_server.index import Entry, Index
from replay_server.rate_limiter import RateLimiter
from replay_server.sampling import SAMPLINGS, Catalog, start_positions
from replay_server.storage import (DataDir, EpisodeLayout, Journal, episode_file_ok, fsync_dir,
                                   read_rows, signature_from_json, signature_json, write_episode,
                                   write_json_atomic)
from replay_server.tensors import VALID_FIELD, Signature, check_episode, signature_of

log = logging.getLogger("replay_server")

# What the stored state depends on: a data dir refuses to reopen with other values.
PERSISTENT = ("capacity_steps", "admission", "seed", "coverage_field")


@dataclass(frozen=True)
class BufferConfig:
    capacity_steps: int
    admission: str = "fifo"
    sampling: str = "uniform"
    seed: int = 0
    recent_fraction: float = 0.5
    reward_temperature: float = 1.0
    reward_field: str = "reward"
    coverage_field: str = "obs"
    samples_per_insert: float = 0.0
    min_steps: int = 0
    fsync: bool = True
    allow_nonfinite: bool = False
    snapshot_every: int = 1000  # journal records between automatic snapshots
    signature: Signature | None = field(default=None, compare=False)

    def __post_init__(self):
        checks = {
            "capacity_steps": self.capacity_steps > 0,
            "admission": self.admission in ADMISSIONS,
            "sampling": self.sampling in SAMPLINGS,
            "recent_fraction": 0.0 <= self.recent_fraction <= 1.0,
            "reward_temperature": self.reward_temperature > 0,
            "samples_per_insert": self.samples_per_insert >= 0,
            "min_steps": 0 <= self.min_steps <= self.capacity_steps,
            "snapshot_every": self.snapshot_every > 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"{name}: invalid value {getattr(self, name)!r}"
                                 + _CHOICES.get(name, ""))
        if self.signature is not None:
            if VALID_FIELD in self.signature:
                raise ValueError(f"field: the name {VALID_FIELD!r} is reserved for the padding "
                                 "mask of sampled batches")
            for name, option in self.fields_read().items():
                if name not in self.signature:
                    raise ValueError(f"{option}: field {name!r} is not in the signature "
                                     f"{sorted(self.signature)}")

    def fields_read(self) -> dict[str, str]:
        """{field: the option naming it} for the fields admission and sampling read."""
        return {**({self.coverage_field: "coverage_field"} if self.admission == "coverage" else {}),
                **({self.reward_field: "reward_field"} if self.sampling == "reward" else {})}

    def selector(self):
        options = {"recent": {"fraction": self.recent_fraction},
                   "reward": {"temperature": self.reward_temperature}}
        return SAMPLINGS[self.sampling](**options.get(self.sampling, {}))


_READERS = {"coverage_field": "coverage admission embeds", "reward_field": "reward sampling sums"}
_CHOICES = {"admission": f"; choose from {sorted(ADMISSIONS)}",
            "sampling": f"; choose from {sorted(SAMPLINGS)}",
            "min_steps": "; must be between 0 and capacity_steps"}


@dataclass(eq=False)
class StagedEpisode:
    path: Path
    entry: Entry  # id assigned at commit


class ReplayBuffer:
    def __init__(self, config: BufferConfig, data_dir: str | Path):
        self.config = config
        self.dir = DataDir(data_dir)
        self._check_persistent_config()
        self.lock = threading.Condition()
        self.limiter = RateLimiter(config.samples_per_insert, config.min_steps)
        self.selector = config.selector()
        self.admission = ADMISSIONS[config.admission](config.capacity_steps, config.seed)
        self.index = Index()
        self.signature: Signature | None = config.signature
        self.counters = Counter(next_id=0, episodes_received=0, steps_received=0,
                                steps_sampled=0, batches_sampled=0)
        self.closing = False
        self._draw_cache: tuple[int, Catalog, Callable] | None = None
        self._checkpoint_lock = threading.Lock()
        self._journal_seq = self._restore()
        self.journal = Journal(self.dir.journal_path(self._journal_seq))

    # ----- start-up

    def _check_persistent_config(self) -> None:
        mine = {k: getattr(self.config, k) for k in PERSISTENT}
        if self.dir.config_path.exists():
            stored = json.loads(self.dir.config_path.read_text())
            for key, value in mine.items():
                if stored[key] != value:
                    raise ValueError(f"{key}: {value!r} does not match {stored[key]!r}, which the "
                                     f"data dir {self.dir.root} was created with")
        else:
            write_json_atomic(self.dir.config_path, mine)

    def _restore(self) -> int:
        snapshot, records, seq = self.dir.load()
        for state in ([snapshot] if snapshot else []) + records:
            self._apply(state)
        for entry in list(self.index.entries.values()):
            if not episode_file_ok(self.dir.episode_path(entry.id), self._layout(entry.steps)):
                log.warning("episode %d: file missing or incomplete, dropped", entry.id)
                self.index.remove(entry.id)
        self.admission.rebuild(self.index)  # after the drops: a dropped id must not be a victim
        self.dir.drop_unreferenced(set(self.index.entries))
        if snapshot or records:
            log.info("restored %d episodes (%d steps) from %s", len(self.index),
                     self.index.num_steps, self.dir.root)
        return seq

    def _apply(self, record: dict) -> None:
        """Applies a snapshot or journal record; the same code restores both."""
        if record.get("signature") is not None:
            restored = signature_from_json(record["signature"])
            if self.signature is not None and restored != self.signature:
                raise ValueError(f"field: the signature differs from the data dir's "
                                 f"{signature_json(restored)}")
            self.signature = restored
        for data in record.get("entries", []):
            self.index.add(Entry.from_json(data))
        for episode_id in record.get("evicted", []):
            self.index.remove(episode_id)
        for key, value in record["counters"].items():
            self.counters[key] = value
        self.admission.load_state(record["admission"])

    # ----- insert

    def insert_stream(self) -> "InsertStream":
        if self.closing:
            raise Unavailable("the server is shutting down and takes no new inserts")
        return InsertStream(self)

    def _check_fields_read(self, signature: Signature) -> None:
        for name, option in self.config.fields_read().items():
            if name not in signature:
                raise InvalidArgument(f"fields: {_READERS[option]} field {name!r} "
                                      f"(--{option.replace('_', '-')}), which the episodes lack")

    def _embedder(self, signature: Signature) -> EpisodeEmbedder | None:
        if self.config.admission != "coverage":
            return None
        return _embedder(signature[self.config.coverage_field].shape, self.config.seed)

    def _commit(self, staged: list[StagedEpisode], signature: Signature) -> int:
        with self.lock:
            if self.signature is not None and signature != self.signature:
                raise InvalidArgument("fields: another stream fixed a different signature first: "
                                      f"{signature_json(self.signature)}")
            first_new_id = self.counters["next_id"]
            evicted = []
            for item in staged:
                item.entry.id = self.counters["next_id"]
                self.counters.update(next_id=1, episodes_received=1, steps_received=item.entry.steps)
                evicted += self.admission.offer(item.entry, self.index)
            kept = [s for s in staged if s.entry.id in self.index.entries]
            dropped = [s for s in staged if s.entry.id not in self.index.entries]
            for item in kept:
                os.rename(item.path, self.dir.episode_path(item.entry.id))
            if kept and self.config.fsync:
                fsync_dir(self.dir.episodes)
            self.signature = signature
            self.journal.append({
                "signature": signature_json(signature),
                "entries": [s.entry.to_json() for s in kept],
                "evicted": [i for i in evicted if i < first_new_id],
                "counters": dict(self.counters),
                "admission": self.admission.state(),
            }, fsync=self.config.fsync)
            for episode_id in evicted:
                if episode_id < first_new_id:  # the stream's own evicted ones are in incoming/
                    self.dir.episode_path(episode_id).unlink()
            self.lock.notify_all()
            snapshot_due = self.journal.num_records >= self.config.snapshot_every
        for item in dropped:
            item.path.unlink()
        if snapshot_due:
            self.checkpoint()
        return len(kept)

    # ----- sample

    def sample(self, batch_size: int, length: int, rng: np.random.Generator,
               deadline: float | None = None, is_active: Callable[[], bool] = lambda: True,
               max_sequence_bytes: int | None = None) -> "SampledRows":
        """Chooses one batch's sequences; read them with the returned `SampledRows`."""
        if batch_size <= 0:
            raise InvalidArgument(f"batch_size: must be positive, got {batch_size}")
        if length <= 0:
            raise InvalidArgument(f"sequence_length: must be positive, got {length}")
        with self.lock:
            if self.closing:
                raise Unavailable("the server is shutting down")
            self._check_fits(length, max_sequence_bytes)
            self._wait_until_allowed(deadline, is_active)
            self._check_fits(length, max_sequence_bytes)  # a wait on an empty buffer had no signature
            catalog, draw = self._draw()
            positions = draw(rng, batch_size)
            ids, steps = catalog.ids[positions], catalog.steps[positions]
            # Opened under the lock: an eviction may unlink the file, but an open fd still reads.
            fds = [os.open(self.dir.episode_path(i), os.O_RDONLY) for i in ids]
            self.counters.update(steps_sampled=batch_size * length, batches_sampled=1)
        starts = start_positions(rng, steps, length)
        layouts = [self._layout(int(n)) for n in steps]
        return SampledRows(self.signature, length, fds, layouts, starts.tolist(), steps.tolist())

    def _check_fits(self, length: int, max_bytes: int | None) -> None:
        if max_bytes is not None and (size := self.sequence_bytes(length)) > max_bytes:
            raise ResourceExhausted(f"sequence_length: one sequence of {length} steps is "
                                    f"{size} bytes, over the {max_bytes}-byte message limit")

    def _wait_until_allowed(self, deadline, is_active) -> None:
        if not self.limiter.enabled and not self.index.entries:
            raise FailedPrecondition("the buffer is empty; insert episodes before sampling")
        while reason := self.limiter.blocked_reason(self.index.num_steps,
                                                    self.counters["steps_received"],
                                                    self.counters["steps_sampled"]):
            if self.closing or not is_active():
                raise Unavailable(f"sampling stopped while waiting: {reason}")
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise DeadlineExceeded(f"rate limiter: {reason}")
            self.lock.wait(0.2 if remaining is None else min(remaining, 0.2))

    def _draw(self) -> tuple[Catalog, Callable]:
        if self._draw_cache is None or self._draw_cache[0] != self.index.version:
            entries = self.index.entries.values()
            catalog = Catalog(
                ids=np.fromiter((e.id for e in entries), np.int64, len(entries)),
                steps=np.fromiter((e.steps for e in entries), np.int64, len(entries)),
                ret=np.fromiter((e.ret for e in entries), np.float64, len(entries)),
                score=np.fromiter((e.score for e in entries), np.float64, len(entries)))
            self._draw_cache = (self.index.version, catalog, self.selector.prepare(catalog))
        return self._draw_cache[1:]

    def sequence_bytes(self, length: int) -> int:
        """Bytes of one sampled sequence of `length` steps (0 before the signature is known)."""
        signature = self.signature or {}
        return length * (sum(spec.row_bytes() for spec in signature.values()) + 1) if signature else 0

    def _layout(self, steps: int) -> EpisodeLayout:
        return _layout(tuple(self.signature.items()), steps)

    # ----- info and snapshots

    def info(self, group_by: str = "") -> dict:
        with self.lock:
            info = {
                "num_episodes": len(self.index), "num_steps": self.index.num_steps,
                "capacity_steps": self.config.capacity_steps,
                "admission": self.config.admission, "sampling": self.config.sampling,
                "samples_per_insert": self.config.samples_per_insert,
                "signature": dict(self.signature or {}),
                **{k: v for k, v in self.counters.items() if k != "next_id"},
                "episodes_by_group": {}, "steps_by_group": {},
            }
            if group_by:
                episodes, steps = Counter(), Counter()
                for entry in self.index.entries.values():
                    value = entry.metadata.get(group_by, "")
                    episodes[value] += 1
                    steps[value] += entry.steps
                info.update(episodes_by_group=dict(episodes), steps_by_group=dict(steps))
        return info

    def checkpoint(self) -> Path:
        """Writes snapshot.json; sampling waits only while the index is copied."""
        with self._checkpoint_lock:
            with self.lock:
                state = {
                    "signature": signature_json(self.signature) if self.signature else None,
                    "entries": [e.to_json() for e in self.index.entries.values()],
                    "counters": dict(self.counters),
                    "admission": self.admission.state(),
                }
                self.journal.close()
                self._journal_seq += 1
                self.journal = Journal(self.dir.journal_path(self._journal_seq))
            write_json_atomic(self.dir.snapshot_path, {"journal_seq": self._journal_seq, **state})
            self.dir.drop_journals_before(self._journal_seq)
        return self.dir.snapshot_path

    def close(self) -> None:
        with self.lock:
            self.closing = True
            self.lock.notify_all()
        self.checkpoint()
        self.journal.close()


@dataclass
class SampledRows:
    """The sequences of one batch, read on demand straight into the caller's memory."""

    signature: Signature
    length: int
    fds: list[int]
    layouts: list[EpisodeLayout]
    starts: list[int]
    steps: list[int]

    def specs(self) -> dict[str, tuple[str, tuple[int, ...]]]:
        """Each output field's dtype and [L, ...] shape, `valid` included."""
        specs = {n: (s.dtype, (self.length, *s.shape)) for n, s in self.signature.items()}
        return {**specs, VALID_FIELD: ("bool", (self.length,))}

    def read(self, first: int, out: dict[str, np.ndarray]) -> None:
        """Fills out[name][i] ([L, ...]) with row first + i; zero padding past an episode's end."""
        valid = out[VALID_FIELD]
        for i in range(len(valid)):
            row = first + i
            n = min(self.length, self.steps[row])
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
        for fd in self.fds:
            os.close(fd)
        self.fds = []


class InsertStream:
    """The episodes of one InsertEpisodes call, staged in incoming/ until `commit`."""

    def __init__(self, buffer: ReplayBuffer):
        self.buffer = buffer
        self.signature = buffer.signature
        self.staged: list[StagedEpisode] = []

    def add(self, fields: dict[str, np.ndarray], metadata: dict[str, str], score: float,
            where: str) -> None:
        config = self.buffer.config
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
        self.buffer._check_fields_read(signature)
        embedder = self.buffer._embedder(signature)
        reward = fields.get(config.reward_field)
        entry = Entry(id=-1, steps=steps, metadata=dict(metadata), score=float(score),
                      ret=float(np.sum(reward, dtype=np.float64)) if reward is not None else 0.0,
                      embedding=embedder(fields[config.coverage_field]) if embedder else None)
        path = self.buffer.dir.incoming / f"{uuid.uuid4().hex}.tmp"
        write_episode(path, fields, signature, _layout(tuple(signature.items()), steps),
                      fsync=config.fsync)
        self.signature = signature
        self.staged.append(StagedEpisode(path, entry))

    def commit(self) -> tuple[int, int]:
        """(episodes received, episodes of them still stored); durable when it returns."""
        if not self.staged:
            return 0, 0
        return len(self.staged), self.buffer._commit(self.staged, self.signature)

    def discard(self) -> None:
        for item in self.staged:
            item.path.unlink(missing_ok=True)
        self.staged.clear()


@functools.lru_cache(maxsize=4096)
def _layout(signature_items: tuple, steps: int) -> EpisodeLayout:
    return EpisodeLayout(dict(signature_items), steps)


@functools.lru_cache(maxsize=8)
def _embedder(shape: tuple[int, ...], seed: int) -> EpisodeEmbedder:
    return EpisodeEmbedder(shape, seed)
