"""Hand-written protobuf wire codec for the two bulk messages, on the byte-exact contract.

Why not the protobuf library here: for a 1.2 MB pixel episode the library
copies the tensor bytes four times on the way out (tobytes, message
construction, ByteSize, nesting) and once more per `.data` read on the way in;
for 12.6 MB batches that was most of the cost (docs/bench). This module
encodes straight from numpy memory into one buffer and decodes into zero-copy
numpy views over the received bytes. Everything else (requests, GetInfo,
Checkpoint) uses the generated classes, and a test checks both directions
against the library, including field orders, unknown fields and unpacked
shapes that other encoders may produce.

Messages handled (see protos/replay/v1/replay.proto):
    InsertEpisodesRequest   encode (client), decode (server)
    SampleSequencesResponse encode (server), decode (client)
"""

import functools
import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from replay_server.errors import InvalidArgument
from replay_server.proto import replay_pb2
from replay_server.tensors import DTYPES, raw_bytes, wire_dtype

SERVICE = replay_pb2.DESCRIPTOR.services_by_name["ReplayService"].full_name

VARINT, FIXED64, LENGTH, FIXED32 = 0, 1, 2, 5
_DOUBLE = struct.Struct("<d")


def _varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # negative int64s are ten-byte two's complement
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _key(field: int, wire_type: int) -> bytes:
    return _varint(field << 3 | wire_type)


def _length_prefixed(field: int, size: int) -> bytes:
    return _key(field, LENGTH) + _varint(size)


def _string(field: int, text: str) -> bytes:
    data = text.encode()
    return _length_prefixed(field, len(data)) + data


# ----- decoding

