"""Fuzzes a live server's RPCs with hypothesis, as protobuf messages and as raw bytes.

Properties: every call answers within CALL_SECONDS with a status in ALLOWED_STATUSES (never
UNKNOWN or INTERNAL; UNAVAILABLE is documented only for a server shutting down, which these
are not); an OK insert counts every episode sent; a sampler the rate limiter holds back does
not spin. After the run the server answers its health check SERVING, holds no more fds than
before (plus FD_SLACK), still stores the episodes inserted before the fuzzing (by metadata
uid) and samples them.

Violations are collected over the whole run instead of stopping at the first, and reported
together, each with the smallest request seen (no shrinking: against a live server it is
slow, and a failure changes the server's state anyway).

    pytest tests/test_fuzz.py                     # CI: a fixed seed, ~60 s
    REPLAY_FUZZ_EXAMPLES=5000 REPLAY_FUZZ_SECONDS=1800 REPLAY_FUZZ_SEED=7 \\
        pytest tests/test_fuzz.py --timeout 0     # longer, and other inputs
"""

import collections
import math
import os
import re
import resource
import signal
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from hypothesis import HealthCheck, Phase, example, given, seed, settings
from hypothesis import strategies as st

from replay_server.proto import replay_pb2, replay_pb2_grpc
from replay_server.tensors import DTYPES

ALLOWED_STATUSES = frozenset({
    grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED,
    grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.DEADLINE_EXCEEDED,
    grpc.StatusCode.OUT_OF_RANGE})
EXAMPLES = int(os.environ.get("REPLAY_FUZZ_EXAMPLES", 1000))
SECONDS = float(os.environ.get("REPLAY_FUZZ_SECONDS", 45))
SEED = int(os.environ.get("REPLAY_FUZZ_SEED", 0))
CALL_SECONDS = 5.0
BLOCKED_CALL_SECONDS = 1.0
SERVER_ADDRESS_SPACE = 4 << 30  # a huge allocation fails with MemoryError, not the OOM killer
FD_SLACK = 32
SERVICE = "/replay.v1.ReplayService/"
INT32, INT64 = (-2**31, 2**31 - 1), (-2**63, 2**63 - 1)
SIGNATURE = {"obs": ("uint8", (3,)), "action": ("float32", (2,)), "reward": ("float32", ()),
             "is_first": ("bool", ())}
SEEDED = 8

pytestmark = pytest.mark.timeout(SECONDS + 240)


# ----- strategies

def extremes(low: int, high: int) -> st.SearchStrategy[int]:
    return st.one_of(st.integers(-2, 70), st.integers(low, high),
                     st.sampled_from([low, high, low + 1, high - 1, 2**15, 2**16, 10**6]))


DIMS = st.one_of(st.integers(0, 6), st.sampled_from([2**31 - 1, 2**32, 2**62, 2**63 - 1]),
                 st.integers(*INT64))
SHAPES = st.one_of(st.lists(DIMS, max_size=5),
                 st.lists(st.integers(0, 1), min_size=30, max_size=80))
DTYPE_NAMES = st.one_of(st.sampled_from(sorted(DTYPES)), st.text(max_size=10),
                        st.sampled_from(["complex64", "object", "float128", "<f4", "U8", "V4"]))
FLOATS = st.one_of(st.floats(), st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 1e308,
                                                 -1e308, 5e-324, -0.0]))
METADATA = st.dictionaries(st.text(max_size=12), st.one_of(
    st.text(max_size=40), st.integers(0, 300_000).map(lambda n: "m" * n)), max_size=4)


@st.composite
def tensors(draw, dtype=None, shape=None):
    dtype = draw(DTYPE_NAMES) if dtype is None else dtype
    shape = draw(SHAPES) if shape is None else shape
    itemsize = np.dtype(dtype).itemsize if dtype in DTYPES else 1
    right = math.prod(shape) * itemsize if all(d >= 0 for d in shape) else -1
    lengths = [n for n in (right, right - 1, right + 1) if 0 <= n <= 1 << 16]
    size = draw(st.sampled_from(lengths) if lengths and draw(st.booleans())
                else st.integers(0, 256))
    return replay_pb2.Tensor(dtype=dtype, shape=shape, data=draw(st.binary(min_size=size,
                                                                            max_size=size)))


