from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Windows(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    WINDOWS_OVERLAPPING: _ClassVar[Windows]
    WINDOWS_INSIDE: _ClassVar[Windows]
WINDOWS_OVERLAPPING: Windows
WINDOWS_INSIDE: Windows

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Episode(_message.Message):
    __slots__ = ("fields", "metadata", "score")
    class FieldsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    class MetadataEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    fields: _containers.MessageMap[str, Tensor]
    metadata: _containers.ScalarMap[str, str]
    score: float
    def __init__(self, fields: _Optional[_Mapping[str, Tensor]] = ..., metadata: _Optional[_Mapping[str, str]] = ..., score: _Optional[float] = ...) -> None: ...

class InsertEpisodesRequest(_message.Message):
    __slots__ = ("episodes", "insert_id", "table")
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    INSERT_ID_FIELD_NUMBER: _ClassVar[int]
    TABLE_FIELD_NUMBER: _ClassVar[int]
    episodes: _containers.RepeatedCompositeFieldContainer[Episode]
    insert_id: str
    table: str
    def __init__(self, episodes: _Optional[_Iterable[_Union[Episode, _Mapping]]] = ..., insert_id: _Optional[str] = ..., table: _Optional[str] = ...) -> None: ...

class InsertEpisodesResponse(_message.Message):
    __slots__ = ("episodes_received", "episodes_admitted", "duplicate", "episode_ids")
    EPISODES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    EPISODES_ADMITTED_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_IDS_FIELD_NUMBER: _ClassVar[int]
    episodes_received: int
    episodes_admitted: int
    duplicate: bool
    episode_ids: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, episodes_received: _Optional[int] = ..., episodes_admitted: _Optional[int] = ..., duplicate: _Optional[bool] = ..., episode_ids: _Optional[_Iterable[int]] = ...) -> None: ...

class SampleSequencesRequest(_message.Message):
    __slots__ = ("batch_size", "sequence_length", "num_batches", "max_message_bytes", "timeout_seconds", "table", "windows", "prefetch_batches")
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_LENGTH_FIELD_NUMBER: _ClassVar[int]
    NUM_BATCHES_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_SECONDS_FIELD_NUMBER: _ClassVar[int]
    TABLE_FIELD_NUMBER: _ClassVar[int]
    WINDOWS_FIELD_NUMBER: _ClassVar[int]
    PREFETCH_BATCHES_FIELD_NUMBER: _ClassVar[int]
    batch_size: int
    sequence_length: int
    num_batches: int
    max_message_bytes: int
    timeout_seconds: float
    table: str
    windows: Windows
    prefetch_batches: int
    def __init__(self, batch_size: _Optional[int] = ..., sequence_length: _Optional[int] = ..., num_batches: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., timeout_seconds: _Optional[float] = ..., table: _Optional[str] = ..., windows: _Optional[_Union[Windows, str]] = ..., prefetch_batches: _Optional[int] = ...) -> None: ...

class SampleStreamRequest(_message.Message):
    __slots__ = ("request", "batches_taken")
    REQUEST_FIELD_NUMBER: _ClassVar[int]
    BATCHES_TAKEN_FIELD_NUMBER: _ClassVar[int]
    request: SampleSequencesRequest
    batches_taken: int
    def __init__(self, request: _Optional[_Union[SampleSequencesRequest, _Mapping]] = ..., batches_taken: _Optional[int] = ...) -> None: ...

class SampleSequencesResponse(_message.Message):
    __slots__ = ("fields", "batch_index", "row_start", "last_chunk", "episode_ids", "starts")
    class FieldsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    BATCH_INDEX_FIELD_NUMBER: _ClassVar[int]
    ROW_START_FIELD_NUMBER: _ClassVar[int]
    LAST_CHUNK_FIELD_NUMBER: _ClassVar[int]
    EPISODE_IDS_FIELD_NUMBER: _ClassVar[int]
    STARTS_FIELD_NUMBER: _ClassVar[int]
    fields: _containers.MessageMap[str, Tensor]
    batch_index: int
    row_start: int
    last_chunk: bool
    episode_ids: _containers.RepeatedScalarFieldContainer[int]
    starts: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, fields: _Optional[_Mapping[str, Tensor]] = ..., batch_index: _Optional[int] = ..., row_start: _Optional[int] = ..., last_chunk: _Optional[bool] = ..., episode_ids: _Optional[_Iterable[int]] = ..., starts: _Optional[_Iterable[int]] = ...) -> None: ...

