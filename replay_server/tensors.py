"""Episodes as dicts of numpy arrays: wire conversion, signatures and validation.

Shapes: an episode field is [T, *trailing]; a sampled batch field is [B, L, *trailing].
"""

import math
from dataclasses import dataclass

import numpy as np

from replay_server.errors import InvalidArgument
from replay_server.proto import replay_pb2

DTYPES = frozenset({
    "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
    "float16", "float32", "float64", "bool",
})
# Added to every sampled batch (the padding mask; and, by the Python client, each row's
# episode id and start step), so no episode may carry a field of these names.
VALID_FIELD = "valid"
RESERVED_FIELDS = (VALID_FIELD, "episode_id", "episode_start")
# Shape bounds: more dimensions than any real field has, or dimensions whose product (zeros
# aside) no array could have, are refused before they can fix a signature.
MAX_DIMS = 8
MAX_DIM = 2**31 - 1
MAX_ELEMENTS = 2**40
MAX_FIELDS = 256
MAX_NAME_BYTES = 256


@dataclass(frozen=True)
class FieldSpec:
    dtype: str
    shape: tuple[int, ...]  # trailing shape: one step's

    def row_bytes(self) -> int:
        return math.prod(self.shape) * np.dtype(self.dtype).itemsize


Signature = dict[str, FieldSpec]


def wire_dtype(name: str) -> np.dtype:
    return np.dtype(name).newbyteorder("<")


def raw_bytes(array: np.ndarray) -> memoryview:
    """The bytes of a C-contiguous array, without a copy (also for shapes with a zero in them)."""
    return memoryview(array.reshape(-1).view(np.uint8))


def to_array(tensor: replay_pb2.Tensor, where: str) -> np.ndarray:
    """A read-only view of the tensor's bytes (no copy), after checking dtype and length."""
    if tensor.dtype not in DTYPES:
        raise InvalidArgument(f"{where}.dtype: unknown dtype {clip(tensor.dtype)!r}; "
                              f"expected one of {sorted(DTYPES)}")
    shape = tuple(tensor.shape)
    check_shape(shape, f"{where}.shape")
    dtype = wire_dtype(tensor.dtype)
    expected = math.prod(shape) * dtype.itemsize
    if len(tensor.data) != expected:
        raise InvalidArgument(f"{where}.data: {len(tensor.data)} bytes, but shape {list(shape)} "
                              f"of {tensor.dtype} needs {expected}")
    return np.frombuffer(tensor.data, dtype=dtype).reshape(shape)


def clip(text: str, limit: int = 64) -> str:
    """A client's string as echoed in an error message: at most `limit` characters."""
    return text if len(text) <= limit else text[:limit] + "..."


def check_shape(shape: tuple[int, ...], where: str) -> None:
    if len(shape) > MAX_DIMS:
        raise InvalidArgument(f"{where}: {len(shape)} dimensions, at most {MAX_DIMS}")
    if any(d < 0 or d > MAX_DIM for d in shape):
        raise InvalidArgument(f"{where}: every dimension must be in [0, {MAX_DIM}], got {list(shape)}")
    if math.prod(d for d in shape if d) > MAX_ELEMENTS:
        raise InvalidArgument(f"{where}: {list(shape)} has over {MAX_ELEMENTS} elements "
                              "(zero dimensions aside)")


def to_tensor(array: np.ndarray) -> replay_pb2.Tensor:
    name = array.dtype.name
    if name not in DTYPES:
        raise InvalidArgument(f"dtype {name!r} cannot be sent; expected one of {sorted(DTYPES)}")
    data = np.ascontiguousarray(array, dtype=wire_dtype(name)).tobytes()
    return replay_pb2.Tensor(dtype=name, shape=array.shape, data=data)


def signature_of(fields: dict[str, np.ndarray]) -> Signature:
    return {name: FieldSpec(a.dtype.name, tuple(a.shape[1:])) for name, a in sorted(fields.items())}


