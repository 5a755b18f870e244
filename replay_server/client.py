"""`ReplayClient`: the one way actors, the learner and other teams' agents talk to the server.

    client = ReplayClient("127.0.0.1:50051")
    client.insert([{"obs": obs, "action": action, "reward": reward, ...}], metadata={"task": "a"})
    for batch in client.sample(batch_size=16, sequence_length=64):  # prefetched in background
        ...  # numpy arrays [B, L, ...], "valid" [B, L], "episode_id" and "episode_start" [B]
    with client.writer() as writer:  # inserts in the background, in batches
        writer.insert({"obs": obs, ...})

Every method takes `table` ("" the default table).
"""

import queue
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from replay_server import wire
from replay_server.proto import replay_pb2, replay_pb2_grpc
from replay_server.tensors import FieldSpec


REQUEST_BYTES = 1 << 20  # episodes are packed into insert messages of about this size
_SCALAR_INFO = ("num_episodes", "num_steps", "capacity_steps", "admission", "sampling",
                "episodes_received", "steps_received", "steps_sampled", "batches_sampled",
                "samples_per_insert", "groups_omitted", "metadata_bytes", "table", "cached_bytes",
                "staged_bytes")
WINDOWS = {"overlapping": replay_pb2.WINDOWS_OVERLAPPING, "inside": replay_pb2.WINDOWS_INSIDE}


@dataclass(frozen=True)
class InsertResult:
    received: int
    admitted: int
    duplicate: bool = False  # an earlier attempt with this insert_id was committed
    ids: list[int] = field(default_factory=list)  # per episode, in order


