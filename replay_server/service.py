"""The gRPC face of the buffer: ReplayService, auth, health and reflection."""

import functools
import hmac
import itertools
import time
from concurrent import futures
from dataclasses import dataclass

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from replay_server import wire
from replay_server.buffer import ReplayBuffer, SampledRows
from replay_server.errors import InvalidArgument, ReplayError
from replay_server.proto import replay_pb2, replay_pb2_grpc
from replay_server.tensors import to_array

DEFAULT_CHUNK_BYTES = 1 << 20


class ReplayServicer(replay_pb2_grpc.ReplayServiceServicer):
    def __init__(self, buffer: ReplayBuffer, max_message_bytes: int, seed: int = 0):
        self.buffer = buffer
        self.max_message_bytes = max_message_bytes
        self._streams = itertools.count()
        self._seed = seed

    def InsertEpisodes(self, request_iterator, context):
        """Requests arrive as raw bytes (see wire.py) and are decoded into zero-copy views."""
        try:
            stream = self.buffer.insert_stream()
        except ReplayError as e:
            context.abort(e.code, str(e))
        try:
            number = 0
            for data in request_iterator:
                for episode in wire.decode_insert_request(data):
                    where = f"episodes[{number}]"
                    fields = {name: to_array(t, f"{where}.fields['{name}']")
                              for name, t in episode.fields.items()}
                    stream.add(fields, episode.metadata, episode.score, where)
                    number += 1
            received, admitted = stream.commit()
        except ReplayError as e:
            stream.discard()
            context.abort(e.code, str(e))
        except BaseException:
            stream.discard()
            raise
        return replay_pb2.InsertEpisodesResponse(episodes_received=received,
                                                 episodes_admitted=admitted)

    def SampleSequences(self, request, context):
        try:
            yield from self._sample(request, context)
        except ReplayError as e:
            context.abort(e.code, str(e))

    def _sample(self, request, context):
        for name in ("num_batches", "max_message_bytes", "timeout_seconds"):
            if getattr(request, name) < 0:
                raise InvalidArgument(f"{name}: must be >= 0, got {getattr(request, name)}")
        limit = min(request.max_message_bytes or DEFAULT_CHUNK_BYTES, self.max_message_bytes)
        rng = np.random.default_rng([self._seed, next(self._streams)])
        batches = range(request.num_batches) if request.num_batches else itertools.count()
        for batch_index in batches:
            deadline = _deadline(request.timeout_seconds, context)
            rows = self.buffer.sample(request.batch_size, request.sequence_length, rng,
                                      deadline, context.is_active, max_sequence_bytes=limit)
            try:
                row_bytes = self.buffer.sequence_bytes(request.sequence_length)
                yield from _chunks(rows, batch_index, limit, row_bytes)
            finally:
                rows.close()

    def GetInfo(self, request, context):
        info = self.buffer.info(request.group_by)
        signature = [replay_pb2.FieldSpec(name=name, dtype=spec.dtype, shape=spec.shape)
                     for name, spec in info.pop("signature").items()]
        return replay_pb2.GetInfoResponse(signature=signature, **info)

    def Checkpoint(self, request, context):
        return replay_pb2.CheckpointResponse(path=str(self.buffer.checkpoint()))


def _deadline(timeout_seconds: float, context) -> float | None:
    """The earlier of the batch's own timeout and the call's deadline, as a monotonic time."""
    candidates = [t for t in (timeout_seconds or None, context.time_remaining()) if t is not None]
    return time.monotonic() + min(candidates) if candidates else None