def parse_field_spec(text: str) -> tuple[str, FieldSpec]:
    """`name:dtype:shape`, shape as `64x64x3`, or empty for a scalar per step (`reward:float32:`)."""
    parts = text.split(":")
    if len(parts) != 3 or not parts[0]:
        raise ValueError(f"field spec {text!r}: expected NAME:DTYPE:SHAPE, e.g. obs:uint8:64x64x3")
    name, dtype, dims = parts
    if dtype not in DTYPES:
        raise ValueError(f"field spec {text!r}: unknown dtype {dtype!r}")
    try:
        shape = tuple(int(d) for d in dims.split("x")) if dims else ()
    except ValueError:
        raise ValueError(f"field spec {text!r}: shape must be integers joined by 'x'") from None
    try:
        check_shape((1, *shape), "shape")
    except InvalidArgument as e:
        raise ValueError(f"field spec {text!r}: {e}") from None
    return name, FieldSpec(dtype, shape)


def check_episode(fields: dict[str, np.ndarray], signature: Signature | None, where: str,
                  allow_nonfinite: bool = False) -> int:
    """Validates one episode against the signature (None: any); returns its length T."""
    if not fields:
        raise InvalidArgument(f"{where}.fields: an episode needs at least one field")
    if len(fields) > MAX_FIELDS:
        raise InvalidArgument(f"{where}.fields: {len(fields)} fields, at most {MAX_FIELDS}")
    for name in fields:
        if not 0 < len(name.encode()) <= MAX_NAME_BYTES:
            raise InvalidArgument(f"{where}.fields: a field name of {len(name.encode())} bytes; "
                                  f"names have 1 to {MAX_NAME_BYTES}")
    for name in RESERVED_FIELDS:
        if name in fields:
            raise InvalidArgument(f"{where}.fields['{name}']: the name is reserved (sampled "
                                  "batches carry it)")
    if signature is not None:
        missing = sorted(set(signature) - set(fields))
        extra = sorted(set(fields) - set(signature))
        if missing or extra:
            raise InvalidArgument(f"{where}.fields: missing {missing}, unexpected {extra}; "
                                  f"the signature is {sorted(signature)}")
    lengths = {}
    for name, array in sorted(fields.items()):
        field = f"{where}.fields['{clip(name)}']"
        if array.ndim == 0:
            raise InvalidArgument(f"{field}.shape: needs a leading time dimension")
        lengths[name] = array.shape[0]
        if signature is not None:
            spec = signature[name]
            if array.dtype.name != spec.dtype or tuple(array.shape[1:]) != spec.shape:
                raise InvalidArgument(
                    f"{field}: {array.dtype.name} {list(array.shape[1:])} per step, but the "
                    f"signature says {spec.dtype} {list(spec.shape)}")
        if not allow_nonfinite and array.dtype.kind == "f" and not np.isfinite(array).all():
            raise InvalidArgument(f"{field}.data: contains NaN or inf")
    if len(set(lengths.values())) != 1:
        raise InvalidArgument(f"{where}.fields: time dimensions differ: {lengths}")
    steps = next(iter(lengths.values()))
    if steps == 0:
        raise InvalidArgument(f"{where}.fields: T = 0; an episode needs at least one step")
    return steps


def check_metadata(metadata: dict[str, str], where: str, max_keys: int, max_bytes: int) -> int:
    """Validates one episode's metadata against the limits; returns its size in bytes."""
    if len(metadata) > max_keys:
        raise InvalidArgument(f"{where}.metadata: {len(metadata)} keys, at most {max_keys} "
                              "(--max-metadata-keys)")
    size = sum(len(k.encode()) + len(v.encode()) for k, v in metadata.items())
    if size > max_bytes:
        raise InvalidArgument(f"{where}.metadata: {size} bytes of keys and values, at most "
                              f"{max_bytes} (--max-metadata-bytes)")
    return size
