"""The gRPC face of the tables (grpc.aio): ReplayService, auth, health and reflection.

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
from collections.abc import Callable
from dataclasses import dataclass

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from google.protobuf.message import DecodeError
from grpc_reflection.v1alpha import reflection

from replay_server import wire
from replay_server.batches import SampledRows
from replay_server.buffer import ReplayBuffer
from replay_server.errors import (DeadlineExceeded, InvalidArgument, NotFound, ReplayError,
                                  Unavailable)
from replay_server.proto import replay_pb2
from replay_server.staging import InsertStream
from replay_server.tensors import clip, to_array

log = logging.getLogger("replay_server")
DEFAULT_CHUNK_BYTES = 1 << 20
DEFAULT_PREFETCH, MAX_PREFETCH = 2, 64  # SampleStream batches sent ahead of acknowledgements
MAX_DETAILS = 4096  # characters of an error message (gRPC refuses trailers over 16 KiB)
_WAIT_POLL = 1.0  # seconds between checks of a waiting sampler's deadline and cancellation


class ReplayServicer:
    def __init__(self, tables: dict[str, ReplayBuffer], options: "ServerOptions"):
        self.tables = tables
        self.max_message_bytes = options.max_message_bytes
        self._stall_seconds = options.stall_seconds
        self._max_calls, self._calls = options.max_concurrent_rpcs, 0
        self._streams = itertools.count()
        self._seed = options.seed
        self._loop = asyncio.get_running_loop()
        self._insert_pool = futures.ThreadPoolExecutor(options.workers, thread_name_prefix="insert")
        self._sample_pool = futures.ThreadPoolExecutor(options.workers, thread_name_prefix="sample")
        self._changed = asyncio.Event()
        self._credits: set[Credit] = set()
        self._rejections = RejectionLog()
        self.draining = False  # set when shutdown begins; calls started before it go on
        for table in tables.values():
            table.on_change.append(lambda: self._loop.call_soon_threadsafe(self._wake_samplers))

    def _table(self, name: str) -> ReplayBuffer:
        try:
            return self.tables[name]
        except KeyError:
            raise NotFound(f"table: no table {clip(name)!r} on this server; it holds "
                           f"{sorted(self.tables)}") from None

    async def _abort(self, context, error: Exception) -> None:
        self._rejections.note(context, error)
        await _abort(context, error)

    def _wake_samplers(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()
        for credit in self._credits:  # streams waiting for acknowledgements see a shutdown
            credit.wake()

    async def _insert_work(self, fn, *args):
        return await self._loop.run_in_executor(self._insert_pool, functools.partial(fn, *args))

    async def _sample_work(self, fn, *args):
        return await self._loop.run_in_executor(self._sample_pool, functools.partial(fn, *args))

    async def InsertEpisodes(self, request_iterator, context):
        """Requests arrive as raw bytes (see wire.py) and are decoded into zero-copy views;
        the first names the table."""
        stream, staging = None, None
        opened: list[InsertStream] = []  # the stream once the first request opens it
        in_flight = not self.draining
        try:
            number = 0
            async for data in request_iterator:
                staging = self._insert_pool.submit(self._stage, stream, data, number, in_flight,
                                                   opened.append)
                stream, number = await asyncio.wrap_future(staging)
                staging = None
            committed = await self._insert_work(stream.commit) if stream else None
        except Exception as e:
            if stream is not None:
                await self._insert_work(stream.discard)
            await self._abort(context, e)
        except asyncio.CancelledError:  # the client went away; a commit under way completes
            if staging is not None:  # it may open the stream: discard what it returns
                staging.add_done_callback(_discard_staged)
            if stream := stream or next(iter(opened), None):  # also mid-way through its request
                self._insert_pool.submit(stream.discard)
            raise
        if committed is None:
            return replay_pb2.InsertEpisodesResponse()
        return replay_pb2.InsertEpisodesResponse(
            episodes_received=committed.received, episodes_admitted=committed.admitted,
            duplicate=committed.duplicate, episode_ids=committed.ids)

    def _stage(self, stream: InsertStream | None, data: bytes, number: int, in_flight: bool,
               opened: Callable[[InsertStream], None]) -> tuple[InsertStream, int]:
        """Validates and stages one request's episodes (the first request opens the stream on
        its table, `in_flight`: even while the server drains, and tells `opened`); returns the
        stream and the next episode number."""
        episodes, insert_id, table = wire.decode_insert_request(data)
        if stream is not None:
            if table and table != stream.buffer.name:
                raise InvalidArgument(f"table: {clip(table)!r} differs from the stream's first "
                                      f"{stream.buffer.name!r}")
            return stream, self._stage_into(stream, episodes, insert_id, number)
        stream = self._table(table).insert_stream(started_before_closing=in_flight)
        opened(stream)
        try:
            return stream, self._stage_into(stream, episodes, insert_id, number)
        except BaseException:  # the caller never sees this stream
            stream.discard()
            raise

    def _stage_into(self, stream: InsertStream, episodes, insert_id: str, number: int) -> int:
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
        try:
            request = _parse(replay_pb2.SampleSequencesRequest, data)
            await self._send_batches(request, context, credit=None)
        except Exception as e:
            await self._abort(context, e)

    async def SampleStream(self, request_iterator, context):
        """SampleSequences paced by the client: at most prefetch_batches batches beyond those
        it has acknowledged (`Credit`)."""
        acks = None
        try:
            first = await anext(aiter(request_iterator), None)
            if first is None:
                return
            request = _parse(replay_pb2.SampleStreamRequest, first).request
            depth = request.prefetch_batches or DEFAULT_PREFETCH
            if not 0 < depth <= MAX_PREFETCH:
                raise InvalidArgument(f"prefetch_batches: must be in [0, {MAX_PREFETCH}], "
                                      f"got {request.prefetch_batches}")
            credit = Credit(depth, lambda: self._table(request.table).closing)
            self._credits.add(credit)
            acks = asyncio.ensure_future(credit.read_acks(request_iterator))
            await self._send_batches(request, context, credit)
        except Exception as e:
            await self._abort(context, e)
        finally:
            if acks is not None:
                acks.cancel()
                self._credits.discard(credit)

    async def _send_batches(self, request, context, credit: "Credit | None") -> None:
        """Writes to the context, not an async generator: a cancelled call then raises
        CancelledError at the await, and `finally` closes the batch's files at once."""
        table = self._table(request.table)
        limit = self._check_sample_request(table, request)
        inside = request.windows == replay_pb2.WINDOWS_INSIDE
        rng = np.random.default_rng([self._seed, next(self._streams)])
        batches = range(request.num_batches) if request.num_batches else itertools.count()
        for batch_index in batches:
            if credit is not None and not await credit.take():
                return  # the client closed its side and has taken what it allowed
            rows = await self._next_batch(table, request, inside, rng, limit, batch_index, context)
            if isinstance(rows, bytes):  # one message, already read and encoded
                await self._write(context, rows)
                continue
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

    async def _write(self, context, message: bytes) -> None:
        """Sends one message; a client that takes none for --stall-seconds loses the call
        (its batch holds episode files, which other samplers need)."""
        try:
            async with asyncio.timeout(self._stall_seconds):
                await context.write(message)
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

    def _check_sample_request(self, table: ReplayBuffer, request) -> int:
        """The request's bounds; returns its message size limit."""
        for name in ("num_batches", "max_message_bytes"):
            if getattr(request, name) < 0:
                raise InvalidArgument(f"{name}: must be >= 0, got {getattr(request, name)}")
        if not (math.isfinite(request.timeout_seconds) and request.timeout_seconds >= 0):
            raise InvalidArgument(f"timeout_seconds: must be finite and >= 0, "
                                  f"got {request.timeout_seconds}")
        if request.windows not in replay_pb2.Windows.values():
            raise InvalidArgument(f"windows: unknown value {request.windows}; choose from "
                                  f"{dict(replay_pb2.Windows.items())}")
        table.check_sample_request(request.batch_size, request.sequence_length)
        return min(request.max_message_bytes or DEFAULT_CHUNK_BYTES, self.max_message_bytes)

    async def _next_batch(self, table: ReplayBuffer, request, inside: bool, rng, limit: int,
                          batch_index: int, context) -> SampledRows | bytes:
        """Samples one batch, waiting (on an event, not a thread) while the rate limiter says so;
        a batch that fits in one message comes back as that message."""
        deadline = _deadline(request.timeout_seconds, context)
        while True:
            changed = self._changed  # taken first: a commit after this point wakes the wait
            work = self._sample_pool.submit(_draw, table, request, inside, rng, limit, batch_index)
            try:
                rows = await asyncio.wrap_future(work)
            except asyncio.CancelledError:  # the draw may finish anyway: close what it opened
                work.add_done_callback(_close_rows)
                raise
            if rows is not None:
                return rows
            reason = table.waiting_reason(request.batch_size, request.sequence_length, inside)
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise DeadlineExceeded(f"sampling waited: {reason}")
            try:
                await asyncio.wait_for(changed.wait(), min(remaining or _WAIT_POLL, _WAIT_POLL))
            except TimeoutError:
                pass
            if table.closing:
                raise Unavailable(f"sampling stopped while waiting: {reason}")

    async def GetInfo(self, data, context):
        try:
            request = _parse(replay_pb2.GetInfoRequest, data)
            table = self._table(request.table)
            info = await self._sample_work(table.info, request.group_by,
                                           self.max_message_bytes // 4)
            signature = [replay_pb2.FieldSpec(name=name, dtype=spec.dtype, shape=spec.shape)
                         for name, spec in info.pop("signature").items()]
            limits = replay_pb2.ServerLimits(max_message_bytes=self.max_message_bytes,
                                             max_prefetch_batches=MAX_PREFETCH, **table.limits())
            return replay_pb2.GetInfoResponse(signature=signature, limits=limits,
                                              table=request.table, tables=sorted(self.tables),
                                              **info)
        except Exception as e:
            await self._abort(context, e)

    async def _table_work(self, data: bytes, context, request_class, work):
        """Parses a request naming a table and runs work(table, request) in the insert pool
        (these calls write the table's journal)."""
        try:
            request = _parse(request_class, data)
            return await self._insert_work(work, self._table(request.table), request)
        except Exception as e:
            await self._abort(context, e)

    async def Checkpoint(self, data, context):
        path = await self._table_work(data, context, replay_pb2.CheckpointRequest,
                                      lambda table, _: table.checkpoint())
        return replay_pb2.CheckpointResponse(path=str(path))

    async def UpdatePriorities(self, data, context):
        updated, missing = await self._table_work(
            data, context, replay_pb2.UpdatePrioritiesRequest,
            lambda table, r: table.update_priorities(list(r.episode_ids), list(r.scores)))
        return replay_pb2.UpdatePrioritiesResponse(updated=updated, missing=missing)

    async def RemoveEpisodes(self, data, context):
        removed, missing = await self._table_work(
            data, context, replay_pb2.RemoveEpisodesRequest,
            lambda table, r: table.remove_episodes(list(r.episode_ids)))
        return replay_pb2.RemoveEpisodesResponse(removed=removed, missing=missing)

    async def ResetTable(self, data, context):
        removed = await self._table_work(data, context, replay_pb2.ResetTableRequest,
                                         lambda table, _: table.reset())
        return replay_pb2.ResetTableResponse(episodes_removed=removed)

    def shutdown_pools(self) -> None:
        for pool in (self._insert_pool, self._sample_pool):
            pool.shutdown(wait=True)


class Credit:
    """SampleStream's pacing: a batch may start while fewer than `depth` sent batches are
    unacknowledged; once the client has closed its side, the stream ends when the credit
    runs out, and when `closing()` turns true (shutdown; `wake` re-checks) at once."""

    def __init__(self, depth: int, closing: Callable[[], bool]):
        self.depth = depth
        self._closing = closing
        self.started = self.acknowledged = 0
        self._ended = False
        self._error: ReplayError | None = None
        self._event = asyncio.Event()

    async def read_acks(self, request_iterator) -> None:
        try:
            async for data in request_iterator:
                taken = _parse(replay_pb2.SampleStreamRequest, data).batches_taken
                if not 0 < taken <= self.started - self.acknowledged:
                    raise InvalidArgument(
                        f"batches_taken: must be >= 1 and acknowledge no more than were sent; "
                        f"{taken} would make {self.acknowledged + taken}, {self.started} were sent")
                self.acknowledged += taken
                self._event.set()
        except ReplayError as e:
            self._error = e
        finally:
            self._ended = True
            self._event.set()

    async def take(self) -> bool:
        """Waits until a batch may start; False once none will be allowed again."""
        while True:
            if self._error is not None:
                raise self._error
            if self._closing():
                raise Unavailable("the server is shutting down")
            if self.started < self.acknowledged + self.depth:
                self.started += 1
                return True
            if self._ended:
                return False
            self._event.clear()
            await self._event.wait()

    def wake(self) -> None:
        self._event.set()


class RejectionLog:
    """Logs refused requests (status, peer, message) for operators, at most one line
    per status every `interval` seconds, with a count of those not shown."""

    def __init__(self, interval: float = 10.0):
        self.interval = interval
        self._last: dict[grpc.StatusCode, float] = {}
        self._suppressed: dict[grpc.StatusCode, int] = {}

    def note(self, context, error: Exception) -> None:
        if not isinstance(error, ReplayError):
            return  # logged as a bug by _abort
        now, code = time.monotonic(), error.code
        if now - self._last.get(code, -math.inf) < self.interval:
            self._suppressed[code] = self._suppressed.get(code, 0) + 1
            return
        suppressed = self._suppressed.pop(code, 0)
        self._last[code] = now
        log.warning("refused %s from %s: %s%s", code.name, context.peer(), clip(str(error), 300),
                    f" ({suppressed} more {code.name} since the last such line)" if suppressed else "")


def _discard_staged(work: futures.Future) -> None:
    if not work.cancelled() and work.exception() is None:
        work.result()[0].discard()


def _draw(table: ReplayBuffer, request, inside: bool, rng, limit: int,
          batch_index: int) -> SampledRows | bytes | None:
    """`table.sample`, and when the batch fits in one message, that message too: one thread
    hop per batch instead of two, most of a small batch's overhead."""
    rows = table.sample(request.batch_size, request.sequence_length, rng, limit, inside)
    if rows is None or wire.max_rows_per_message(rows.specs(), limit) < request.batch_size:
        return rows
    try:
        return _chunk(rows, batch_index, 0, request.batch_size, request.batch_size)
    finally:
        rows.close()


def _close_rows(work: futures.Future) -> None:
    if not work.cancelled() and work.exception() is None and \
            isinstance(work.result(), SampledRows):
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
                                    batch_index, start, stop == batch_size,
                                    rows.ids[start:stop], rows.starts[start:stop])