class GetInfoRequest(_message.Message):
    __slots__ = ("group_by", "table")
    GROUP_BY_FIELD_NUMBER: _ClassVar[int]
    TABLE_FIELD_NUMBER: _ClassVar[int]
    group_by: str
    table: str
    def __init__(self, group_by: _Optional[str] = ..., table: _Optional[str] = ...) -> None: ...

class FieldSpec(_message.Message):
    __slots__ = ("name", "dtype", "shape")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    name: str
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, name: _Optional[str] = ..., dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ...) -> None: ...

class GetInfoResponse(_message.Message):
    __slots__ = ("num_episodes", "num_steps", "capacity_steps", "admission", "sampling", "episodes_received", "steps_received", "signature", "steps_sampled", "batches_sampled", "samples_per_insert", "episodes_by_group", "steps_by_group", "groups_omitted", "metadata_bytes", "limits", "table", "tables", "cached_bytes", "staged_bytes")
    class EpisodesByGroupEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    class StepsByGroupEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    NUM_EPISODES_FIELD_NUMBER: _ClassVar[int]
    NUM_STEPS_FIELD_NUMBER: _ClassVar[int]
    CAPACITY_STEPS_FIELD_NUMBER: _ClassVar[int]
    ADMISSION_FIELD_NUMBER: _ClassVar[int]
    SAMPLING_FIELD_NUMBER: _ClassVar[int]
    EPISODES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    STEPS_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    SIGNATURE_FIELD_NUMBER: _ClassVar[int]
    STEPS_SAMPLED_FIELD_NUMBER: _ClassVar[int]
    BATCHES_SAMPLED_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_PER_INSERT_FIELD_NUMBER: _ClassVar[int]
    EPISODES_BY_GROUP_FIELD_NUMBER: _ClassVar[int]
    STEPS_BY_GROUP_FIELD_NUMBER: _ClassVar[int]
    GROUPS_OMITTED_FIELD_NUMBER: _ClassVar[int]
    METADATA_BYTES_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    TABLE_FIELD_NUMBER: _ClassVar[int]
    TABLES_FIELD_NUMBER: _ClassVar[int]
    CACHED_BYTES_FIELD_NUMBER: _ClassVar[int]
    STAGED_BYTES_FIELD_NUMBER: _ClassVar[int]
    num_episodes: int
    num_steps: int
    capacity_steps: int
    admission: str
    sampling: str
    episodes_received: int
    steps_received: int
    signature: _containers.RepeatedCompositeFieldContainer[FieldSpec]
    steps_sampled: int
    batches_sampled: int
    samples_per_insert: float
    episodes_by_group: _containers.ScalarMap[str, int]
    steps_by_group: _containers.ScalarMap[str, int]
    groups_omitted: int
    metadata_bytes: int
    limits: ServerLimits
    table: str
    tables: _containers.RepeatedScalarFieldContainer[str]
    cached_bytes: int
    staged_bytes: int
    def __init__(self, num_episodes: _Optional[int] = ..., num_steps: _Optional[int] = ..., capacity_steps: _Optional[int] = ..., admission: _Optional[str] = ..., sampling: _Optional[str] = ..., episodes_received: _Optional[int] = ..., steps_received: _Optional[int] = ..., signature: _Optional[_Iterable[_Union[FieldSpec, _Mapping]]] = ..., steps_sampled: _Optional[int] = ..., batches_sampled: _Optional[int] = ..., samples_per_insert: _Optional[float] = ..., episodes_by_group: _Optional[_Mapping[str, int]] = ..., steps_by_group: _Optional[_Mapping[str, int]] = ..., groups_omitted: _Optional[int] = ..., metadata_bytes: _Optional[int] = ..., limits: _Optional[_Union[ServerLimits, _Mapping]] = ..., table: _Optional[str] = ..., tables: _Optional[_Iterable[str]] = ..., cached_bytes: _Optional[int] = ..., staged_bytes: _Optional[int] = ...) -> None: ...