class ReplayClient:
    def __init__(self, address: str, token: str | None = None,
                 tls: bool | bytes | str | Path | None = None,
                 max_message_bytes: int = 16 << 20, retries: int = 5, backoff: float = 0.2):
        """tls: None/False plain; True system roots; PEM bytes or a path: that root certificate."""
        options = [("grpc.max_receive_message_length", max_message_bytes),
                   ("grpc.max_send_message_length", max_message_bytes)]
        if tls:
            roots = None if tls is True else (tls if isinstance(tls, bytes) else Path(tls).read_bytes())
            self._channel = grpc.secure_channel(address, grpc.ssl_channel_credentials(roots), options)
        else:
            self._channel = grpc.insecure_channel(address, options)
        self._stub = replay_pb2_grpc.ReplayServiceStub(self._channel)
        # The bulk RPCs bypass protobuf (de)serialisation: wire.py encodes and decodes them.
        self._insert_rpc = self._channel.stream_unary(
            f"/{wire.SERVICE}/InsertEpisodes", request_serializer=None,
            response_deserializer=replay_pb2.InsertEpisodesResponse.FromString)
        self._sample_rpc = self._channel.stream_stream(
            f"/{wire.SERVICE}/SampleStream",
            request_serializer=replay_pb2.SampleStreamRequest.SerializeToString,
            response_deserializer=None)
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self.address = address
        self.retries = retries
        self.backoff = backoff

    def _call(self, rpc: Callable, *args, **kwargs):
        """Calls rpc, retrying with exponential backoff while the server is UNAVAILABLE."""
        for attempt in range(self.retries + 1):
            try:
                return rpc(*args, metadata=self._metadata, **kwargs)
            except grpc.RpcError as e:
                if e.code() != grpc.StatusCode.UNAVAILABLE or attempt == self.retries:
                    raise
                time.sleep(self.backoff * 2 ** attempt)

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Blocks until the server's health check answers SERVING."""
        stub = health_pb2_grpc.HealthStub(self._channel)
        end = time.monotonic() + timeout
        while True:
            try:
                if stub.Check(health_pb2.HealthCheckRequest(), timeout=1.0).status == \
                        health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            if time.monotonic() > end:
                raise TimeoutError(f"replay server at {self.address} not ready after {timeout} s")
            time.sleep(0.1)

    def insert(self, episodes: Sequence[Mapping[str, np.ndarray]],
               metadata: Mapping[str, str] | Sequence[Mapping[str, str]] | None = None,
               scores: Sequence[float] | None = None, timeout: float | None = None,
               insert_id: str | None = None, table: str = "") -> InsertResult:
        """Inserts episodes (dicts of arrays [T, ...]) in one all-or-nothing stream, exactly
        once: every attempt carries the same insert_id (a fresh one unless given; pass your
        own to retry across calls, e.g. after a DEADLINE_EXCEEDED). One round trip per call:
        an agent inserting an episode at a time should use `writer()`."""
        episodes = list(episodes)
        if metadata is None or isinstance(metadata, Mapping):
            metadata = [metadata or {}] * len(episodes)
        scores = [0.0] * len(episodes) if scores is None else list(scores)
        if not len(metadata) == len(scores) == len(episodes):
            raise ValueError(f"metadata ({len(metadata)}) and scores ({len(scores)}) need one "
                             f"entry per episode ({len(episodes)})")
        insert_id = insert_id or uuid.uuid4().hex
        # A retry needs a fresh request stream, so the call is rebuilt on each attempt.
        response = self._call(
            lambda **kw: self._insert_rpc(
                _requests(episodes, metadata, scores, insert_id, table), **kw),
            timeout=timeout)
        return InsertResult(response.episodes_received, response.episodes_admitted,
                            response.duplicate, list(response.episode_ids))

    def writer(self, table: str = "", max_queued: int = 256, max_batch: int = 64,
               timeout: float | None = None) -> "EpisodeWriter":
        """A background writer: `insert` returns at once, episodes go in batches."""
        return EpisodeWriter(self, table, max_queued, max_batch, timeout)

    def sample(self, batch_size: int, sequence_length: int, num_batches: int = 0,
               prefetch: int = 2, timeout_seconds: float = 0.0, max_message_bytes: int = 0,
               table: str = "", windows: str = "overlapping") -> "BatchIterator":
        """Batches (dicts of [B, L, ...] arrays, and per row `episode_id` and `episode_start`)
        read ahead by a background thread; the server runs at most `prefetch` batches ahead
        of what the caller has taken. windows: "overlapping" (sequence learners) or "inside"
        (transition learners; see replay.proto's Windows)."""
        if windows not in WINDOWS:
            raise ValueError(f"windows: {windows!r}; choose from {sorted(WINDOWS)}")
        if prefetch < 1:
            raise ValueError(f"prefetch: must be >= 1, got {prefetch}")
        request = replay_pb2.SampleSequencesRequest(
            batch_size=batch_size, sequence_length=sequence_length, num_batches=num_batches,
            timeout_seconds=timeout_seconds, max_message_bytes=max_message_bytes, table=table,
            windows=WINDOWS[windows], prefetch_batches=prefetch)
        return BatchIterator(self, request)

    def update_priorities(self, episode_ids: Sequence[int], scores: Sequence[float],
                          table: str = "") -> tuple[int, int]:
        """Sets episodes' scores (durably, all or nothing); returns (updated, missing)."""
        response = self._call(self._stub.UpdatePriorities, replay_pb2.UpdatePrioritiesRequest(
            table=table, episode_ids=episode_ids, scores=scores))
        return response.updated, response.missing

    def remove(self, episode_ids: Sequence[int], table: str = "") -> tuple[int, int]:
        """Removes episodes (durably); returns (removed, missing)."""
        response = self._call(self._stub.RemoveEpisodes, replay_pb2.RemoveEpisodesRequest(
            table=table, episode_ids=episode_ids))
        return response.removed, response.missing

    def reset(self, table: str = "") -> int:
        """Removes every episode of the table (durably); returns how many."""
        return self._call(self._stub.ResetTable,
                          replay_pb2.ResetTableRequest(table=table)).episodes_removed

    def info(self, group_by: str = "", table: str = "") -> dict:
        response = self._call(self._stub.GetInfo,
                              replay_pb2.GetInfoRequest(group_by=group_by, table=table))
        info = {name: getattr(response, name) for name in _SCALAR_INFO}
        info["tables"] = list(response.tables)
        info["signature"] = {s.name: FieldSpec(s.dtype, tuple(s.shape)) for s in response.signature}
        info["episodes_by_group"] = dict(response.episodes_by_group)
        info["steps_by_group"] = dict(response.steps_by_group)
        info["limits"] = {f.name: getattr(response.limits, f.name)
                          for f in response.limits.DESCRIPTOR.fields}
        return info

    def checkpoint(self, table: str = "") -> str:
        return self._call(self._stub.Checkpoint, replay_pb2.CheckpointRequest(table=table)).path

    def close(self) -> None:
        self._channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _requests(episodes, metadata, scores, insert_id: str, table: str) -> Iterator[bytes]:
    """Encodes lazily, so encoding overlaps sending; episodes are grouped into requests of
    about REQUEST_BYTES (a large episode goes alone); the first carries the insert_id and
    the table."""
    group, size, first = [], 0, True
    for fields, meta, score in zip(episodes, metadata, scores):
        parts = wire.encode_episode({k: np.asarray(v) for k, v in fields.items()}, meta, score)
        nbytes = sum(len(p) for p in parts)
        if group and size + nbytes > REQUEST_BYTES:
            yield wire.encode_insert_request(group, *((insert_id, table) if first else ()))
            group, size, first = [], 0, False
        group.append(parts)
        size += nbytes
    if group or first:
        yield wire.encode_insert_request(group, *((insert_id, table) if first else ()))


