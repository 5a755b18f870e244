"""The gRPC face of the buffer (grpc.aio): ReplayService, auth, health and reflection.

The RPCs run as coroutines on one event loop thread; their blocking work
(decoding, disk writes, commits, reads) runs in two small thread pools, one for
inserts and checkpoints, one for sampling and GetInfo, so a burst of commits
waiting on fsync never delays a sample and the reverse. A sampler waiting on
the rate limiter waits on an asyncio event, holding no thread: any number of
them leave inserts, GetInfo, Checkpoint and health served.
"""

import asyncio
import functools
import hmac
import itertools
import logging
import math
import threading
import time
from concurrent import futures
from dataclasses import dataclass

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from google.protobuf.message import DecodeError
from grpc_reflection.v1alpha import reflection

from replay_server import wire
from replay_server.buffer import ReplayBuffer, SampledRows
from replay_server.errors import DeadlineExceeded, InvalidArgument, ReplayError, Unavailable
from replay_server.proto import replay_pb2
from replay_server.staging import InsertStream
from replay_server.tensors import clip, to_array

log = logging.getLogger("replay_server")
DEFAULT_CHUNK_BYTES = 1 << 20
MAX_DETAILS = 4096  # characters of an error message (gRPC refuses trailers over 16 KiB)
_WAIT_POLL = 1.0  # seconds between checks of a waiting sampler's deadline and cancellation