@st.composite
def near_valid_episodes(draw):
    """The seeded signature with T steps, then a few fields changed, added or dropped."""
    steps = draw(st.one_of(st.integers(1, 40), st.sampled_from([0, 1, 2**16])))
    fields = {name: draw(tensors(dtype, [steps, *shape]))
              for name, (dtype, shape) in SIGNATURE.items()}
    for name in draw(st.lists(st.sampled_from([*SIGNATURE, "valid", "", "extra"]), max_size=2)):
        choice = draw(st.sampled_from(["replace", "drop", "dtype"]))
        if choice == "drop":
            fields.pop(name, None)
        elif choice == "dtype" and name in fields:
            fields[name] = draw(tensors(shape=list(fields[name].shape)))
        else:
            fields[name] = draw(tensors())
    return replay_pb2.Episode(fields=fields, metadata=draw(METADATA), score=draw(FLOATS))


EPISODES = st.one_of(near_valid_episodes(), st.builds(
    replay_pb2.Episode, fields=st.dictionaries(st.text(max_size=8), tensors(), max_size=3),
    metadata=METADATA, score=FLOATS))
INSERT_STREAMS = st.lists(st.builds(replay_pb2.InsertEpisodesRequest,
                                    episodes=st.lists(EPISODES, max_size=3)), max_size=3)
SAMPLE_REQUESTS = st.builds(
    replay_pb2.SampleSequencesRequest, batch_size=extremes(*INT32),
    sequence_length=extremes(*INT32), num_batches=extremes(*INT32),
    max_message_bytes=extremes(*INT64), timeout_seconds=FLOATS)


def varint(value: int) -> bytes:
    """Any non-negative int, also past 64 bits (a decoder must refuse those)."""
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    return bytes(out + bytes([value]))


def length_delimited(number: int, payload: bytes) -> bytes:
    return varint(number << 3 | 2) + varint(len(payload)) + payload


@st.composite
def crafted_insert_bytes(draw):
    """An InsertEpisodesRequest with one tensor whose dims are raw varints up to 2**70."""
    dims = draw(st.lists(st.one_of(st.integers(0, 4), st.integers(0, 2**70)), max_size=4))
    tensor = (length_delimited(1, draw(DTYPE_NAMES).encode())
              + length_delimited(2, b"".join(varint(d) for d in dims))
              + length_delimited(3, draw(st.binary(max_size=64))))
    entry = length_delimited(1, b"obs") + length_delimited(2, tensor)
    return length_delimited(1, length_delimited(1, entry))


def corrupted(message_bytes: st.SearchStrategy[bytes]) -> st.SearchStrategy[bytes]:
    """Valid encodings cut short, or with one byte changed."""
    @st.composite
    def corrupt(draw):
        data = draw(message_bytes)
        if not data:
            return data
        at = draw(st.integers(0, len(data) - 1))
        if draw(st.booleans()):
            return data[:at]
        return data[:at] + bytes([draw(st.integers(0, 255))]) + data[at + 1:]
    return corrupt()


RAW_INSERTS = st.lists(st.one_of(
    st.binary(max_size=200), crafted_insert_bytes(),
    corrupted(st.builds(replay_pb2.InsertEpisodesRequest, episodes=st.lists(
        near_valid_episodes(), max_size=2)).map(lambda m: m.SerializeToString()))),
    min_size=1, max_size=3)
RAW_REQUESTS = st.one_of(st.binary(max_size=64),
                         corrupted(SAMPLE_REQUESTS.map(lambda m: m.SerializeToString())))
