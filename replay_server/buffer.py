"""The replay buffer: admission, sampling and rate limiting over a durable data dir.

Inserts arrive as streams (`InsertStream`, staging.py): each episode is
validated and written to incoming/ as it arrives; `commit` then moves the
stream's files into episodes/, runs the admission rule in memory, and syncs
one journal record before it returns. Two locks:

    commit_lock  serialises commits and checkpoints, held across their disk I/O
    lock         guards the in-memory state that sampling reads; never held
                 across disk I/O, so a slow fsync does not stall samplers

Sampling draws only from journaled episodes: a commit's own become visible once
its record is synced (the episodes it evicts vanish at once).

All-or-nothing: a commit's disk steps either happen before memory changes
(renames: undone by deleting the files) or are undone after (a failed journal
append truncates the journal and rolls memory back to an undo point). When an
undo itself fails the buffer stops writing (`failed`): memory and disk then
still agree up to the last good commit, and a restart continues from there.
"""

import functools
import itertools
import json
import logging
import os
import threading
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from replay_server import wire
from replay_server.admission import ADMISSIONS
from replay_server.errors import (FailedPrecondition, InvalidArgument, ReplayError,
                                  ResourceExhausted, Unavailable, disk_error)
from replay_server.index import Entry, Index
from replay_server.rate_limiter import RateLimiter
from replay_server.sampling import SAMPLINGS, Catalog, start_positions
from replay_server.staging import InsertStream, StagedEpisode, episode_layout
from replay_server.storage import (DataDir, EpisodeLayout, Journal, JournalBroken, episode_file_ok,
                                   fsync_dir, read_rows, remove_quietly, signature_from_json,
                                   signature_json, write_json_atomic)
from replay_server.tensors import VALID_FIELD, Signature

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
    # Request bounds (documented in the README's contract section).
    max_sample_rows: int = 4096
    max_batch_bytes: int = 1 << 30
    max_metadata_keys: int = 32
    max_metadata_bytes: int = 4096
    stage_factor: float = 2.0  # a stream stages <= factor x capacity bytes + one episode
    dedup_window: int = 10_000  # insert ids remembered for exactly-once retries
    max_sample_files: int = 4096  # episode files open at once for batches in flight
    max_staged_bytes: int = 4 << 30  # all open insert streams together, whatever the signature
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
            "max_sample_rows": self.max_sample_rows > 0,
            "max_batch_bytes": self.max_batch_bytes > 0,
            "max_metadata_keys": self.max_metadata_keys >= 0,
            "max_metadata_bytes": self.max_metadata_bytes >= 0,
            "stage_factor": self.stage_factor > 0,
            "dedup_window": self.dedup_window >= 0,
            "max_sample_files": self.max_sample_files > 0,
            "max_staged_bytes": self.max_staged_bytes > 0,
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


_CHOICES = {"admission": f"; choose from {sorted(ADMISSIONS)}",
            "sampling": f"; choose from {sorted(SAMPLINGS)}",
            "min_steps": "; must be between 0 and capacity_steps"}