def _chunks(rows: SampledRows, batch_index: int, limit: int, row_bytes: int):
    """Encodes a batch as messages of at most about `limit` bytes, split by rows."""
    batch_size = len(rows.fds)
    per_message = max(1, limit // row_bytes)
    specs = rows.specs()
    for start in range(0, batch_size, per_message):
        stop = min(start + per_message, batch_size)
        yield wire.encode_sample_chunk(specs, stop - start, functools.partial(rows.read, start),
                                       batch_index, start, stop == batch_size)


def _handlers(servicer: ReplayServicer) -> grpc.GenericRpcHandler:
    """The service's handlers; the two bulk messages skip protobuf (de)serialisation."""
    methods = {
        "InsertEpisodes": grpc.stream_unary_rpc_method_handler(
            servicer.InsertEpisodes, request_deserializer=None,
            response_serializer=replay_pb2.InsertEpisodesResponse.SerializeToString),
        "SampleSequences": grpc.unary_stream_rpc_method_handler(
            servicer.SampleSequences,
            request_deserializer=replay_pb2.SampleSequencesRequest.FromString,
            response_serializer=None),
        "GetInfo": grpc.unary_unary_rpc_method_handler(
            servicer.GetInfo, request_deserializer=replay_pb2.GetInfoRequest.FromString,
            response_serializer=replay_pb2.GetInfoResponse.SerializeToString),
        "Checkpoint": grpc.unary_unary_rpc_method_handler(
            servicer.Checkpoint, request_deserializer=replay_pb2.CheckpointRequest.FromString,
            response_serializer=replay_pb2.CheckpointResponse.SerializeToString),
    }
    return grpc.method_handlers_generic_handler(wire.SERVICE, methods)


class BearerTokenInterceptor(grpc.ServerInterceptor):
    """Every RPC but the health check needs `authorization: Bearer TOKEN`: health probes from
    orchestrators (Kubernetes, load balancers) carry no credentials."""

    def __init__(self, token: str):
        self._expected = f"Bearer {token}".encode()

    def intercept_service(self, continuation, details):
        handler = continuation(details)
        if handler is None or details.method.startswith("/grpc.health.v1.Health/"):
            return handler
        sent = dict(details.invocation_metadata).get("authorization", "")
        if hmac.compare_digest(sent.encode(), self._expected):
            return handler
        return _denied(handler)


def _denied(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    def deny(request, context):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, "authorization: missing or wrong bearer token")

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
    workers: int = 16
    auth_token: str | None = None
    tls_cert: bytes | None = None
    tls_key: bytes | None = None
    seed: int = 0


class ReplayServer:
    """A started gRPC server around a buffer; `stop` drains it the graceful way."""

    def __init__(self, buffer: ReplayBuffer, options: ServerOptions):
        self.buffer = buffer
        channel_options = [("grpc.max_receive_message_length", options.max_message_bytes),
                  ("grpc.max_send_message_length", options.max_message_bytes),
                  ("grpc.so_reuseport", 0)]  # a second server on a busy port must fail, not share
        interceptors = [BearerTokenInterceptor(options.auth_token)] if options.auth_token else []
        self.server = grpc.server(futures.ThreadPoolExecutor(options.workers),
                                  options=channel_options, interceptors=interceptors)
        self.server.add_generic_rpc_handlers(
            (_handlers(ReplayServicer(buffer, options.max_message_bytes, options.seed)),))
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (wire.SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME), self.server)
        address = f"{options.host}:{options.port}"
        try:
            if options.tls_cert:
                credentials = grpc.ssl_server_credentials([(options.tls_key, options.tls_cert)])
                self.port = self.server.add_secure_port(address, credentials)
            else:
                self.port = self.server.add_insecure_port(address)
        except RuntimeError:
            self.port = 0
        if self.port == 0:
            raise OSError(f"port: cannot bind {address} (in use, or not an address of this host)")
        self.server.start()
        for name in ("", wire.SERVICE):
            self.health.set(name, health_pb2.HealthCheckResponse.SERVING)

    def stop(self, grace: float) -> None:
        """NOT_SERVING, refuse new inserts, let in-flight calls finish, snapshot, stop."""
        self.health.enter_graceful_shutdown()
        self.buffer.closing = True
        self.server.stop(grace).wait()
        self.buffer.close()
