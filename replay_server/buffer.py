"""One table: admission, sampling and rate limiting over a durable data dir.

Inserts arrive as streams (`InsertStream`, staging.py): each episode is
validated and written to incoming/ as it arrives; `commit` then moves the
stream's files into episodes/, runs the admission rule in memory, and syncs
one journal record before it returns. Two locks:

    commit_lock  serialises commits and checkpoints, held across their disk I/O
    lock         guards the in-memory state that sampling reads; never held
                 across disk I/O, so a slow fsync does not stall samplers

Sampling draws only from journaled episodes: a commit's own become visible once
its record is synced (the episodes it evicts vanish at once). Priority updates,
removals, resets and queue sampling's hand-outs are journaled the same way: under
commit_lock, memory first, then the record, rolled back if the record fails.

All-or-nothing: a commit's disk steps either happen before memory changes
(renames: undone by deleting the files) or are undone after (a failed journal
append truncates the journal and rolls memory back to an undo point). When an
undo itself fails the buffer stops writing (`failed`): memory and disk then
still agree up to the last good commit, and a restart continues from there.
"""

import contextlib
import functools
import itertools
import json
import logging
import math
import os
import threading
from collections import Counter, OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from replay_server import wire
from replay_server.admission import ADMISSIONS
from replay_server.batches import Budget, FileBudget, SampledRows, batch_specs, cache_budget
from replay_server.config import TableConfig
from replay_server.errors import (FailedPrecondition, InvalidArgument, ReplayError,
                                  ResourceExhausted, Unavailable, disk_error)
from replay_server.index import Entry, Index
from replay_server.rate_limiter import RateLimiter
from replay_server.sampling import Catalog, start_positions
from replay_server.staging import InsertStream, StagedEpisode
from replay_server.storage import (DataDir, EpisodeLayout, Journal, JournalBroken, episode_file_ok,
                                   episode_layout, fsync_dir, read_rows, remove_quietly,
                                   signature_from_json, signature_json, write_json_atomic)
from replay_server.syncer import FileSyncer
from replay_server.tensors import Signature

log = logging.getLogger("replay_server")

# What the stored state depends on: a data dir refuses to reopen with other values.
PERSISTENT = ("capacity_steps", "admission", "seed", "coverage_field")


MAX_IDS_PER_REQUEST = 1 << 20  # UpdatePriorities, RemoveEpisodes


@dataclass(frozen=True)
class Committed:
    """What an insert stream's commit did (see InsertEpisodesResponse)."""
    received: int
    admitted: int
    duplicate: bool
    ids: range


def check_stored_config(config: TableConfig, root: Path, name: str = "") -> None:
    """Refuses settings other than those the table's data dir was created with."""
    path = Path(root) / "config.json"
    if not path.exists():
        return
    stored = json.loads(path.read_text())
    for key in PERSISTENT:
        if stored[key] != getattr(config, key):
            where = f"table {name!r}: " if name else ""
            raise ValueError(f"{where}{key}: {getattr(config, key)!r} does not match "
                             f"{stored[key]!r}, which the data dir {root} was created with")


