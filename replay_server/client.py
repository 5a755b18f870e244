"""`ReplayClient`: the one way actors, the learner and other teams' agents talk to the server.

    client = ReplayClient("127.0.0.1:50051")
    client.insert([{"obs": obs, "action": action, "reward": reward, ...}], metadata={"task": "a"})
    for batch in client.sample(batch_size=16, sequence_length=64):  # prefetched in background
        ...  # dict of numpy arrays [B, L, ...], plus "valid" [B, L]
"""

import queue
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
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
                "samples_per_insert", "groups_omitted", "metadata_bytes")


@dataclass(frozen=True)
class InsertResult:
    received: int
    admitted: int
    duplicate: bool = False  # an earlier attempt with this insert_id was committed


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
        self._sample_rpc = self._channel.unary_stream(
            f"/{wire.SERVICE}/SampleSequences",
            request_serializer=replay_pb2.SampleSequencesRequest.SerializeToString,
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
               insert_id: str | None = None) -> InsertResult:
        """Inserts episodes (dicts of arrays [T, ...]) in one all-or-nothing stream, exactly
        once: every attempt carries the same insert_id (a fresh one unless given; pass your
        own to retry across calls, e.g. after a DEADLINE_EXCEEDED)."""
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
            lambda **kw: self._insert_rpc(_requests(episodes, metadata, scores, insert_id), **kw),
            timeout=timeout)
        return InsertResult(response.episodes_received, response.episodes_admitted,
                            response.duplicate)

    def sample(self, batch_size: int, sequence_length: int, num_batches: int = 0,
               prefetch: int = 4, timeout_seconds: float = 0.0,
               max_message_bytes: int = 0) -> "BatchIterator":
        """Batches (dicts of [B, L, ...] arrays) read ahead by a background thread."""
        request = replay_pb2.SampleSequencesRequest(
            batch_size=batch_size, sequence_length=sequence_length, num_batches=num_batches,
            timeout_seconds=timeout_seconds, max_message_bytes=max_message_bytes)
        return BatchIterator(self, request, prefetch)

    def info(self, group_by: str = "") -> dict:
        response = self._call(self._stub.GetInfo, replay_pb2.GetInfoRequest(group_by=group_by))
        info = {name: getattr(response, name) for name in _SCALAR_INFO}
        info["signature"] = {s.name: FieldSpec(s.dtype, tuple(s.shape)) for s in response.signature}
        info["episodes_by_group"] = dict(response.episodes_by_group)
        info["steps_by_group"] = dict(response.steps_by_group)
        info["limits"] = {f.name: getattr(response.limits, f.name)
                          for f in response.limits.DESCRIPTOR.fields}
        return info

    def checkpoint(self) -> str:
        return self._call(self._stub.Checkpoint, replay_pb2.CheckpointRequest()).path

    def close(self) -> None:
        self._channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _requests(episodes, metadata, scores, insert_id: str) -> Iterator[bytes]:
    """Encodes lazily, so encoding overlaps sending; episodes are grouped into requests of
    about REQUEST_BYTES (a large episode goes alone); the first carries the insert_id."""
    group, size, first = [], 0, True
    for fields, meta, score in zip(episodes, metadata, scores):
        parts = wire.encode_episode({k: np.asarray(v) for k, v in fields.items()}, meta, score)
        nbytes = sum(len(p) for p in parts)
        if group and size + nbytes > REQUEST_BYTES:
            yield wire.encode_insert_request(group, insert_id if first else "")
            group, size, first = [], 0, False
        group.append(parts)
        size += nbytes
    if group:
        yield wire.encode_insert_request(group, insert_id if first else "")


class BatchIterator:
    """Reassembles chunked batches in a background thread; iterate, then `close()`.

    A stream the server drops as UNAVAILABLE is reopened with backoff (for the
    batches still owed, when a count was asked for).
    """

    _DONE = object()

    def __init__(self, client: ReplayClient, request: replay_pb2.SampleSequencesRequest,
                 prefetch: int):
        self._client, self._request = client, request
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, prefetch))
        self._closed = False
        self._stream = None
        self._thread = threading.Thread(target=self._run, daemon=True, name="replay-prefetch")
        self._thread.start()

    def _run(self) -> None:
        delivered, failures = 0, 0
        try:
            while not self._closed:
                remaining = self._request.num_batches - delivered if self._request.num_batches else 0
                request = replay_pb2.SampleSequencesRequest()
                request.CopyFrom(self._request)
                request.num_batches = remaining
                self._stream = self._client._sample_rpc(request, metadata=self._client._metadata)
                try:
                    for batch in self._batches(self._stream):
                        self._put(batch)
                        delivered, failures = delivered + 1, 0
                    break
                except grpc.RpcError as e:
                    if self._closed:
                        return
                    if e.code() != grpc.StatusCode.UNAVAILABLE or failures == self._client.retries:
                        raise
                    time.sleep(self._client.backoff * 2 ** failures)
                    failures += 1
            self._put(self._DONE)
        except BaseException as e:  # surfaced to the consumer, not lost in the thread
            self._put(e)

    def _batches(self, stream) -> Iterator[dict[str, np.ndarray]]:
        batch = None
        for data in stream:
            chunk, _, row_start, last_chunk = wire.decode_sample_response(data)
            if row_start == 0 and last_chunk:
                yield chunk  # the whole batch in one message: read-only views, no copy
                continue
            if row_start == 0:
                batch = {name: np.empty((self._request.batch_size, *a.shape[1:]), a.dtype)
                         for name, a in chunk.items()}
            for name, array in chunk.items():
                batch[name][row_start: row_start + len(array)] = array
            if last_chunk:
                yield batch

    def _put(self, item) -> None:
        while not self._closed:
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        item = self._queue.get()
        if item is self._DONE or isinstance(item, BaseException):
            self._queue.put(item)  # the stream has ended: every later call ends the same way
            if item is self._DONE:
                raise StopIteration
            raise item
        return item

    def close(self) -> None:
        self._closed = True
        if self._stream is not None:
            self._stream.cancel()
        self._thread.join(timeout=5)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