def _handlers(servicer: ReplayServicer) -> grpc.GenericRpcHandler:
    """The service's handlers. Requests arrive as bytes (see `_parse`); the two bulk messages
    skip protobuf altogether (wire.py)."""
    count = servicer.counted
    methods = {
        "InsertEpisodes": grpc.stream_unary_rpc_method_handler(
            count(servicer.InsertEpisodes),
            response_serializer=replay_pb2.InsertEpisodesResponse.SerializeToString),
        "SampleSequences": grpc.unary_stream_rpc_method_handler(count(servicer.SampleSequences)),
        "SampleStream": grpc.stream_stream_rpc_method_handler(count(servicer.SampleStream)),
        **{name: grpc.unary_unary_rpc_method_handler(
            count(getattr(servicer, name)),
            response_serializer=getattr(replay_pb2, f"{name}Response").SerializeToString)
           for name in ("GetInfo", "Checkpoint", "UpdatePriorities", "RemoveEpisodes",
                        "ResetTable")},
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
    """A started gRPC server around its tables, its event loop on a thread of its own;
    `stop` drains it the graceful way."""

    def __init__(self, tables: dict[str, ReplayBuffer], options: ServerOptions):
        self.tables = tables
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="grpc-aio",
                                        daemon=True)
        self._thread.start()
        self.servicer: ReplayServicer | None = None
        try:
            self.port = self._run(self._start(options))
        except BaseException:
            self._detach()
            self._close_loop()
            if self.servicer is not None:
                self.servicer.shutdown_pools()
            raise
        for table in tables.values():  # a table that stops writing fails the whole server's health
            table.on_failed.append(lambda reason: asyncio.run_coroutine_threadsafe(
                self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING), self._loop))

    def _run(self, coroutine):
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop).result()

    async def _start(self, options: ServerOptions) -> int:
        channel_options = [("grpc.max_receive_message_length", options.max_message_bytes),
                           ("grpc.max_send_message_length", options.max_message_bytes),
                           ("grpc.so_reuseport", 0)]  # a second server on a busy port must fail
        interceptors = [BearerTokenInterceptor(options.auth_token)] if options.auth_token else []
        self.server = grpc.aio.server(options=channel_options, interceptors=interceptors)
        self.servicer = ReplayServicer(self.tables, options)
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
        self.servicer.draining = True
        for table in self.tables.values():
            table.begin_closing()
        await self.server.stop(grace)

    def stop(self, grace: float) -> None:
        """NOT_SERVING, refuse new inserts, let in-flight calls finish, snapshot, stop.
        Raises ReplayError when a table's final snapshot cannot be written (its journal still
        holds every acknowledged episode)."""
        try:
            self._run(self._stop(grace))
            self.servicer.shutdown_pools()
        finally:
            self._detach()
            self._close_loop()
        close_tables(self.tables)

    def _detach(self) -> None:
        for table in self.tables.values():
            table.on_change.clear()  # they call into the loop, which is closing
            table.on_failed.clear()

    def _close_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join()
        self._loop.close()


def close_tables(tables: dict[str, ReplayBuffer]) -> None:
    """Closes every table (each writes its final snapshot); raises the first failure after
    trying them all."""
    failures = []
    for name, table in tables.items():
        try:
            table.close()
        except ReplayError as e:
            failures.append(type(e)(f"table {name!r}: {e}"))
    if failures:
        raise failures[0]