class ReplayBuffer:
    def __init__(self, config: BufferConfig, data_dir: str | Path):
        self.config = config
        self.dir = DataDir(data_dir)
        self._check_persistent_config()
        self.lock = threading.Lock()
        self.commit_lock = threading.Lock()
        self._checkpoint_lock = threading.Lock()
        self.limiter = RateLimiter(config.samples_per_insert, config.min_steps)
        self.selector = config.selector()
        self.admission = ADMISSIONS[config.admission](config.capacity_steps, config.seed)
        self.index = Index()
        self.signature: Signature | None = config.signature
        self.counters = Counter(next_id=0, episodes_received=0, steps_received=0,
                                steps_sampled=0, batches_sampled=0)
        self.inserts: OrderedDict[str, tuple[int, int]] = OrderedDict()  # insert_id -> counts
        self.closing = False
        self.failed: str | None = None  # why writing stopped, once it has
        self.on_change: list[Callable[[], None]] = []  # after commits (wakes waiting samplers)
        self.on_failed: list[Callable[[str], None]] = []
        self.staged_bytes = 0  # over every open stream, under self.lock
        self.open_files = 0  # held by batches in flight, under self.lock
        self._draw_cache: tuple[tuple, Catalog, Callable] | None = None
        self._journal_seq = self._restore()
        self._durable_id = self.counters["next_id"]  # sampling sees ids below: journaled ones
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
            if episode_id in self.index.entries:
                self.index.remove(episode_id)
            else:  # never written by this version; tolerated so an old dir still opens
                log.warning("journal: evicted episode %d was not stored; ignored", episode_id)
        for key, value in record["counters"].items():
            self.counters[key] = value
        self.admission.load_state(record["admission"])
        for insert_id, received, admitted in record.get("inserts", []):
            self._remember(insert_id, received, admitted)

    def _remember(self, insert_id: str, received: int, admitted: int) -> None:
        self.inserts[insert_id] = (received, admitted)
        while len(self.inserts) > self.config.dedup_window:
            self.inserts.popitem(last=False)

    # ----- insert

    def insert_stream(self) -> InsertStream:
        self._check_writable()
        return InsertStream(self)

    def _check_writable(self) -> None:
        if self.failed:
            raise Unavailable(f"the server has stopped writing: {self.failed}")
        if self.closing:
            raise Unavailable("the server is shutting down and takes no new inserts")

    def capacity_bytes(self, signature: Signature) -> int:
        """The most the buffer's episode files can take on disk with this signature: a full
        buffer of one-step episodes (each file's header, alignment and trailer included),
        twice the capacity under reservoir admission, whose capacity is soft (admission.py)."""
        steps = self.config.capacity_steps * (2 if self.config.admission == "reservoir" else 1)
        return steps * episode_layout(signature, 1).size if signature else 0

    def reserve_staging(self, nbytes: int, signature: Signature, where: str) -> None:
        """Counts a stream's staged bytes against the limit for all streams together."""
        limit = min(2 * self.config.stage_factor * self.capacity_bytes(signature) + nbytes,
                    self.config.max_staged_bytes)
        with self.lock:
            if self.staged_bytes + nbytes > limit:
                raise ResourceExhausted(
                    f"{where}: open insert streams already stage {self.staged_bytes} bytes; "
                    f"with {nbytes} more they would pass {limit:.0f} (2 x --stage-factor x "
                    "the buffer's capacity in bytes plus one episode, at most --max-staged-mb)")
            self.staged_bytes += nbytes

    def release_staging(self, nbytes: int) -> None:
        with self.lock:
            self.staged_bytes -= nbytes

    def duplicate_of(self, insert_id: str) -> tuple[int, int] | None:
        with self.lock:
            return self.inserts.get(insert_id)

    def commit(self, stream: InsertStream) -> tuple[int, int, bool]:
        """(episodes received, of them still stored, whether the stream's insert_id was
        committed before: then nothing is stored and the counts are the first commit's).
        Durable when it returns; every failure leaves memory and disk as they were."""
        with self.commit_lock:
            self._check_not_failed()  # a stream under way when shutdown began still commits
            if stream.insert_id and (counts := self.duplicate_of(stream.insert_id)):
                return *counts, True
            if self.signature is not None and stream.signature != self.signature:
                raise InvalidArgument("fields: another stream fixed a different signature first: "
                                      f"{signature_json(self.signature)}")
            first_id = self.counters["next_id"]
            paths = self._move_in(stream.staged, first_id)
            with self.lock:
                undo = (self.index.undo_point(), self.admission.undo_point(self.index),
                        Counter(self.counters), self.signature)
                evicted = self._offer(stream.staged, first_id)
                kept = [e.entry for e in stream.staged if e.entry.id in self.index.entries]
                self.signature = stream.signature
                record = {"entries": [e.to_json() for e in kept],
                          "evicted": [i for i in evicted if i < first_id],
                          "counters": dict(self.counters), "admission": self.admission.state()}
                if stream.insert_id:
                    record["inserts"] = [[stream.insert_id, len(stream.staged), len(kept)]]
                if undo[3] is None:  # the first commit fixes it; snapshots carry it on
                    record["signature"] = signature_json(stream.signature)
            self._append_or_roll_back(record, undo, paths)
            with self.lock:
                self._durable_id = self.counters["next_id"]
                if stream.insert_id:
                    self._remember(stream.insert_id, len(stream.staged), len(kept))
            for episode_id in evicted:  # journaled as gone: a file left over is deleted on start
                remove_quietly(self.dir.episode_path(episode_id))
            snapshot_due = self.journal.num_records >= self.config.snapshot_every
        self._changed()
        if snapshot_due:
            try:
                self.checkpoint()
            except (ReplayError, OSError) as e:  # the commit is durable; the journal goes on
                log.error("automatic snapshot failed (%s); the journal keeps growing", e)
        return len(stream.staged), len(kept), False

    def _move_in(self, staged: list[StagedEpisode], first_id: int) -> list[Path]:
        """Renames the staged files to their ids' names in episodes/ (unreferenced until the
        journal names them); on failure removes those already moved."""
        moved = []
        try:
            for i, item in enumerate(staged):
                path = self.dir.episode_path(first_id + i)
                os.rename(item.path, path)
                moved.append(path)
            if moved and self.config.fsync:
                fsync_dir(self.dir.episodes)
        except OSError as e:
            for path in moved:
                remove_quietly(path)
            raise disk_error("commit: moving episodes into the data dir", e) from e
        return moved

    def _offer(self, staged: list[StagedEpisode], first_id: int) -> list[int]:
        evicted = []
        for i, item in enumerate(staged):
            item.entry.id = first_id + i
            self.counters.update(next_id=1, episodes_received=1, steps_received=item.entry.steps)
            evicted += self.admission.offer(item.entry, self.index)
        return evicted

    def _append_or_roll_back(self, record: dict, undo: tuple, paths: list[Path]) -> None:
        try:
            self.journal.append(record, fsync=self.config.fsync)
            return
        except JournalBroken as e:
            self._fail(str(e))  # memory is rolled back below; only new writes stop
            error = Unavailable(f"commit: {e}")
        except OSError as e:
            error = disk_error("commit: journal append", e)
        index_undo, admission_undo, counters, signature = undo
        with self.lock:
            self.index.rollback(index_undo)
            self.admission.rollback(admission_undo, self.index)
            self.counters, self.signature = counters, signature
        for path in paths:
            remove_quietly(path)
        self._changed()
        raise error

    def _fail(self, reason: str) -> None:
        if self.failed:
            return
        self.failed = reason
        log.error("stopped writing: %s; inserts are refused until a restart", reason)
        for callback in self.on_failed:
            callback(reason)

    def _changed(self) -> None:
        for callback in self.on_change:
            callback()

    # ----- sample

    def check_sample_request(self, batch_size: int, length: int) -> None:
        """The bounds that need no state."""
        if not 0 < batch_size <= self.config.max_sample_rows:
            raise InvalidArgument(f"batch_size: must be in [1, {self.config.max_sample_rows}] "
                                  f"(--max-sample-rows), got {batch_size}")
        if not 0 < length <= self.config.capacity_steps:
            raise InvalidArgument(f"sequence_length: must be in [1, {self.config.capacity_steps}] "
                                  f"(the capacity in steps), got {length}")

    def blocked_reason(self) -> str | None:
        """Why the rate limiter holds sampling back now, or None."""
        with self.lock:
            return self._blocked_reason()

    def _blocked_reason(self) -> str | None:
        return self.limiter.blocked_reason(self.index.num_steps, self.counters["steps_received"],
                                           self.counters["steps_sampled"])

    def sample(self, batch_size: int, length: int, rng: np.random.Generator,
               message_bytes: int) -> "SampledRows | None":
        """Chooses one batch's sequences (read them with the returned `SampledRows`, then close
        it), or None while the rate limiter holds sampling back or every stored episode is
        one of a commit still being journaled."""
        self.check_sample_request(batch_size, length)
        with self.lock:
            if self.closing:
                raise Unavailable("the server is shutting down")
            if not self.limiter.enabled and not self.index.entries:
                raise FailedPrecondition("the buffer is empty; insert episodes before sampling")
            if self.signature is not None:
                self._check_fits(batch_size, length, message_bytes)
            if self._blocked_reason():
                return None
            catalog, draw = self._draw()
            if not len(catalog.ids):  # only episodes of a commit still being journaled: wait
                return None
            positions = draw(rng, batch_size)
            ids, steps = catalog.ids[positions], catalog.steps[positions]
            files, rows_file = np.unique(ids, return_inverse=True)
            fds = self._open_episodes(files)
            self.counters.update(steps_sampled=batch_size * length, batches_sampled=1)
        starts = start_positions(rng, steps, length)
        layouts = [self._layout(int(n)) for n in steps]
        return SampledRows(self.signature, length, [fds[i] for i in rows_file], layouts,
                           starts.tolist(), steps.tolist(),
                           functools.partial(self._close_episodes, fds))

    def _open_episodes(self, ids: np.ndarray) -> list[int]:
        """Opened under the lock: an eviction may unlink a file later, an open fd still reads."""
        if self.open_files + len(ids) > self.config.max_sample_files:
            raise ResourceExhausted(f"batch_size: batches in flight hold {self.open_files} "
                                    f"episode files; {len(ids)} more would pass "
                                    f"{self.config.max_sample_files} (--max-sample-files)")
        fds = []
        try:
            for episode_id in ids:
                fds.append(os.open(self.dir.episode_path(int(episode_id)), os.O_RDONLY))
        except OSError as e:
            for fd in fds:
                os.close(fd)
            raise disk_error("sample: opening episode files", e) from e
        self.open_files += len(fds)
        return fds

    def _close_episodes(self, fds: list[int]) -> None:
        for fd in fds:
            os.close(fd)
        with self.lock:
            self.open_files -= len(fds)

    def _check_fits(self, batch_size: int, length: int, message_bytes: int) -> None:
        specs = batch_specs(self.signature, length)
        if wire.max_rows_per_message(specs, message_bytes) == 0:
            size = wire.sample_message_bytes(specs, 1)
            raise ResourceExhausted(f"sequence_length: one sequence of {length} steps needs a "
                                    f"{size}-byte message, over the {message_bytes}-byte limit")
        total = batch_size * self.sequence_bytes(length)
        if total > self.config.max_batch_bytes:
            raise ResourceExhausted(f"batch_size: {batch_size} sequences of {length} steps are "
                                    f"{total} bytes, over {self.config.max_batch_bytes} "
                                    "(--max-batch-mb)")

    def _draw(self) -> tuple[Catalog, Callable]:
        """The catalog of durable episodes (a commit's own appear once journaled; the ids are
        ascending, so they are a prefix of the index) and its draw function, cached."""
        version = (self.index.version, self._durable_id)
        if self._draw_cache is None or self._draw_cache[0] != version:
            entries = list(itertools.takewhile(lambda e: e.id < self._durable_id,
                                               self.index.entries.values()))
            catalog = Catalog(
                ids=np.fromiter((e.id for e in entries), np.int64, len(entries)),
                steps=np.fromiter((e.steps for e in entries), np.int64, len(entries)),
                ret=np.fromiter((e.ret for e in entries), np.float64, len(entries)),
                score=np.fromiter((e.score for e in entries), np.float64, len(entries)))
            self._draw_cache = (version, catalog, self.selector.prepare(catalog))
        return self._draw_cache[1:]

    def sequence_bytes(self, length: int) -> int:
        """Bytes of one sampled sequence of `length` steps (0 before the signature is known)."""
        signature = self.signature or {}
        return length * (sum(spec.row_bytes() for spec in signature.values()) + 1) if signature else 0

    def _layout(self, steps: int) -> EpisodeLayout:
        return episode_layout(self.signature, steps)

    # ----- info and snapshots

    def info(self, group_by: str = "", max_group_bytes: int = 1 << 20) -> dict:
        """Counts and settings; with `group_by`, per-value counts of that metadata key, the
        groups with the most steps first, up to about `max_group_bytes` of keys."""
        with self.lock:
            info = {
                "num_episodes": len(self.index), "num_steps": self.index.num_steps,
                "capacity_steps": self.config.capacity_steps,
                "admission": self.config.admission, "sampling": self.config.sampling,
                "samples_per_insert": self.config.samples_per_insert,
                "signature": dict(self.signature or {}),
                **{k: v for k, v in self.counters.items() if k != "next_id"},
                "metadata_bytes": self.index.metadata_bytes,
            }
            entries = list(self.index.entries.values()) if group_by else []
        episodes, steps = Counter(), Counter()  # counted outside the lock: commits go on
        for entry in entries:
            value = entry.metadata.get(group_by, "")
            episodes[value] += 1
            steps[value] += entry.steps
        groups, size = [], 0
        for value, count in steps.most_common():
            size += 2 * (len(value.encode()) + 16)  # both maps: key, value, framing
            if size > max_group_bytes:
                break
            groups.append(value)
        info.update(episodes_by_group={g: episodes[g] for g in groups},
                    steps_by_group={g: steps[g] for g in groups},
                    groups_omitted=len(steps) - len(groups))
        return info

    def limits(self) -> dict[str, int]:
        signature = self.signature or {}
        capacity = self.capacity_bytes(signature)
        return {"max_sample_rows": self.config.max_sample_rows,
                "max_batch_bytes": self.config.max_batch_bytes,
                "max_metadata_keys": self.config.max_metadata_keys,
                "max_metadata_bytes": self.config.max_metadata_bytes,
                "max_stream_bytes": int(self.config.stage_factor * capacity),
                "max_staged_bytes": min(int(2 * self.config.stage_factor * capacity),
                                        self.config.max_staged_bytes),
                "dedup_window": self.config.dedup_window}

    def checkpoint(self) -> Path:
        """Starts a new journal and writes snapshot.json naming it. Sampling waits only while
        the index is copied; any I/O error leaves the previous snapshot and journals in use."""
        with self._checkpoint_lock:
            with self.commit_lock:
                self._check_not_failed()
                seq = self._journal_seq + 1
                try:
                    journal = Journal(self.dir.journal_path(seq))
                except OSError as e:
                    raise disk_error("checkpoint: creating a new journal", e) from e
                with self.lock:
                    state = {
                        "signature": signature_json(self.signature) if self.signature else None,
                        "entries": [e.to_json() for e in self.index.entries.values()],
                        "counters": dict(self.counters),
                        "admission": self.admission.state(),
                        "inserts": [[i, *counts] for i, counts in self.inserts.items()],
                    }
                old, self.journal, self._journal_seq = self.journal, journal, seq
                try:
                    old.close()
                except OSError as e:  # its records were synced when appended
                    log.warning("closing journal %s: %s", old.path.name, e)
            try:  # on failure the old snapshot plus both journals still restore everything
                write_json_atomic(self.dir.snapshot_path, {"journal_seq": seq, **state})
            except OSError as e:
                raise disk_error("checkpoint: writing snapshot.json", e) from e
            self.dir.drop_journals_before(seq)
        return self.dir.snapshot_path

    def _check_not_failed(self) -> None:
        if self.failed:
            raise Unavailable(f"the server has stopped writing: {self.failed}")

    def begin_closing(self) -> None:
        """No new insert streams or batches from now on; waiting samplers are woken."""
        with self.lock:
            self.closing = True
        self._changed()

    def close(self) -> None:
        """Stops sampling and inserts and writes a final snapshot (raises if it cannot)."""
        self.begin_closing()
        try:
            self.checkpoint()
        finally:
            self.journal.close()


def batch_specs(signature: Signature, length: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Each sampled field's dtype and [L, ...] shape, `valid` included."""
    specs = {n: (s.dtype, (length, *s.shape)) for n, s in signature.items()}
    return {**specs, VALID_FIELD: ("bool", (length,))}


@dataclass
class SampledRows:
    """The sequences of one batch, read on demand straight into the caller's memory."""

    signature: Signature
    length: int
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
        """Closes the batch's files (idempotent)."""
        if self.fds:
            self.fds = []
            self.release()