def _read_varint(buf: memoryview, pos: int) -> tuple[int, int]:
    try:
        byte = buf[pos]
        if byte < 0x80:  # the common case: field keys, lengths and dims under 128
            return byte, pos + 1
        result, shift = byte & 0x7F, 7
        while shift < 70:
            byte = buf[pos + shift // 7]
            result |= (byte & 0x7F) << shift
            if byte < 0x80:
                return result, pos + shift // 7 + 1
            shift += 7
    except IndexError:
        pass
    raise InvalidArgument("request: malformed protobuf (truncated varint)")


def _fields(buf: memoryview) -> list[tuple[int, int, object]]:
    """(field number, wire type, value): an int for varints, a memoryview otherwise."""
    out, pos, end = [], 0, len(buf)
    while pos < end:
        key, pos = _read_varint(buf, pos)
        wire_type = key & 7
        if wire_type == VARINT:
            value, pos = _read_varint(buf, pos)
        elif wire_type == LENGTH:
            size, pos = _read_varint(buf, pos)
            value, pos = buf[pos:pos + size], pos + size
        elif wire_type in (FIXED64, FIXED32):
            size = 8 if wire_type == FIXED64 else 4
            value, pos = buf[pos:pos + size], pos + size
        else:
            raise InvalidArgument(f"request: malformed protobuf (wire type {wire_type})")
        if pos > end:
            raise InvalidArgument("request: malformed protobuf (truncated field)")
        out.append((key >> 3, wire_type, value))
    return out


def _signed(value: int) -> int:
    return value - (1 << 64) if value >= 1 << 63 else value


@dataclass
class TensorView:
    """A Tensor whose data is a view into the received bytes (duck-types replay_pb2.Tensor)."""
    dtype: str = ""
    shape: tuple[int, ...] = ()
    data: memoryview = memoryview(b"")


@dataclass
class EpisodeView:
    fields: dict[str, TensorView]
    metadata: dict[str, str]
    score: float


def _tensor(buf: memoryview) -> TensorView:
    tensor, shape = TensorView(), []
    for field, wire_type, value in _fields(buf):
        if field == 1 and wire_type == LENGTH:
            tensor.dtype = _text(value)
        elif field == 2 and wire_type == LENGTH:  # packed
            pos = 0
            while pos < len(value):
                dim, pos = _read_varint(value, pos)
                shape.append(_signed(dim))
        elif field == 2 and wire_type == VARINT:
            shape.append(_signed(value))
        elif field == 3 and wire_type == LENGTH:
            tensor.data = value
    tensor.shape = tuple(shape)
    return tensor


def _map_entry(buf: memoryview, parse_value: Callable) -> tuple[str, object]:
    key, value = "", parse_value(memoryview(b""))
    for field, wire_type, item in _fields(buf):
        if field == 1 and wire_type == LENGTH:
            key = _text(item)
        elif field == 2 and wire_type == LENGTH:
            value = parse_value(item)
    return key, value


def _text(buf: memoryview) -> str:
    """A proto3 string: valid UTF-8 or the request is refused (as the protobuf library does);
    replacing bad bytes would make distinct insert ids or field names equal."""
    try:
        return bytes(buf).decode()
    except UnicodeDecodeError:
        raise InvalidArgument("request: a string field (field name, dtype, metadata or "
                              "insert_id) is not valid UTF-8") from None


def _episode(buf: memoryview) -> EpisodeView:
    episode = EpisodeView({}, {}, 0.0)
    for field, wire_type, value in _fields(buf):
        if field == 1 and wire_type == LENGTH:
            name, tensor = _map_entry(value, _tensor)
            episode.fields[name] = tensor
        elif field == 2 and wire_type == LENGTH:
            name, text = _map_entry(value, _text)
            episode.metadata[name] = text
        elif field == 3 and wire_type == FIXED64:
            episode.score = _DOUBLE.unpack(value)[0]
    return episode


def decode_insert_request(data: bytes) -> tuple[list[EpisodeView], str, str]:
    """(episodes, insert_id, table)."""
    episodes, insert_id, table = [], "", ""
    for field, wire_type, value in _fields(memoryview(data)):
        if field == 1 and wire_type == LENGTH:
            episodes.append(_episode(value))
        elif field == 2 and wire_type == LENGTH:
            insert_id = _text(value)
        elif field == 3 and wire_type == LENGTH:
            table = _text(value)
    return episodes, insert_id, table


def _int64s(wire_type: int, value, out: list[int]) -> None:
    """Appends a repeated int64 field's values, packed or not."""
    if wire_type == VARINT:
        out.append(_signed(value))
        return
    pos = 0
    while pos < len(value):
        item, pos = _read_varint(value, pos)
        out.append(_signed(item))


@dataclass
class SampleChunk:
    fields: dict[str, np.ndarray]  # read-only views [rows, L, ...]
    batch_index: int
    row_start: int
    last_chunk: bool
    episode_ids: list[int]  # per row
    starts: list[int]


def decode_sample_response(data: bytes) -> SampleChunk:
    chunk = SampleChunk({}, 0, 0, False, [], [])
    fields = chunk.fields
    for field, wire_type, value in _fields(memoryview(data)):
        if field == 1 and wire_type == LENGTH:
            name, tensor = _map_entry(value, _tensor)
            if tensor.dtype not in DTYPES:
                raise ValueError(f"response field {name!r}: unknown dtype {tensor.dtype!r}")
            fields[name] = np.frombuffer(tensor.data, wire_dtype(tensor.dtype)).reshape(tensor.shape)
        elif field == 2 and wire_type == VARINT:
            chunk.batch_index = _signed(value)
        elif field == 3 and wire_type == VARINT:
            chunk.row_start = _signed(value)
        elif field == 4 and wire_type == VARINT:
            chunk.last_chunk = bool(value)
        elif field == 5 and wire_type in (VARINT, LENGTH):
            _int64s(wire_type, value, chunk.episode_ids)
        elif field == 6 and wire_type in (VARINT, LENGTH):
            _int64s(wire_type, value, chunk.starts)
    return chunk


# ----- encoding

def _tensor_header(dtype: str, shape: tuple[int, ...], nbytes: int) -> bytes:
    dims = b"".join(_varint(d) for d in shape)
    body = _string(1, dtype) + (_length_prefixed(2, len(dims)) + dims if dims else b"")
    return body + _length_prefixed(3, nbytes) if nbytes else body


def _field_entry_header(name: str, dtype: str, shape: tuple[int, ...], nbytes: int) -> bytes:
    """Map entry (key, Tensor) up to where the tensor's data bytes begin."""
    tensor = _tensor_header(dtype, shape, nbytes)
    entry = _string(1, name) + _length_prefixed(2, len(tensor) + nbytes) + tensor
    return _length_prefixed(1, len(entry) + nbytes) + entry


def encode_episode(fields: Mapping[str, np.ndarray], metadata: Mapping[str, str],
                   score: float) -> list:
    """An Episode's bytes as a list of parts (bytes and array memory), without copying data."""
    parts = []
    for name, array in fields.items():
        array = np.ascontiguousarray(array, wire_dtype(array.dtype.name))
        parts += [_field_entry_header(name, array.dtype.name, array.shape, array.nbytes),
                  raw_bytes(array)]
    for name, text in metadata.items():
        entry = _string(1, name) + _string(2, text)
        parts.append(_length_prefixed(2, len(entry)) + entry)
    if score:
        parts.append(_key(3, FIXED64) + _DOUBLE.pack(score))
    return parts


def encode_insert_request(episodes: list[list], insert_id: str = "", table: str = "") -> bytes:
    """One InsertEpisodesRequest from encode_episode parts: a single copy of the data."""
    parts = ([_string(2, insert_id)] if insert_id else []) + ([_string(3, table)] if table else [])
    for episode in episodes:
        parts += [_length_prefixed(1, sum(len(p) for p in episode)), *episode]
    return b"".join(parts)


def _packed(field: int, values: list[int]) -> bytes:
    """A packed repeated int64 field, its varints computed for all values at once."""
    if not values:
        return b""
    v = np.asarray(values, np.int64).view(np.uint64)[:, None]
    groups = (v >> (7 * np.arange(10, dtype=np.uint64))) & np.uint64(0x7F)  # [N, 10]
    nonzero = groups != 0
    count = np.where(nonzero.any(1), 10 - np.argmax(nonzero[:, ::-1], 1), 1)  # bytes per value
    keep = np.arange(10) < count[:, None]
    more = np.arange(10) < (count - 1)[:, None]  # the continuation bit on all but the last
    data = (groups.astype(np.uint8) | (more * 0x80).astype(np.uint8))[keep].tobytes()
    return _length_prefixed(field, len(data)) + data


def encode_sample_chunk(specs: Mapping[str, tuple[str, tuple[int, ...]]], rows: int,
                        fill: Callable[[dict[str, np.ndarray]], None], batch_index: int,
                        row_start: int, last_chunk: bool, episode_ids: list[int],
                        starts: list[int]) -> bytes:
    """A SampleSequencesResponse whose field arrays [rows, *shape] `fill` writes in place."""
    headers, total = _chunk_layout(tuple(specs.items()), rows)
    trailer = (_key(2, VARINT) + _varint(batch_index) + _key(3, VARINT) + _varint(row_start)
               + (_key(4, VARINT) + b"\x01" if last_chunk else b"")
               + _packed(5, episode_ids) + _packed(6, starts))
    buffer = np.empty(total + len(trailer), np.uint8)
    views = {}
    for name, dtype, shape, header, pos, size in headers:
        buffer[pos - len(header):pos] = header
        views[name] = buffer[pos:pos + size].view(wire_dtype(dtype)).reshape(rows, *shape)
    buffer[total:] = np.frombuffer(trailer, np.uint8)
    fill(views)
    return buffer.tobytes()


# batch_index and row_start varints, last_chunk, and the two packed fields' keys and lengths
_MAX_TRAILER = 2 * (1 + 10) + 2 + 2 * (1 + 10)
_MAX_ROW_KEYS = 2 * 10  # per row: its episode id and start, as varints


def sample_message_bytes(specs: Mapping[str, tuple[str, tuple[int, ...]]], rows: int) -> int:
    """An upper bound on the size of a SampleSequencesResponse of `rows` rows."""
    return _chunk_layout(tuple(specs.items()), rows)[1] + _MAX_TRAILER + rows * _MAX_ROW_KEYS


def max_rows_per_message(specs: Mapping[str, tuple[str, tuple[int, ...]]], limit: int) -> int:
    """The most rows whose message, framing included, fits in `limit` bytes (0: not even one)."""
    return _max_rows(tuple(specs.items()), limit)


@functools.lru_cache(maxsize=256)
def _max_rows(items: tuple, limit: int) -> int:
    fixed = _chunk_layout(items, 0)[1] + _MAX_TRAILER
    row = sum(math.prod(shape) * np.dtype(dtype).itemsize for _, (dtype, shape) in items)
    row += _MAX_ROW_KEYS
    rows = (limit - fixed) // row
    while rows > 0 and _chunk_layout(items, rows)[1] + _MAX_TRAILER + rows * _MAX_ROW_KEYS > limit:
        rows -= 1
    return max(0, rows)


@functools.lru_cache(maxsize=256)
def _chunk_layout(specs: tuple, rows: int) -> tuple[list, int]:
    """Per field: (name, dtype, shape, header bytes, data offset, data size); and the total."""
    headers, pos = [], 0
    for name, (dtype, shape) in specs:
        size = rows * math.prod(shape) * np.dtype(dtype).itemsize
        header = np.frombuffer(_field_entry_header(name, dtype, (rows, *shape), size), np.uint8)
        pos += len(header)
        headers.append((name, dtype, shape, header, pos, size))
        pos += size
    return headers, pos