class ReplayServicer:
    def __init__(self, buffer: ReplayBuffer, options: "ServerOptions"):
        self.buffer = buffer
        self.max_message_bytes = options.max_message_bytes
        self._stall_seconds = options.stall_seconds
        self._max_calls, self._calls = options.max_concurrent_rpcs, 0
        self._streams = itertools.count()
        self._seed = options.seed
        self._loop = asyncio.get_running_loop()
        self._insert_pool = futures.ThreadPoolExecutor(options.workers, thread_name_prefix="insert")
        self._sample_pool = futures.ThreadPoolExecutor(options.workers, thread_name_prefix="sample")
        self._changed = asyncio.Event()
        buffer.on_change.append(lambda: self._loop.call_soon_threadsafe(self._wake_samplers))

    def _wake_samplers(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()

    async def _insert_work(self, fn, *args):
        return await self._loop.run_in_executor(self._insert_pool, functools.partial(fn, *args))

    async def _sample_work(self, fn, *args):
        return await self._loop.run_in_executor(self._sample_pool, functools.partial(fn, *args))

    async def InsertEpisodes(self, request_iterator, context):
        """Requests arrive as raw bytes (see wire.py) and are decoded into zero-copy views."""
        stream = None
        try:
            stream = self.buffer.insert_stream()
            number = 0
            async for data in request_iterator:
                number = await self._insert_work(self._stage, stream, data, number)
            received, admitted, duplicate = await self._insert_work(stream.commit)
        except Exception as e:
            if stream is not None:
                await self._insert_work(stream.discard)
            await _abort(context, e)
        except asyncio.CancelledError:  # the client went away; a commit under way completes
            if stream is not None:
                self._insert_pool.submit(stream.discard)
            raise
        return replay_pb2.InsertEpisodesResponse(
            episodes_received=received, episodes_admitted=admitted, duplicate=duplicate)

    def _stage(self, stream: InsertStream, data: bytes, number: int) -> int:
        """Validates and stages one request's episodes; returns the next episode number."""
        episodes, insert_id = wire.decode_insert_request(data)
        if insert_id:
            stream.set_insert_id(insert_id)
        if stream.duplicate_of:
            return number + len(episodes)  # a retry of a committed stream: nothing to stage
        for episode in episodes:
            where = f"episodes[{number}]"
            fields = {name: to_array(t, f"{where}.fields['{clip(name)}']")
                      for name, t in episode.fields.items()}
            stream.add(fields, episode.metadata, episode.score, where)
            number += 1
        return number

    async def SampleSequences(self, data, context):
        """A coroutine writing to the context, not an async generator: a cancelled call then
        raises CancelledError at the await, and `finally` closes the batch's files at once."""
        try:
            request = _parse(replay_pb2.SampleSequencesRequest, data)
            limit = self._check_sample_request(request)
            rng = np.random.default_rng([self._seed, next(self._streams)])
            batches = range(request.num_batches) if request.num_batches else itertools.count()
            for batch_index in batches:
                rows = await self._next_batch(request, rng, limit, context)
                reading = None  # a chunk being read: the files close once it is done
                try:
                    per_message = wire.max_rows_per_message(rows.specs(), limit)
                    for start in range(0, request.batch_size, per_message):
                        reading = self._sample_pool.submit(
                            _chunk, rows, batch_index, start, per_message, request.batch_size)
                        message = await asyncio.wrap_future(reading)
                        reading = None
                        await self._write(context, message)
                finally:
                    if reading is None:
                        rows.close()
                    else:
                        reading.add_done_callback(lambda _: rows.close())
        except Exception as e:
            await _abort(context, e)

    async def _write(self, context, message: bytes) -> None:
        """Sends one message; a client that takes none for --stall-seconds loses the call
        (its batch holds episode files, which other samplers need)."""
        try:
            await asyncio.wait_for(context.write(message), self._stall_seconds)
        except TimeoutError:
            raise DeadlineExceeded(f"stream: the client took no message for "
                                   f"{self._stall_seconds:g} s (--stall-seconds)") from None

    def counted(self, handler):
        """At most --max-concurrent-rpcs ReplayService calls at once (health is not counted,
        so probes still answer when clients fill the limit)."""
        @functools.wraps(handler)
        async def call(request, context):
            if self._calls >= self._max_calls:
                await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                                    f"server: {self._calls} calls in progress, at most "
                                    f"{self._max_calls} (--max-concurrent-rpcs)")
            self._calls += 1
            try:
                return await handler(request, context)
            finally:
                self._calls -= 1
        return call

    def _check_sample_request(self, request) -> int:
        """The request's bounds; returns its message size limit."""
        for name in ("num_batches", "max_message_bytes"):
            if getattr(request, name) < 0:
                raise InvalidArgument(f"{name}: must be >= 0, got {getattr(request, name)}")
        if not (math.isfinite(request.timeout_seconds) and request.timeout_seconds >= 0):
            raise InvalidArgument(f"timeout_seconds: must be finite and >= 0, "
                                  f"got {request.timeout_seconds}")
        self.buffer.check_sample_request(request.batch_size, request.sequence_length)
        return min(request.max_message_bytes or DEFAULT_CHUNK_BYTES, self.max_message_bytes)

    async def _next_batch(self, request, rng, limit: int, context) -> SampledRows:
        """Samples one batch, waiting (on an event, not a thread) while the rate limiter says so."""
        deadline = _deadline(request.timeout_seconds, context)
        while True:
            changed = self._changed  # taken first: a commit after this point wakes the wait
            work = self._sample_pool.submit(self.buffer.sample, request.batch_size,
                                            request.sequence_length, rng, limit)
            try:
                rows = await asyncio.wrap_future(work)
            except asyncio.CancelledError:  # the draw may finish anyway: close what it opened
                work.add_done_callback(_close_rows)
                raise
            if rows is not None:
                return rows
            reason = self.buffer.blocked_reason() or "a commit being journaled"
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise DeadlineExceeded(f"rate limiter: {reason}")
            try:
                await asyncio.wait_for(changed.wait(), min(remaining or _WAIT_POLL, _WAIT_POLL))
            except TimeoutError:
                pass
            if self.buffer.closing:
                raise Unavailable(f"sampling stopped while waiting: {reason}")

    async def GetInfo(self, data, context):
        try:
            request = _parse(replay_pb2.GetInfoRequest, data)
            info = await self._sample_work(self.buffer.info, request.group_by,
                                           self.max_message_bytes // 4)
        except Exception as e:
            await _abort(context, e)
        signature = [replay_pb2.FieldSpec(name=name, dtype=spec.dtype, shape=spec.shape)
                     for name, spec in info.pop("signature").items()]
        limits = replay_pb2.ServerLimits(max_message_bytes=self.max_message_bytes,
                                         **self.buffer.limits())
        return replay_pb2.GetInfoResponse(signature=signature, limits=limits, **info)

    async def Checkpoint(self, data, context):
        try:
            _parse(replay_pb2.CheckpointRequest, data)
            path = await self._insert_work(self.buffer.checkpoint)
        except Exception as e:
            await _abort(context, e)
        return replay_pb2.CheckpointResponse(path=str(path))

    def shutdown_pools(self) -> None:
        for pool in (self._insert_pool, self._sample_pool):
            pool.shutdown(wait=True)


def _close_rows(work: futures.Future) -> None:
    if not work.cancelled() and work.exception() is None and work.result() is not None:
        work.result().close()


def _parse(message_class, data: bytes):
    """Requests are parsed here, not by gRPC, so a malformed one is INVALID_ARGUMENT."""
    try:
        return message_class.FromString(data)
    except DecodeError as e:
        raise InvalidArgument(f"request: not a valid {message_class.__name__} ({e})") from None


async def _abort(context, error: Exception) -> None:
    """Answers with the error's status; anything else is a bug: logged, INTERNAL."""
    if isinstance(error, ReplayError):
        await context.abort(error.code, clip(str(error), MAX_DETAILS))
    log.exception("unexpected error", exc_info=error)
    await context.abort(grpc.StatusCode.INTERNAL,
                        f"internal error ({type(error).__name__}: {error}); see the server log")


def _deadline(timeout_seconds: float, context) -> float | None:
    """The earlier of the batch's own timeout and the call's deadline, as a monotonic time."""
    candidates = [t for t in (timeout_seconds or None, context.time_remaining()) if t is not None]
    return time.monotonic() + min(candidates) if candidates else None


def _chunk(rows: SampledRows, batch_index: int, start: int, per_message: int,
           batch_size: int) -> bytes:
    """Rows [start, start + per_message) of a batch as one message (reads from disk)."""
    stop = min(start + per_message, batch_size)
    return wire.encode_sample_chunk(rows.specs(), stop - start, functools.partial(rows.read, start),
                                    batch_index, start, stop == batch_size)


def _handlers(servicer: ReplayServicer) -> grpc.GenericRpcHandler:
    """The service's handlers. Requests arrive as bytes (see `_parse`); the two bulk messages
    skip protobuf altogether (wire.py)."""
    count = servicer.counted
    methods = {
        "InsertEpisodes": grpc.stream_unary_rpc_method_handler(
            count(servicer.InsertEpisodes),
            response_serializer=replay_pb2.InsertEpisodesResponse.SerializeToString),
        "SampleSequences": grpc.unary_stream_rpc_method_handler(count(servicer.SampleSequences)),
        "GetInfo": grpc.unary_unary_rpc_method_handler(
            count(servicer.GetInfo),
            response_serializer=replay_pb2.GetInfoResponse.SerializeToString),
        "Checkpoint": grpc.unary_unary_rpc_method_handler(
            count(servicer.Checkpoint),
            response_serializer=replay_pb2.CheckpointResponse.SerializeToString),
    }
    return grpc.method_handlers_generic_handler(wire.SERVICE, methods)


class BearerTokenInterceptor(grpc.aio.ServerInterceptor):
    """Every RPC but the health check needs `authorization: Bearer TOKEN`: health probes from
    orchestrators (Kubernetes, load balancers) carry no credentials."""

    def __init__(self, token: str):
        self._expected = f"Bearer {token}".encode()

    async def intercept_service(self, continuation, details):
        handler = await continuation(details)
        if handler is None or details.method.startswith("/grpc.health.v1.Health/"):
            return handler
        sent = dict(details.invocation_metadata or ()).get("authorization", "")
        if hmac.compare_digest(sent.encode(), self._expected):
            return handler
        return _denied(handler)


def _denied(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    async def deny(request, context):
        await context.abort(grpc.StatusCode.UNAUTHENTICATED,
                            "authorization: missing or wrong bearer token")

    kind = {(False, False): grpc.unary_unary_rpc_method_handler,
            (False, True): grpc.unary_stream_rpc_method_handler,
            (True, False): grpc.stream_unary_rpc_method_handler,
            (True, True): grpc.stream_stream_rpc_method_handler}
    make = kind[(handler.request_streaming, handler.response_streaming)]
    return make(deny, handler.request_deserializer, handler.response_serializer)


@dataclass
class ServerOptions:
    host: str = "127.0.0.1"
    port: int = 0
    max_message_bytes: int = 16 << 20
    workers: int = 8  # per pool (inserts, samples)
    max_concurrent_rpcs: int = 1024
    stall_seconds: float = 60.0
    auth_token: str | None = None
    tls_cert: bytes | None = None
    tls_key: bytes | None = None
    seed: int = 0


class ReplayServer:
    """A started gRPC server around a buffer, its event loop on a thread of its own;
    `stop` drains it the graceful way."""

    def __init__(self, buffer: ReplayBuffer, options: ServerOptions):
        self.buffer = buffer
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="grpc-aio",
                                        daemon=True)
        self._thread.start()
        try:
            self.port = self._run(self._start(options))
        except BaseException:
            self._close_loop()
            raise
        buffer.on_failed.append(lambda reason: asyncio.run_coroutine_threadsafe(
            self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING), self._loop))

    def _run(self, coroutine):
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop).result()

    async def _start(self, options: ServerOptions) -> int:
        channel_options = [("grpc.max_receive_message_length", options.max_message_bytes),
                           ("grpc.max_send_message_length", options.max_message_bytes),
                           ("grpc.so_reuseport", 0)]  # a second server on a busy port must fail
        interceptors = [BearerTokenInterceptor(options.auth_token)] if options.auth_token else []
        self.server = grpc.aio.server(options=channel_options, interceptors=interceptors)
        self.servicer = ReplayServicer(self.buffer, options)
        self.server.add_generic_rpc_handlers((_handlers(self.servicer),))
        self.health = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (wire.SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME), self.server)
        address = f"{options.host}:{options.port}"
        try:
            if options.tls_cert:
                credentials = grpc.ssl_server_credentials([(options.tls_key, options.tls_cert)])
                port = self.server.add_secure_port(address, credentials)
            else:
                port = self.server.add_insecure_port(address)
        except RuntimeError:
            port = 0
        if port == 0:
            raise OSError(f"port: cannot bind {address} (in use, or not an address of this host)")
        await self.server.start()
        await self._set_health(health_pb2.HealthCheckResponse.SERVING)
        return port

    async def _set_health(self, status) -> None:
        for name in ("", wire.SERVICE):
            await self.health.set(name, status)

    async def _stop(self, grace: float) -> None:
        await self.health.enter_graceful_shutdown()
        self.buffer.begin_closing()
        await self.server.stop(grace)

    def stop(self, grace: float) -> None:
        """NOT_SERVING, refuse new inserts, let in-flight calls finish, snapshot, stop.
        Raises ReplayError when the final snapshot cannot be written (the journal still holds
        every acknowledged episode)."""
        try:
            self._run(self._stop(grace))
            self.servicer.shutdown_pools()
        finally:
            self.buffer.on_change.clear()  # they call into the loop, which is closing
            self.buffer.on_failed.clear()
            self._close_loop()
        self.buffer.close()

    def _close_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join()
        self._loop.close()