class BatchIterator:
    """Reassembles chunked batches in a background thread; iterate, then `close()`.

    It reads SampleStream and acknowledges each batch as the caller takes it, so
    the server runs at most `prefetch_batches` batches ahead (nothing stale piles
    up, and a queue table hands out at most that many more than are read). A
    stream the server drops as UNAVAILABLE is reopened with backoff (for the
    batches still owed, when a count was asked for). After `close()`, iteration
    stops.
    """

    _DONE = object()

    def __init__(self, client: ReplayClient, request: replay_pb2.SampleSequencesRequest):
        self._client, self._request = client, request
        self._queue: queue.Queue = queue.Queue()  # bounded by the server's pacing
        self._closed = False
        self._stream = None
        self._lock = threading.Lock()  # orders close() against opening a stream
        self._thread = threading.Thread(target=self._run, daemon=True, name="replay-prefetch")
        self._thread.start()

    def _run(self) -> None:
        delivered, failures, ending = 0, 0, self._DONE
        try:
            while True:
                remaining = self._request.num_batches - delivered if self._request.num_batches else 0
                request = replay_pb2.SampleSequencesRequest()
                request.CopyFrom(self._request)
                request.num_batches = remaining
                acks = queue.Queue()  # this stream's: a reopened one counts afresh
                with self._lock:
                    if self._closed:
                        return
                    self._stream = self._client._sample_rpc(_stream_requests(request, acks),
                                                            metadata=self._client._metadata)
                try:
                    for batch in self._batches(self._stream):
                        self._queue.put((batch, acks))
                        delivered, failures = delivered + 1, 0
                    break
                except grpc.RpcError as e:
                    if self._closed:
                        return
                    if e.code() != grpc.StatusCode.UNAVAILABLE or failures == self._client.retries:
                        raise
                    time.sleep(self._client.backoff * 2 ** failures)
                    failures += 1
                finally:
                    acks.put(None)  # ends the request side
        except BaseException as e:  # surfaced to the consumer, not lost in the thread
            ending = e
        finally:
            self._queue.put(ending)

    def _batches(self, stream) -> Iterator[dict[str, np.ndarray]]:
        batch = None
        for data in stream:
            chunk = wire.decode_sample_response(data)
            keys = {"episode_id": np.asarray(chunk.episode_ids, np.int64),
                    "episode_start": np.asarray(chunk.starts, np.int64)}
            if chunk.row_start == 0 and chunk.last_chunk:
                yield {**chunk.fields, **keys}  # one message: read-only views, no copy
                continue
            if chunk.row_start == 0:
                batch = {name: np.empty((self._request.batch_size, *a.shape[1:]), a.dtype)
                         for name, a in {**chunk.fields, **keys}.items()}
            for name, array in {**chunk.fields, **keys}.items():
                batch[name][chunk.row_start: chunk.row_start + len(array)] = array
            if chunk.last_chunk:
                yield batch

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self._closed:
            raise StopIteration
        item = self._queue.get()
        if item is self._DONE or isinstance(item, BaseException):
            self._queue.put(item)  # the stream has ended: every later call ends the same way
            if item is self._DONE:
                raise StopIteration
            raise item
        batch, acks = item
        acks.put(1)
        return batch

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._stream is not None:
                self._stream.cancel()
        self._thread.join(timeout=5)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _stream_requests(request: replay_pb2.SampleSequencesRequest,
                     acks: queue.Queue) -> Iterator[replay_pb2.SampleStreamRequest]:
    """SampleStream's requests: the request, then an acknowledgement per batch taken."""
    yield replay_pb2.SampleStreamRequest(request=request)
    while (taken := acks.get()) is not None:
        yield replay_pb2.SampleStreamRequest(batches_taken=taken)