class ReplayBuffer:
    def __init__(self, config: TableConfig, data_dir: str | Path, name: str = "",
                 files: FileBudget | None = None, cache: Budget | None = None,
                 syncer: FileSyncer | None = None):
        self.config = config
        self.name = name
        self.files = files or FileBudget()  # both budgets are shared by a server's tables
        self.cache = cache or cache_budget()
        # Episodes also held in memory (id -> arrays, bytes), under self.lock: sampling reads
        # them without opening a file, which for small episodes is most of a batch's cost.
        self.cached: dict[int, tuple[dict[str, np.ndarray], int]] = {}
        self.dir = DataDir(data_dir)
        # Staged files' fdatasync; like the budgets, shared by a server's tables (this
        # table's own, and closed with it, when none is given).
        self.syncer, self._own_syncer = syncer or FileSyncer(), syncer is None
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
        # insert_id -> (received, admitted, first id or -1 when journaled without it)
        self.inserts: OrderedDict[str, tuple[int, int, int]] = OrderedDict()
        self.closing = False
        self.closed = False  # by close(): commits are refused
        self.failed: str | None = None  # why writing stopped, once it has
        self.on_change: list[Callable[[], None]] = []  # after commits (wakes waiting samplers)
        self.on_failed: list[Callable[[str], None]] = []
        self.staged_bytes = 0  # over every open stream, under self.lock
        self._draw_cache: dict[int, tuple[tuple, Catalog, Callable]] = {}  # by window rule
        self._journal_seq = self._restore()
        self._durable_id = self.counters["next_id"]  # sampling sees ids below: journaled ones
        self.journal = Journal(self.dir.journal_path(self._journal_seq))

    # ----- start-up

    def _check_persistent_config(self) -> None:
        check_stored_config(self.config, self.dir.root, self.name)
        if not self.dir.config_path.exists():
            write_json_atomic(self.dir.config_path, {k: getattr(self.config, k) for k in PERSISTENT})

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
        self._load_cache()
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
        for episode_id in record.get("evicted", []) + record.get("removed", []):
            if episode_id in self.index.entries:
                self.index.remove(episode_id)
            else:  # never written by this version; tolerated so an old dir still opens
                log.warning("journal: removed episode %d was not stored; ignored", episode_id)
        if record.get("reset"):
            for episode_id in list(self.index.entries):
                self.index.remove(episode_id)
        for episode_id, score in record.get("scores", []):
            self.index.set_score(episode_id, score)
        for key, value in record.get("counters", {}).items():
            self.counters[key] = value
        if "admission" in record:
            self.admission.load_state(record["admission"])
        for insert_id, received, admitted, *first_id in record.get("inserts", []):
            self._remember(insert_id, received, admitted, *first_id)

    def _load_cache(self) -> None:
        """Reads stored episodes into memory, newest first, while the cache budget allows."""
        for entry in reversed(self.index.entries.values()):
            layout = self._layout(entry.steps)
            if not self.cache.try_take(layout.size):
                return
            arrays = {n: np.empty((entry.steps, *s.shape), s.dtype) for n, s in self.signature.items()}
            try:
                fd = os.open(self.dir.episode_file(entry.id), os.O_RDONLY)
                try:
                    read_rows(fd, layout, 0, arrays)
                finally:
                    os.close(fd)
            except OSError as e:  # sampling reads it from the file, and reports the error
                log.warning("episode %d: not cached (%s)", entry.id, e)
                self.cache.give_back(layout.size)
                continue
            self.cached[entry.id] = (arrays, layout.size)

    def _remember(self, insert_id: str, received: int, admitted: int, first_id: int = -1) -> None:
        self.inserts[insert_id] = (received, admitted, first_id)
        while len(self.inserts) > self.config.dedup_window:
            self.inserts.popitem(last=False)

    # ----- insert

    def insert_stream(self, started_before_closing: bool = False) -> InsertStream:
        """`started_before_closing`: the call began before shutdown did, so it is in flight
        and may still open its stream while the server drains."""
        if started_before_closing:
            self._check_not_failed()
        else:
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

    def duplicate_of(self, insert_id: str) -> Committed | None:
        """The first commit of this insert_id, while it is within the dedup window."""
        with self.lock:
            counts = self.inserts.get(insert_id)
        if counts is None:
            return None
        received, admitted, first_id = counts
        ids = range(first_id, first_id + received) if first_id >= 0 else range(0)
        return Committed(received, admitted, True, ids)

    def commit(self, stream: InsertStream) -> Committed:
        """Stores the stream's episodes; a stream whose insert_id was committed before stores
        nothing and gets the first commit's counts. Durable when it returns; every failure
        leaves memory and disk as they were."""
        if not stream.staged:
            return Committed(0, 0, False, range(0))
        with self.commit_lock:
            self._check_not_failed()  # a stream under way when shutdown began still commits
            if self.closed:
                raise Unavailable("commit: the table is closed")
            if stream.insert_id and (first := self.duplicate_of(stream.insert_id)):
                return first
            if self.signature is not None and stream.signature != self.signature:
                raise InvalidArgument("fields: another stream fixed a different signature first: "
                                      f"{signature_json(self.signature)}")
            first_id = self.counters["next_id"]
            paths = self._move_in(stream.staged, first_id)
            with self.lock:
                undo = self._undo_point()
                evicted = self._offer(stream.staged, first_id)
                kept = [e.entry for e in stream.staged if e.entry.id in self.index.entries]
                self.signature = stream.signature
                record = {"entries": [e.to_json() for e in kept],
                          "evicted": [i for i in evicted if i < first_id],
                          "counters": dict(self.counters), "admission": self.admission.state()}
                if stream.insert_id:
                    record["inserts"] = [[stream.insert_id, len(stream.staged), len(kept),
                                          first_id]]
                if undo[3] is None:  # the first commit fixes it; snapshots carry it on
                    record["signature"] = signature_json(stream.signature)
            self._append_or_roll_back(record, undo, paths)
            with self.lock:
                self._durable_id = self.counters["next_id"]
                if stream.insert_id:
                    self._remember(stream.insert_id, len(stream.staged), len(kept), first_id)
                for item in stream.staged:  # their cache bytes were taken when staged
                    if item.arrays is not None and item.entry.id in self.index.entries:
                        self.cached[item.entry.id] = (item.arrays, item.nbytes)
                        item.arrays = None  # the cache owns it now; the rest the stream gives back
            self._delete(evicted)
        self._changed()
        self._snapshot_if_due()
        return Committed(len(stream.staged), len(kept), False,
                         range(first_id, first_id + len(stream.staged)))

    def _delete(self, episode_ids) -> None:
        """Removes the files of episodes journaled as gone (one left over is deleted on start)."""
        with self.lock:
            released = [self.cached.pop(i, (None, 0))[1] for i in episode_ids]
        self.cache.give_back(sum(released))
        for episode_id in episode_ids:
            remove_quietly(self.dir.episode_path(episode_id))

    def _snapshot_if_due(self) -> None:
        if self.journal.num_records < self.config.snapshot_every:
            return
        try:
            self.checkpoint()
        except (ReplayError, OSError) as e:  # the change is durable; the journal goes on
            log.error("automatic snapshot failed (%s); the journal keeps growing", e)

    def _undo_point(self) -> tuple:
        """What `_append_or_roll_back` restores; taken under self.lock before a change."""
        return (self.index.undo_point(), self.admission.undo_point(self.index),
                Counter(self.counters), self.signature)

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

    def _append_or_roll_back(self, record: dict, undo: tuple, paths: Sequence[Path] = ()) -> None:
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

    # ----- priorities, removal, reset

    def update_priorities(self, ids: Sequence[int], scores: Sequence[float]) -> tuple[int, int]:
        """Sets the scores of the stored episodes among `ids`, all or nothing, durably;
        returns (updated, missing)."""
        self._check_ids(ids)
        if len(scores) != len(ids):
            raise InvalidArgument(f"scores: {len(scores)} scores for {len(ids)} episode_ids; "
                                  "give one per id")
        for i, score in enumerate(scores):
            if not (math.isfinite(score) and score >= 0):
                raise InvalidArgument(f"scores[{i}]: must be finite and >= 0, got {score}")

        def change():
            present = [[i, s] for i, s in zip(ids, scores) if i in self.index.entries]
            for episode_id, score in present:
                self.index.set_score(episode_id, score)
            return {"scores": present}, len(present), []

        updated = self._journaled(change)
        return updated, len(ids) - updated

    def remove_episodes(self, ids: Sequence[int]) -> tuple[int, int]:
        """Removes the stored episodes among `ids`, durably; returns (removed, missing)."""
        self._check_ids(ids)

        def change():
            present = self._forget([i for i in ids if i in self.index.entries])
            return {"removed": present}, len(present), present

        removed = self._journaled(change)
        return removed, len(ids) - removed

    def reset(self) -> int:
        """Removes every stored episode, durably; returns how many."""
        def change():
            removed = self._forget(list(self.index.entries))
            return {"reset": bool(removed)}, len(removed), removed

        return self._journaled(change)

    def _check_ids(self, ids: Sequence[int]) -> None:
        if len(ids) > MAX_IDS_PER_REQUEST:
            raise InvalidArgument(f"episode_ids: {len(ids)} ids, at most {MAX_IDS_PER_REQUEST} "
                                  "per request")
        if len(set(ids)) != len(ids):
            first = next(i for i, n in Counter(ids).items() if n > 1)
            raise InvalidArgument(f"episode_ids: {first} appears more than once")

    def _forget(self, ids: list[int]) -> list[int]:
        """Drops stored episodes from the index and the admission rule (under self.lock)."""
        for episode_id in ids:
            self.index.remove(episode_id)
        if ids:
            self.admission.rebuild(self.index)
        return ids

    def _journaled(self, change: Callable[[], tuple[dict, int, list[int]]]) -> int:
        """Runs `change` in memory (it returns its journal record, a count, and the ids of
        the episodes it removed), journals the record unless it is empty, then deletes the
        removed episodes' files; on failure memory is rolled back."""
        with self.commit_lock:
            self._check_writable()
            with self.lock:
                undo = self._undo_point()
                record, result, removed = change()
            if any(record.values()):
                self._append_or_roll_back(record, undo)
            self._delete(removed)
        self._changed()
        self._snapshot_if_due()
        return result

    # ----- sample

    def check_sample_request(self, batch_size: int, length: int) -> None:
        """The bounds that need no state."""
        if not 0 < batch_size <= self.config.max_sample_rows:
            raise InvalidArgument(f"batch_size: must be in [1, {self.config.max_sample_rows}] "
                                  f"(--max-sample-rows), got {batch_size}")
        if not 0 < length <= self.config.capacity_steps:
            raise InvalidArgument(f"sequence_length: must be in [1, {self.config.capacity_steps}] "
                                  f"(the capacity in steps), got {length}")

    def waiting_reason(self, batch_size: int, length: int, inside: bool) -> str:
        """Why `sample` returned None (for the error when the wait times out)."""
        with self.lock:
            if reason := self._blocked_reason():
                return f"rate limiter: {reason}"
            if self.selector.consumes:
                return f"the queue holds fewer than {batch_size} episodes"
            if inside and not len(self._draw(length)[0].ids):
                return f"no stored episode has {length} steps (WINDOWS_INSIDE)"
            return "every stored episode is in a commit still being journaled"

    def _blocked_reason(self) -> str | None:
        return self.limiter.blocked_reason(self.index.num_steps, self.counters["steps_received"],
                                           self.counters["steps_sampled"])

    def sample(self, batch_size: int, length: int, rng: np.random.Generator,
               message_bytes: int, inside: bool = False) -> SampledRows | None:
        """Chooses one batch's sequences (read them with the returned `SampledRows`, then close
        it), or None while the rate limiter holds sampling back, every stored episode is one
        of a commit still being journaled, or a queue holds fewer than `batch_size`.
        `inside`: starts uniform over the windows that fit (sampling.start_positions)."""
        self.check_sample_request(batch_size, length)
        consumes = self.selector.consumes
        inside = inside and not consumes
        # A queue's hand-outs are journaled, in turn with commits.
        with self.commit_lock if consumes else contextlib.nullcontext():
            with self.lock:
                if self.closing:
                    raise Unavailable("the server is shutting down")
                if consumes:
                    self._check_not_failed()
                elif not self.limiter.enabled and not self.index.entries:
                    raise FailedPrecondition("the buffer is empty; insert episodes before sampling")
                if self.signature is not None:
                    self._check_fits(batch_size, length, message_bytes)
                if self._blocked_reason():
                    return None
                catalog, draw = self._draw(length if inside else 0)
                if len(catalog.ids) < (batch_size if consumes else 1):
                    if inside and not self.limiter.enabled and len(self._draw(0)[0].ids):
                        raise FailedPrecondition(
                            f"sequence_length: no stored episode has {length} steps, so no "
                            "window fits inside one (WINDOWS_INSIDE)")
                    return None
                positions = draw(rng, batch_size)
                ids, steps = catalog.ids[positions], catalog.steps[positions]
                files, rows_file = np.unique(ids, return_inverse=True)
                sources, fds = self._sources(files)
                undo = self._undo_point() if consumes else None
                self.counters.update(steps_sampled=batch_size * length, batches_sampled=1)
                if consumes:
                    self._forget(ids.tolist())
            if consumes:
                self._hand_out(ids.tolist(), undo, fds)
        starts = np.zeros_like(steps) if consumes else start_positions(rng, steps, length, inside)
        return SampledRows(self.signature, length, ids.tolist(), [sources[i] for i in rows_file],
                           starts.tolist(), steps.tolist(),
                           functools.partial(self._close_episodes, fds))

    def _sources(self, ids: np.ndarray) -> tuple[list, list[int]]:
        """Per episode its arrays, if cached, else an open fd; and the fds (under self.lock)."""
        sources = [self.cached.get(int(i), (None,))[0] for i in ids]
        missing = [int(i) for i, source in zip(ids, sources) if source is None]
        fds = iter(self._open_episodes(missing))
        opened = [source if source is not None else next(fds) for source in sources]
        return opened, [s for s in opened if isinstance(s, int)]

    def _hand_out(self, ids: list[int], undo: tuple, fds: list[int]) -> None:
        """Journals that a queue handed these episodes out (under commit_lock)."""
        try:
            self._append_or_roll_back({"removed": ids, "counters": dict(self.counters)}, undo)
        except ReplayError:
            self._close_episodes(fds)
            raise
        self._delete(ids)

    def _open_episodes(self, ids: list[int]) -> list[int]:
        """Opened under the lock: an eviction may unlink a file later, an open fd still reads."""
        self.files.take(len(ids))
        fds = []
        try:
            for episode_id in ids:
                fds.append(os.open(self.dir.episode_file(episode_id), os.O_RDONLY))
        except OSError as e:
            self._close_episodes(fds)
            self.files.give_back(len(ids) - len(fds))
            raise disk_error("sample: opening episode files", e) from e
        return fds

    def _close_episodes(self, fds: list[int]) -> None:
        for fd in fds:
            os.close(fd)
        self.files.give_back(len(fds))

    def _check_fits(self, batch_size: int, length: int, message_bytes: int) -> None:
        specs = batch_specs(self.signature, length)
        if wire.max_rows_per_message(specs, message_bytes) == 0:
            size = wire.sample_message_bytes(specs, 1)
            raise ResourceExhausted(
                f"max_message_bytes: one sequence of {length} steps needs a {size}-byte message, "
                f"over the {message_bytes}-byte limit (the request's max_message_bytes, 1 MiB "
                "when 0, at most the server's --max-message-mb)")
        total = batch_size * self.sequence_bytes(length)
        if total > self.config.max_batch_bytes:
            raise ResourceExhausted(f"batch_size: {batch_size} sequences of {length} steps are "
                                    f"{total} bytes, over {self.config.max_batch_bytes} "
                                    "(--max-batch-mb)")

    def _draw(self, inside_length: int) -> tuple[Catalog, Callable]:
        """The catalog of durable episodes (a commit's own appear once journaled; the ids are
        ascending, so they are a prefix of the index) and its draw function, cached per window
        rule: 0 overlapping windows, L > 0 the windows of L steps that fit (episodes of at
        least L steps only)."""
        version = (self.index.version, self._durable_id)
        cached = self._draw_cache.get(inside_length)
        if cached is None or cached[0] != version:
            entries = [e for e in itertools.takewhile(lambda e: e.id < self._durable_id,
                                                      self.index.entries.values())
                       if e.steps >= inside_length]
            steps = np.fromiter((e.steps for e in entries), np.int64, len(entries))
            catalog = Catalog(
                ids=np.fromiter((e.id for e in entries), np.int64, len(entries)),
                steps=steps,
                ret=np.fromiter((e.ret for e in entries), np.float64, len(entries)),
                score=np.fromiter((e.score for e in entries), np.float64, len(entries)),
                windows=steps - inside_length + 1 if inside_length else steps)
            if len(self._draw_cache) >= 8:  # requests with many lengths: keep the newest
                self._draw_cache.pop(next(iter(self._draw_cache)))
            cached = self._draw_cache[inside_length] = (version, catalog,
                                                        self.selector.prepare(catalog))
        return cached[1:]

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
                "cached_bytes": sum(nbytes for _, nbytes in self.cached.values()),
                "staged_bytes": self.staged_bytes,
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
                "dedup_window": self.config.dedup_window,
                "max_ids_per_request": MAX_IDS_PER_REQUEST, "cache_bytes": self.cache.limit}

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
        with self.commit_lock:  # a commit under way ends first; later ones are refused
            self.closed = True
        try:
            self.checkpoint()
        finally:
            self.journal.close()
            if self._own_syncer:
                self.syncer.close()
            with self.lock:
                self.cache.give_back(sum(nbytes for _, nbytes in self.cached.values()))
                self.cached.clear()