CALLS = st.lists(st.one_of(
    st.tuples(st.just("insert"), INSERT_STREAMS), st.tuples(st.just("raw insert"), RAW_INSERTS),
    st.tuples(st.just("sample"), SAMPLE_REQUESTS), st.tuples(st.just("raw sample"), RAW_REQUESTS),
    st.tuples(st.just("info"), st.builds(replay_pb2.GetInfoRequest, group_by=st.text())),
    st.tuples(st.just("raw info"), RAW_REQUESTS)), min_size=1, max_size=4)


# ----- calls

class Fuzzer:
    """Makes the calls on one channel and collects violations: {kind: (size, description)}."""

    def __init__(self, server):
        self.server = server
        self.channel = grpc.insecure_channel(server.address, [
            ("grpc.max_receive_message_length", 64 << 20),
            ("grpc.max_send_message_length", 64 << 20)])
        self.violations: dict[tuple, tuple[int, str]] = {}

    def violation(self, kind: tuple, request, what: str) -> None:
        text = describe(request)
        if kind not in self.violations or len(text) < self.violations[kind][0]:
            self.violations[kind] = (len(text), f"{what}\n    request: {text}")

    def call(self, name: str, request, deadline: float = CALL_SECONDS,
             may_wait: bool = False) -> grpc.StatusCode:
        """`may_wait`: the call may rightly take until its deadline (a rate limiter's wait)."""
        rpc, send = {
            "insert": ("InsertEpisodes", lambda r: [m.SerializeToString() for m in r]),
            "raw insert": ("InsertEpisodes", list), "sample": ("SampleSequences", None),
            "raw sample": ("SampleSequences", bytes), "info": ("GetInfo", None),
            "raw info": ("GetInfo", bytes)}[name]
        data = send(request) if send else request.SerializeToString()
        start = time.monotonic()
        code, details, response = self._invoke(rpc, data, deadline)
        elapsed = time.monotonic() - start
        if code not in ALLOWED_STATUSES:
            self.violation((rpc, code.name, re.sub(r"\d+", "N", details[:60])), request,
                           f"{rpc}: {code.name}: {details[:300]}")
        if elapsed >= deadline - 0.05 and not may_wait:
            self.violation((rpc, "slow"), request, f"{rpc}: no answer within {deadline} s")
        if name == "insert" and code == grpc.StatusCode.OK:
            sent = sum(len(m.episodes) for m in request)
            received = replay_pb2.InsertEpisodesResponse.FromString(response).episodes_received
            if received != sent:
                self.violation((rpc, "count"), request, f"OK, but {received} of {sent} received")
        return code

    def _invoke(self, rpc: str, data, deadline: float):
        """(status, details, response bytes); a stream is read for two responses, then
        cancelled (OK)."""
        kind = {"InsertEpisodes": self.channel.stream_unary,
                "SampleSequences": self.channel.unary_stream}.get(rpc, self.channel.unary_unary)
        method = kind(SERVICE + rpc, request_serializer=None, response_deserializer=None)
        try:
            if rpc == "InsertEpisodes":
                return grpc.StatusCode.OK, "", method(iter(data), timeout=deadline)
            if rpc == "GetInfo":
                return grpc.StatusCode.OK, "", method(data, timeout=deadline)
            stream = method(data, timeout=deadline)
            for count, _ in enumerate(stream, 1):
                if count == 2:
                    stream.cancel()
                    return grpc.StatusCode.OK, "", b""
            return stream.code(), stream.details() or "", b""
        except grpc.RpcError as e:
            return e.code(), e.details() or "", b""


def describe(request) -> str:
    if isinstance(request, bytes):
        return f"raw {request[:120].hex()}{'...' if len(request) > 120 else ''} ({len(request)} B)"
    if isinstance(request, list):
        return "[" + ", ".join(describe(r) for r in request) + "]"
    if isinstance(request, replay_pb2.InsertEpisodesRequest):
        return "{episodes: [" + "; ".join(describe(e) for e in request.episodes) + "]}"
    if isinstance(request, replay_pb2.Episode):
        fields = ", ".join(f"{n!r}: {t.dtype!r} {list(t.shape)} {len(t.data)} B"
                           for n, t in request.fields.items())
        metadata = {k[:12]: len(v) for k, v in request.metadata.items()}
        return f"fields {{{fields}}} metadata lengths {metadata} score {request.score!r}"
    return f"{type(request).__name__}({str(request).strip()[:300]!r})"