class ServerLimits(_message.Message):
    __slots__ = ("max_message_bytes", "max_sample_rows", "max_batch_bytes", "max_metadata_keys", "max_metadata_bytes", "max_stream_bytes", "max_staged_bytes", "dedup_window", "max_ids_per_request", "max_prefetch_batches", "cache_bytes")
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_SAMPLE_ROWS_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_METADATA_KEYS_FIELD_NUMBER: _ClassVar[int]
    MAX_METADATA_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_STREAM_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_STAGED_BYTES_FIELD_NUMBER: _ClassVar[int]
    DEDUP_WINDOW_FIELD_NUMBER: _ClassVar[int]
    MAX_IDS_PER_REQUEST_FIELD_NUMBER: _ClassVar[int]
    MAX_PREFETCH_BATCHES_FIELD_NUMBER: _ClassVar[int]
    CACHE_BYTES_FIELD_NUMBER: _ClassVar[int]
    max_message_bytes: int
    max_sample_rows: int
    max_batch_bytes: int
    max_metadata_keys: int
    max_metadata_bytes: int
    max_stream_bytes: int
    max_staged_bytes: int
    dedup_window: int
    max_ids_per_request: int
    max_prefetch_batches: int
    cache_bytes: int
    def __init__(self, max_message_bytes: _Optional[int] = ..., max_sample_rows: _Optional[int] = ..., max_batch_bytes: _Optional[int] = ..., max_metadata_keys: _Optional[int] = ..., max_metadata_bytes: _Optional[int] = ..., max_stream_bytes: _Optional[int] = ..., max_staged_bytes: _Optional[int] = ..., dedup_window: _Optional[int] = ..., max_ids_per_request: _Optional[int] = ..., max_prefetch_batches: _Optional[int] = ..., cache_bytes: _Optional[int] = ...) -> None: ...

class CheckpointRequest(_message.Message):
    __slots__ = ("table",)
    TABLE_FIELD_NUMBER: _ClassVar[int]
    table: str
    def __init__(self, table: _Optional[str] = ...) -> None: ...

class CheckpointResponse(_message.Message):
    __slots__ = ("path",)
    PATH_FIELD_NUMBER: _ClassVar[int]
    path: str
    def __init__(self, path: _Optional[str] = ...) -> None: ...

class UpdatePrioritiesRequest(_message.Message):
    __slots__ = ("table", "episode_ids", "scores")
    TABLE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_IDS_FIELD_NUMBER: _ClassVar[int]
    SCORES_FIELD_NUMBER: _ClassVar[int]
    table: str
    episode_ids: _containers.RepeatedScalarFieldContainer[int]
    scores: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, table: _Optional[str] = ..., episode_ids: _Optional[_Iterable[int]] = ..., scores: _Optional[_Iterable[float]] = ...) -> None: ...

class UpdatePrioritiesResponse(_message.Message):
    __slots__ = ("updated", "missing")
    UPDATED_FIELD_NUMBER: _ClassVar[int]
    MISSING_FIELD_NUMBER: _ClassVar[int]
    updated: int
    missing: int
    def __init__(self, updated: _Optional[int] = ..., missing: _Optional[int] = ...) -> None: ...

class RemoveEpisodesRequest(_message.Message):
    __slots__ = ("table", "episode_ids")
    TABLE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_IDS_FIELD_NUMBER: _ClassVar[int]
    table: str
    episode_ids: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, table: _Optional[str] = ..., episode_ids: _Optional[_Iterable[int]] = ...) -> None: ...

class RemoveEpisodesResponse(_message.Message):
    __slots__ = ("removed", "missing")
    REMOVED_FIELD_NUMBER: _ClassVar[int]
    MISSING_FIELD_NUMBER: _ClassVar[int]
    removed: int
    missing: int
    def __init__(self, removed: _Optional[int] = ..., missing: _Optional[int] = ...) -> None: ...

class ResetTableRequest(_message.Message):
    __slots__ = ("table",)
    TABLE_FIELD_NUMBER: _ClassVar[int]
    table: str
    def __init__(self, table: _Optional[str] = ...) -> None: ...

class ResetTableResponse(_message.Message):
    __slots__ = ("episodes_removed",)
    EPISODES_REMOVED_FIELD_NUMBER: _ClassVar[int]
    episodes_removed: int
    def __init__(self, episodes_removed: _Optional[int] = ...) -> None: ...