class EpisodeWriter:
    """Inserts in the background: `insert` copies the episode into a queue and returns; a
    thread sends what is queued as one exactly-once stream of up to `max_batch` episodes.

    At most `max_queued` episodes wait (then `insert` blocks). A failed send is not
    retried beyond the client's own UNAVAILABLE retries: its error is raised by the next
    `insert`, `flush` or `close`, and its episodes, and those queued behind it until then,
    are dropped. Each send may take `timeout` seconds (None: no bound). `flush` waits until
    everything queued is sent and returns the ids given since the last flush, in order.
    """

    def __init__(self, client: ReplayClient, table: str, max_queued: int, max_batch: int,
                 timeout: float | None):
        if max_queued < 1 or max_batch < 1:
            raise ValueError(f"max_queued ({max_queued}) and max_batch ({max_batch}) must be >= 1")
        self._client, self._table, self._max_batch = client, table, max_batch
        self._timeout = timeout
        self._queue: queue.Queue = queue.Queue(maxsize=max_queued)
        self._error: BaseException | None = None
        self._ids: list[int] = []
        self._lock = threading.Lock()
        self._closed = False
        self._abandoned = False  # closed while a send was stuck: what is queued is dropped
        self._thread = threading.Thread(target=self._run, daemon=True, name="replay-writer")
        self._thread.start()

    def insert(self, episode: Mapping[str, np.ndarray], metadata: Mapping[str, str] | None = None,
               score: float = 0.0) -> None:
        """Queues a copy (the caller may reuse its arrays at once)."""
        self._raise_error()
        if self._closed:
            raise ValueError("insert: the writer is closed")
        copy = {name: np.array(array) for name, array in episode.items()}
        self._queue.put((copy, dict(metadata or {}), float(score)))

    def _run(self) -> None:
        while (item := self._queue.get()) is not None and not self._abandoned:
            batch = [item]
            while len(batch) < self._max_batch:
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    self._queue.put(None)  # stop after this batch
                    break
                batch.append(more)
            try:
                if self._error is None:
                    result = self._client.insert(
                        [b[0] for b in batch], [b[1] for b in batch], [b[2] for b in batch],
                        table=self._table, timeout=self._timeout)
                    with self._lock:
                        self._ids += result.ids
            except BaseException as e:  # raised in the caller's thread
                self._error = e
            finally:
                for _ in batch:
                    self._queue.task_done()

    def _raise_error(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def flush(self, timeout: float | None = None) -> list[int]:
        """Waits until every queued episode is sent (TimeoutError after `timeout` seconds);
        returns the ids given since the last flush."""
        end = None if timeout is None else time.monotonic() + timeout
        with self._queue.all_tasks_done:
            while self._queue.unfinished_tasks:
                remaining = None if end is None else end - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise TimeoutError(f"flush: {self._queue.unfinished_tasks} episodes not sent "
                                       f"after {timeout} s")
                self._queue.all_tasks_done.wait(remaining)
        self._raise_error()
        with self._lock:
            ids, self._ids = self._ids, []
        return ids

    def close(self, timeout: float | None = None) -> list[int]:
        """Flushes (raising like `flush`) and stops the thread."""
        if self._closed:
            return []
        end = None if timeout is None else time.monotonic() + timeout
        try:
            return self.flush(timeout)
        finally:
            self._closed = True
            try:
                self._queue.put_nowait(None)
            except queue.Full:  # a send is stuck (flush timed out): never wait on it here
                self._abandoned = True
            self._thread.join(None if end is None else max(0.0, end - time.monotonic()))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