def report(server, violations: dict) -> str:
    """The violations, and what the server's threads were doing (SIGABRT: faulthandler's
    dump), which shows where a call that did not answer is stuck."""
    lines = [f"{len(violations)} properties broken:",
             *(f"  {kind}: {text}" for kind, (_, text) in sorted(violations.items(),
                                                                  key=lambda kv: str(kv[0])))]
    if server.proc.poll() is None and any(k[-1] == "slow" for k in violations):
        lines.append("server threads:\n" + server.thread_dump())
    return "\n".join(lines)


def fuzz_settings(examples: int):
    return settings(max_examples=examples, deadline=None, database=None,
                    phases=[Phase.explicit, Phase.generate], print_blob=False,
                    suppress_health_check=list(HealthCheck))


# ----- the server

def episode(steps: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {name: rng.integers(0, 2, (steps, *shape)).astype(dtype)
            for name, (dtype, shape) in SIGNATURE.items()}


class Started:
    """A server capped at SERVER_ADDRESS_SPACE, its stderr drained into `log` (the pipe is
    64 KiB: a server that fills it blocks in its next log call)."""

    def __init__(self, start_server, *flags, capacity):
        self.server = start_server(*flags, capacity=capacity, env={"PYTHONFAULTHANDLER": "1"})
        self.proc, self.address = self.server.proc, self.server.address
        _, hard = resource.prlimit(self.proc.pid, resource.RLIMIT_AS)
        resource.prlimit(self.proc.pid, resource.RLIMIT_AS, (SERVER_ADDRESS_SPACE, hard))
        self.log = collections.deque(maxlen=400)
        self._reader = threading.Thread(target=self.log.extend, args=(self.proc.stderr,),
                                        daemon=True)
        self._reader.start()

    def client(self, **kwargs):
        return self.server.client(**kwargs)

    def thread_dump(self) -> str:
        """What the threads were doing (SIGABRT: faulthandler's dump)."""
        self.proc.send_signal(signal.SIGABRT)
        self.proc.wait(30)
        self._reader.join(10)
        text = "".join(self.log)
        return text[text.rfind("Fatal Python error"):]


def open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def cpu_seconds(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def hung(error: grpc.RpcError) -> tuple[str, ...]:
    return ("slow",) if error.code() == grpc.StatusCode.DEADLINE_EXCEEDED else ()


def check_healthy(server, fuzzer: Fuzzer, fds_before: int) -> None:
    if server.proc.poll() is not None:
        fuzzer.violation(("server", "exit"), b"", f"server exited with {server.proc.returncode}: "
                         + "".join(server.log)[-2000:])
        return
    try:
        health = health_pb2_grpc.HealthStub(fuzzer.channel).Check(
            health_pb2.HealthCheckRequest(), timeout=CALL_SECONDS)
        if health.status != health_pb2.HealthCheckResponse.SERVING:
            fuzzer.violation(("health",), b"", f"health {health.status} after the run")
    except grpc.RpcError as e:
        fuzzer.violation(("health", *hung(e)), b"", f"health check: {e.code().name} {e.details()}")
    time.sleep(0.5)  # cancelled streams close their files
    if (fds := open_fds(server.proc.pid)) > fds_before + FD_SLACK:
        fuzzer.violation(("fds",), b"", f"{fds} open fds after the run, {fds_before} before")


# ----- the tests

def test_fuzzed_requests_get_allowed_statuses_and_leave_the_data_intact(start_server):
    server = Started(start_server, "--max-message-mb", "2", capacity=10**9)
    rng = np.random.default_rng(0)
    with server.client() as client:
        client.insert([episode(20, rng) for _ in range(SEEDED)],
                      metadata=[{"uid": f"pre-fuzz-{i}"} for i in range(SEEDED)])
    fuzzer = Fuzzer(server)
    fds_before = open_fds(server.proc.pid)
    end = time.monotonic() + SECONDS * 0.75

    @seed(SEED)
    @fuzz_settings(EXAMPLES)
    @given(calls=CALLS)
    def fuzz(calls):
        for name, request in calls:
            if time.monotonic() < end and server.proc.poll() is None:
                fuzzer.call(name, request)

    fuzz()
    check_healthy(server, fuzzer, fds_before)
    if server.proc.poll() is None:
        check_seeded_data(server, fuzzer)
    fuzzer.channel.close()
    assert not fuzzer.violations, report(server, fuzzer.violations)


def check_seeded_data(server, fuzzer: Fuzzer) -> None:
    stub = replay_pb2_grpc.ReplayServiceStub(fuzzer.channel)
    try:
        info = stub.GetInfo(replay_pb2.GetInfoRequest(group_by="uid"), timeout=CALL_SECONDS)
        lost = [i for i in range(SEEDED) if info.episodes_by_group.get(f"pre-fuzz-{i}") != 1]
        if lost:
            fuzzer.violation(("seeded",), b"", f"pre-fuzz episodes {lost} no longer stored")
        request = replay_pb2.SampleSequencesRequest(batch_size=4, sequence_length=8, num_batches=1)
        if not list(stub.SampleSequences(request, timeout=CALL_SECONDS)):
            fuzzer.violation(("seeded",), b"", "no batch after the run")
    except grpc.RpcError as e:
        fuzzer.violation(("seeded", *hung(e)), b"", f"after the run: {e.code().name} {e.details()}")


def test_a_sampler_the_rate_limiter_holds_back_times_out_without_spinning(start_server):
    """min_steps above what is stored: every batch waits, for timeout_seconds or the call's
    deadline, whatever timeout_seconds holds."""
    server = Started(start_server, "--min-steps", "1000", capacity=1000)
    with server.client() as client:
        client.insert([episode(5, np.random.default_rng(0))])
    fuzzer = Fuzzer(server)
    fds_before = open_fds(server.proc.pid)
    end = time.monotonic() + SECONDS * 0.25

    @seed(SEED)
    @fuzz_settings(max(10, EXAMPLES // 25))
    @given(timeout_seconds=FLOATS, batch=st.integers(1, 64), length=st.integers(1, 64))
    @example(math.nan, 1, 1)
    @example(math.inf, 1, 1)
    @example(-math.inf, 1, 1)
    @example(-0.0, 1, 1)
    @example(5e-324, 1, 1)
    def fuzz(timeout_seconds, batch, length):
        if time.monotonic() > end or server.proc.poll() is not None:
            return
        request = replay_pb2.SampleSequencesRequest(batch_size=batch, sequence_length=length,
                                                    timeout_seconds=timeout_seconds)
        cpu, start = cpu_seconds(server.proc.pid), time.monotonic()
        code = fuzzer.call("sample", request, deadline=BLOCKED_CALL_SECONDS, may_wait=True)
        elapsed, busy = time.monotonic() - start, cpu_seconds(server.proc.pid) - cpu
        if code == grpc.StatusCode.OK:
            fuzzer.violation(("blocked", "OK"), request, "sampled past the rate limiter")
        if elapsed > BLOCKED_CALL_SECONDS + 1.0:
            fuzzer.violation(("blocked", "slow"), request, f"answered after {elapsed:.1f} s")
        if busy > 0.5 * elapsed + 0.1:
            fuzzer.violation(("blocked", "spin"), request,
                             f"the server used {busy:.2f} CPU s while waiting {elapsed:.2f} s")

    fuzz()
    check_healthy(server, fuzzer, fds_before)
    fuzzer.channel.close()
    assert not fuzzer.violations, report(server, fuzzer.violations)
