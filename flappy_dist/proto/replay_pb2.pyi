from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Column(_message.Message):
    __slots__ = ("name", "data")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    name: str
    data: bytes
    def __init__(self, name: _Optional[str] = ..., data: _Optional[bytes] = ...) -> None: ...

class InsertRequest(_message.Message):
    __slots__ = ("table", "episode_id", "first_step", "steps", "columns", "items", "end_of_episode", "request_id", "timeout_s", "priorities")
    TABLE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    FIRST_STEP_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    COLUMNS_FIELD_NUMBER: _ClassVar[int]
    ITEMS_FIELD_NUMBER: _ClassVar[int]
    END_OF_EPISODE_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    PRIORITIES_FIELD_NUMBER: _ClassVar[int]
    table: str
    episode_id: int
    first_step: int
    steps: int
    columns: _containers.RepeatedCompositeFieldContainer[Column]
    items: _containers.RepeatedScalarFieldContainer[int]
    end_of_episode: bool
    request_id: int
    timeout_s: float
    priorities: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, table: _Optional[str] = ..., episode_id: _Optional[int] = ..., first_step: _Optional[int] = ..., steps: _Optional[int] = ..., columns: _Optional[_Iterable[_Union[Column, _Mapping]]] = ..., items: _Optional[_Iterable[int]] = ..., end_of_episode: _Optional[bool] = ..., request_id: _Optional[int] = ..., timeout_s: _Optional[float] = ..., priorities: _Optional[_Iterable[float]] = ...) -> None: ...

class InsertResponse(_message.Message):
    __slots__ = ("request_id", "items_inserted", "episode_lost", "progress")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    ITEMS_INSERTED_FIELD_NUMBER: _ClassVar[int]
    EPISODE_LOST_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    request_id: int
    items_inserted: int
    episode_lost: bool
    progress: bool
    def __init__(self, request_id: _Optional[int] = ..., items_inserted: _Optional[int] = ..., episode_lost: _Optional[bool] = ..., progress: _Optional[bool] = ...) -> None: ...

class SampleRequest(_message.Message):
    __slots__ = ("table", "batch_size", "timeout_s", "batches", "credit")
    TABLE_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    BATCHES_FIELD_NUMBER: _ClassVar[int]
    CREDIT_FIELD_NUMBER: _ClassVar[int]
    table: str
    batch_size: int
    timeout_s: float
    batches: int
    credit: int
    def __init__(self, table: _Optional[str] = ..., batch_size: _Optional[int] = ..., timeout_s: _Optional[float] = ..., batches: _Optional[int] = ..., credit: _Optional[int] = ...) -> None: ...

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class SampleResponse(_message.Message):
    __slots__ = ("fields", "items", "window", "horizon", "row_shape", "stacked", "mask", "codes", "escapes", "codebook_start", "codebook", "forms", "row_data", "row_sizes", "coded")
    class FieldsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    ITEMS_FIELD_NUMBER: _ClassVar[int]
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    ROW_SHAPE_FIELD_NUMBER: _ClassVar[int]
    STACKED_FIELD_NUMBER: _ClassVar[int]
    MASK_FIELD_NUMBER: _ClassVar[int]
    CODES_FIELD_NUMBER: _ClassVar[int]
    ESCAPES_FIELD_NUMBER: _ClassVar[int]
    CODEBOOK_START_FIELD_NUMBER: _ClassVar[int]
    CODEBOOK_FIELD_NUMBER: _ClassVar[int]
    FORMS_FIELD_NUMBER: _ClassVar[int]
    ROW_DATA_FIELD_NUMBER: _ClassVar[int]
    ROW_SIZES_FIELD_NUMBER: _ClassVar[int]
    CODED_FIELD_NUMBER: _ClassVar[int]
    fields: _containers.MessageMap[str, Tensor]
    items: int
    window: int
    horizon: int
    row_shape: _containers.RepeatedScalarFieldContainer[int]
    stacked: str
    mask: bytes
    codes: bytes
    escapes: bytes
    codebook_start: int
    codebook: Tensor
    forms: bytes
    row_data: bytes
    row_sizes: bytes
    coded: str
    def __init__(self, fields: _Optional[_Mapping[str, Tensor]] = ..., items: _Optional[int] = ..., window: _Optional[int] = ..., horizon: _Optional[int] = ..., row_shape: _Optional[_Iterable[int]] = ..., stacked: _Optional[str] = ..., mask: _Optional[bytes] = ..., codes: _Optional[bytes] = ..., escapes: _Optional[bytes] = ..., codebook_start: _Optional[int] = ..., codebook: _Optional[_Union[Tensor, _Mapping]] = ..., forms: _Optional[bytes] = ..., row_data: _Optional[bytes] = ..., row_sizes: _Optional[bytes] = ..., coded: _Optional[str] = ...) -> None: ...

class ServerInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class TableSignatureRequest(_message.Message):
    __slots__ = ("table",)
    TABLE_FIELD_NUMBER: _ClassVar[int]
    table: str
    def __init__(self, table: _Optional[str] = ...) -> None: ...

class TableSignatureResponse(_message.Message):
    __slots__ = ("fields", "stacked", "stack", "horizon", "sequence_length", "sequence_period")
    class FieldsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    STACKED_FIELD_NUMBER: _ClassVar[int]
    STACK_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_LENGTH_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_PERIOD_FIELD_NUMBER: _ClassVar[int]
    fields: _containers.ScalarMap[str, str]
    stacked: str
    stack: int
    horizon: int
    sequence_length: int
    sequence_period: int
    def __init__(self, fields: _Optional[_Mapping[str, str]] = ..., stacked: _Optional[str] = ..., stack: _Optional[int] = ..., horizon: _Optional[int] = ..., sequence_length: _Optional[int] = ..., sequence_period: _Optional[int] = ...) -> None: ...

class TableInfo(_message.Message):
    __slots__ = ("name", "size", "max_size", "inserts", "samples", "deletes", "samples_per_insert", "min_size_to_sample", "min_diff", "max_diff", "blocked_insert_seconds", "blocked_sample_seconds", "waiting_inserts", "waiting_samples", "stored_bytes", "raw_bytes", "chunks", "episodes", "episodes_started", "insertable_now", "sampleable_now", "stack", "stacked", "fields", "duplicate_chunks", "duplicate_items", "episodes_lost", "codebook_values", "escaped_values", "horizon", "sampler", "remover", "priority_exponent", "priority_min", "priority_mean", "priority_max", "priority_updates", "deleted_by_key", "unknown_keys", "storage", "sequence_length", "sequence_period")
    class FieldsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    class StorageEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: FieldStorage
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[FieldStorage, _Mapping]] = ...) -> None: ...
    NAME_FIELD_NUMBER: _ClassVar[int]
    SIZE_FIELD_NUMBER: _ClassVar[int]
    MAX_SIZE_FIELD_NUMBER: _ClassVar[int]
    INSERTS_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    DELETES_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_PER_INSERT_FIELD_NUMBER: _ClassVar[int]
    MIN_SIZE_TO_SAMPLE_FIELD_NUMBER: _ClassVar[int]
    MIN_DIFF_FIELD_NUMBER: _ClassVar[int]
    MAX_DIFF_FIELD_NUMBER: _ClassVar[int]
    BLOCKED_INSERT_SECONDS_FIELD_NUMBER: _ClassVar[int]
    BLOCKED_SAMPLE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    WAITING_INSERTS_FIELD_NUMBER: _ClassVar[int]
    WAITING_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    STORED_BYTES_FIELD_NUMBER: _ClassVar[int]
    RAW_BYTES_FIELD_NUMBER: _ClassVar[int]
    CHUNKS_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    EPISODES_STARTED_FIELD_NUMBER: _ClassVar[int]
    INSERTABLE_NOW_FIELD_NUMBER: _ClassVar[int]
    SAMPLEABLE_NOW_FIELD_NUMBER: _ClassVar[int]
    STACK_FIELD_NUMBER: _ClassVar[int]
    STACKED_FIELD_NUMBER: _ClassVar[int]
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_ITEMS_FIELD_NUMBER: _ClassVar[int]
    EPISODES_LOST_FIELD_NUMBER: _ClassVar[int]
    CODEBOOK_VALUES_FIELD_NUMBER: _ClassVar[int]
    ESCAPED_VALUES_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    REMOVER_FIELD_NUMBER: _ClassVar[int]
    PRIORITY_EXPONENT_FIELD_NUMBER: _ClassVar[int]
    PRIORITY_MIN_FIELD_NUMBER: _ClassVar[int]
    PRIORITY_MEAN_FIELD_NUMBER: _ClassVar[int]
    PRIORITY_MAX_FIELD_NUMBER: _ClassVar[int]
    PRIORITY_UPDATES_FIELD_NUMBER: _ClassVar[int]
    DELETED_BY_KEY_FIELD_NUMBER: _ClassVar[int]
    UNKNOWN_KEYS_FIELD_NUMBER: _ClassVar[int]
    STORAGE_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_LENGTH_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_PERIOD_FIELD_NUMBER: _ClassVar[int]
    name: str
    size: int
    max_size: int
    inserts: int
    samples: int
    deletes: int
    samples_per_insert: float
    min_size_to_sample: int
    min_diff: float
    max_diff: float
    blocked_insert_seconds: float
    blocked_sample_seconds: float
    waiting_inserts: int
    waiting_samples: int
    stored_bytes: int
    raw_bytes: int
    chunks: int
    episodes: int
    episodes_started: int
    insertable_now: int
    sampleable_now: int
    stack: int
    stacked: str
    fields: _containers.ScalarMap[str, str]
    duplicate_chunks: int
    duplicate_items: int
    episodes_lost: int
    codebook_values: int
    escaped_values: int
    horizon: int
    sampler: str
    remover: str
    priority_exponent: float
    priority_min: float
    priority_mean: float
    priority_max: float
    priority_updates: int
    deleted_by_key: int
    unknown_keys: int
    storage: _containers.MessageMap[str, FieldStorage]
    sequence_length: int
    sequence_period: int
    def __init__(self, name: _Optional[str] = ..., size: _Optional[int] = ..., max_size: _Optional[int] = ..., inserts: _Optional[int] = ..., samples: _Optional[int] = ..., deletes: _Optional[int] = ..., samples_per_insert: _Optional[float] = ..., min_size_to_sample: _Optional[int] = ..., min_diff: _Optional[float] = ..., max_diff: _Optional[float] = ..., blocked_insert_seconds: _Optional[float] = ..., blocked_sample_seconds: _Optional[float] = ..., waiting_inserts: _Optional[int] = ..., waiting_samples: _Optional[int] = ..., stored_bytes: _Optional[int] = ..., raw_bytes: _Optional[int] = ..., chunks: _Optional[int] = ..., episodes: _Optional[int] = ..., episodes_started: _Optional[int] = ..., insertable_now: _Optional[int] = ..., sampleable_now: _Optional[int] = ..., stack: _Optional[int] = ..., stacked: _Optional[str] = ..., fields: _Optional[_Mapping[str, str]] = ..., duplicate_chunks: _Optional[int] = ..., duplicate_items: _Optional[int] = ..., episodes_lost: _Optional[int] = ..., codebook_values: _Optional[int] = ..., escaped_values: _Optional[int] = ..., horizon: _Optional[int] = ..., sampler: _Optional[str] = ..., remover: _Optional[str] = ..., priority_exponent: _Optional[float] = ..., priority_min: _Optional[float] = ..., priority_mean: _Optional[float] = ..., priority_max: _Optional[float] = ..., priority_updates: _Optional[int] = ..., deleted_by_key: _Optional[int] = ..., unknown_keys: _Optional[int] = ..., storage: _Optional[_Mapping[str, FieldStorage]] = ..., sequence_length: _Optional[int] = ..., sequence_period: _Optional[int] = ...) -> None: ...

class FieldStorage(_message.Message):
    __slots__ = ("form", "stored_bytes", "raw_bytes")
    FORM_FIELD_NUMBER: _ClassVar[int]
    STORED_BYTES_FIELD_NUMBER: _ClassVar[int]
    RAW_BYTES_FIELD_NUMBER: _ClassVar[int]
    form: str
    stored_bytes: int
    raw_bytes: int
    def __init__(self, form: _Optional[str] = ..., stored_bytes: _Optional[int] = ..., raw_bytes: _Optional[int] = ...) -> None: ...

class ParamsInfo(_message.Message):
    __slots__ = ("version", "size_bytes", "age_seconds", "metadata")
    class MetadataEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    VERSION_FIELD_NUMBER: _ClassVar[int]
    SIZE_BYTES_FIELD_NUMBER: _ClassVar[int]
    AGE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    version: int
    size_bytes: int
    age_seconds: float
    metadata: _containers.ScalarMap[str, str]
    def __init__(self, version: _Optional[int] = ..., size_bytes: _Optional[int] = ..., age_seconds: _Optional[float] = ..., metadata: _Optional[_Mapping[str, str]] = ...) -> None: ...

class ServerInfoResponse(_message.Message):
    __slots__ = ("tables", "params", "writers", "samplers", "uptime_seconds", "episodes", "actors", "limits", "auth", "control_port", "server_id", "checkpoints")
    TABLES_FIELD_NUMBER: _ClassVar[int]
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    WRITERS_FIELD_NUMBER: _ClassVar[int]
    SAMPLERS_FIELD_NUMBER: _ClassVar[int]
    UPTIME_SECONDS_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    ACTORS_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    AUTH_FIELD_NUMBER: _ClassVar[int]
    CONTROL_PORT_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINTS_FIELD_NUMBER: _ClassVar[int]
    tables: _containers.RepeatedCompositeFieldContainer[TableInfo]
    params: ParamsInfo
    writers: int
    samplers: int
    uptime_seconds: float
    episodes: EpisodesInfo
    actors: _containers.RepeatedCompositeFieldContainer[ActorStatus]
    limits: ServerLimits
    auth: AuthInfo
    control_port: int
    server_id: str
    checkpoints: CheckpointInfo
    def __init__(self, tables: _Optional[_Iterable[_Union[TableInfo, _Mapping]]] = ..., params: _Optional[_Union[ParamsInfo, _Mapping]] = ..., writers: _Optional[int] = ..., samplers: _Optional[int] = ..., uptime_seconds: _Optional[float] = ..., episodes: _Optional[_Union[EpisodesInfo, _Mapping]] = ..., actors: _Optional[_Iterable[_Union[ActorStatus, _Mapping]]] = ..., limits: _Optional[_Union[ServerLimits, _Mapping]] = ..., auth: _Optional[_Union[AuthInfo, _Mapping]] = ..., control_port: _Optional[int] = ..., server_id: _Optional[str] = ..., checkpoints: _Optional[_Union[CheckpointInfo, _Mapping]] = ...) -> None: ...

class CheckpointInfo(_message.Message):
    __slots__ = ("directory", "written", "failed", "last_error", "last_written_age_seconds", "restored", "skipped", "free_bytes", "last_bytes", "removed_for_room")
    DIRECTORY_FIELD_NUMBER: _ClassVar[int]
    WRITTEN_FIELD_NUMBER: _ClassVar[int]
    FAILED_FIELD_NUMBER: _ClassVar[int]
    LAST_ERROR_FIELD_NUMBER: _ClassVar[int]
    LAST_WRITTEN_AGE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    RESTORED_FIELD_NUMBER: _ClassVar[int]
    SKIPPED_FIELD_NUMBER: _ClassVar[int]
    FREE_BYTES_FIELD_NUMBER: _ClassVar[int]
    LAST_BYTES_FIELD_NUMBER: _ClassVar[int]
    REMOVED_FOR_ROOM_FIELD_NUMBER: _ClassVar[int]
    directory: str
    written: int
    failed: int
    last_error: str
    last_written_age_seconds: float
    restored: str
    skipped: _containers.RepeatedScalarFieldContainer[str]
    free_bytes: int
    last_bytes: int
    removed_for_room: int
    def __init__(self, directory: _Optional[str] = ..., written: _Optional[int] = ..., failed: _Optional[int] = ..., last_error: _Optional[str] = ..., last_written_age_seconds: _Optional[float] = ..., restored: _Optional[str] = ..., skipped: _Optional[_Iterable[str]] = ..., free_bytes: _Optional[int] = ..., last_bytes: _Optional[int] = ..., removed_for_room: _Optional[int] = ...) -> None: ...

class AuthInfo(_message.Message):
    __slots__ = ("tokens", "tls", "mutual_tls", "unauthenticated", "permission_denied")
    TOKENS_FIELD_NUMBER: _ClassVar[int]
    TLS_FIELD_NUMBER: _ClassVar[int]
    MUTUAL_TLS_FIELD_NUMBER: _ClassVar[int]
    UNAUTHENTICATED_FIELD_NUMBER: _ClassVar[int]
    PERMISSION_DENIED_FIELD_NUMBER: _ClassVar[int]
    tokens: bool
    tls: bool
    mutual_tls: bool
    unauthenticated: int
    permission_denied: int
    def __init__(self, tokens: _Optional[bool] = ..., tls: _Optional[bool] = ..., mutual_tls: _Optional[bool] = ..., unauthenticated: _Optional[int] = ..., permission_denied: _Optional[int] = ...) -> None: ...

class ServerLimits(_message.Message):
    __slots__ = ("max_streams", "max_pending_insert_bytes", "pending_insert_bytes", "refused_streams", "refused_inserts", "max_batch_size", "writer_grace_s", "episodes_awaiting_writer", "episodes_abandoned")
    MAX_STREAMS_FIELD_NUMBER: _ClassVar[int]
    MAX_PENDING_INSERT_BYTES_FIELD_NUMBER: _ClassVar[int]
    PENDING_INSERT_BYTES_FIELD_NUMBER: _ClassVar[int]
    REFUSED_STREAMS_FIELD_NUMBER: _ClassVar[int]
    REFUSED_INSERTS_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    WRITER_GRACE_S_FIELD_NUMBER: _ClassVar[int]
    EPISODES_AWAITING_WRITER_FIELD_NUMBER: _ClassVar[int]
    EPISODES_ABANDONED_FIELD_NUMBER: _ClassVar[int]
    max_streams: int
    max_pending_insert_bytes: int
    pending_insert_bytes: int
    refused_streams: int
    refused_inserts: int
    max_batch_size: int
    writer_grace_s: float
    episodes_awaiting_writer: int
    episodes_abandoned: int
    def __init__(self, max_streams: _Optional[int] = ..., max_pending_insert_bytes: _Optional[int] = ..., pending_insert_bytes: _Optional[int] = ..., refused_streams: _Optional[int] = ..., refused_inserts: _Optional[int] = ..., max_batch_size: _Optional[int] = ..., writer_grace_s: _Optional[float] = ..., episodes_awaiting_writer: _Optional[int] = ..., episodes_abandoned: _Optional[int] = ...) -> None: ...

class ActorStatus(_message.Message):
    __slots__ = ("name", "envs", "env_steps", "param_version", "episodes", "host", "env_steps_per_second", "last_seen_seconds", "streams", "reconnects", "chunks_resent")
    NAME_FIELD_NUMBER: _ClassVar[int]
    ENVS_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    PARAM_VERSION_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    HOST_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_PER_SECOND_FIELD_NUMBER: _ClassVar[int]
    LAST_SEEN_SECONDS_FIELD_NUMBER: _ClassVar[int]
    STREAMS_FIELD_NUMBER: _ClassVar[int]
    RECONNECTS_FIELD_NUMBER: _ClassVar[int]
    CHUNKS_RESENT_FIELD_NUMBER: _ClassVar[int]
    name: str
    envs: int
    env_steps: int
    param_version: int
    episodes: int
    host: str
    env_steps_per_second: float
    last_seen_seconds: float
    streams: int
    reconnects: int
    chunks_resent: int
    def __init__(self, name: _Optional[str] = ..., envs: _Optional[int] = ..., env_steps: _Optional[int] = ..., param_version: _Optional[int] = ..., episodes: _Optional[int] = ..., host: _Optional[str] = ..., env_steps_per_second: _Optional[float] = ..., last_seen_seconds: _Optional[float] = ..., streams: _Optional[int] = ..., reconnects: _Optional[int] = ..., chunks_resent: _Optional[int] = ...) -> None: ...

class Episode(_message.Message):
    __slots__ = ("actor", "score", "steps", "cause", "param_version", "exploration")
    ACTOR_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    CAUSE_FIELD_NUMBER: _ClassVar[int]
    PARAM_VERSION_FIELD_NUMBER: _ClassVar[int]
    EXPLORATION_FIELD_NUMBER: _ClassVar[int]
    actor: str
    score: int
    steps: int
    cause: str
    param_version: int
    exploration: float
    def __init__(self, actor: _Optional[str] = ..., score: _Optional[int] = ..., steps: _Optional[int] = ..., cause: _Optional[str] = ..., param_version: _Optional[int] = ..., exploration: _Optional[float] = ...) -> None: ...

class RungScores(_message.Message):
    __slots__ = ("exploration", "episodes", "recent", "recent_mean_score", "recent_max_score")
    EXPLORATION_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    RECENT_FIELD_NUMBER: _ClassVar[int]
    RECENT_MEAN_SCORE_FIELD_NUMBER: _ClassVar[int]
    RECENT_MAX_SCORE_FIELD_NUMBER: _ClassVar[int]
    exploration: float
    episodes: int
    recent: int
    recent_mean_score: float
    recent_max_score: int
    def __init__(self, exploration: _Optional[float] = ..., episodes: _Optional[int] = ..., recent: _Optional[int] = ..., recent_mean_score: _Optional[float] = ..., recent_max_score: _Optional[int] = ...) -> None: ...

class EpisodesInfo(_message.Message):
    __slots__ = ("reported", "actors", "recent", "rungs")
    REPORTED_FIELD_NUMBER: _ClassVar[int]
    ACTORS_FIELD_NUMBER: _ClassVar[int]
    RECENT_FIELD_NUMBER: _ClassVar[int]
    RUNGS_FIELD_NUMBER: _ClassVar[int]
    reported: int
    actors: int
    recent: _containers.RepeatedCompositeFieldContainer[Episode]
    rungs: _containers.RepeatedCompositeFieldContainer[RungScores]
    def __init__(self, reported: _Optional[int] = ..., actors: _Optional[int] = ..., recent: _Optional[_Iterable[_Union[Episode, _Mapping]]] = ..., rungs: _Optional[_Iterable[_Union[RungScores, _Mapping]]] = ...) -> None: ...

class ReportEpisodesRequest(_message.Message):
    __slots__ = ("episodes", "status")
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    episodes: _containers.RepeatedCompositeFieldContainer[Episode]
    status: ActorStatus
    def __init__(self, episodes: _Optional[_Iterable[_Union[Episode, _Mapping]]] = ..., status: _Optional[_Union[ActorStatus, _Mapping]] = ...) -> None: ...

class ReportEpisodesResponse(_message.Message):
    __slots__ = ("params",)
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    params: ParamsInfo
    def __init__(self, params: _Optional[_Union[ParamsInfo, _Mapping]] = ...) -> None: ...

class MutatePrioritiesRequest(_message.Message):
    __slots__ = ("table", "keys", "priorities", "delete_keys")
    TABLE_FIELD_NUMBER: _ClassVar[int]
    KEYS_FIELD_NUMBER: _ClassVar[int]
    PRIORITIES_FIELD_NUMBER: _ClassVar[int]
    DELETE_KEYS_FIELD_NUMBER: _ClassVar[int]
    table: str
    keys: _containers.RepeatedScalarFieldContainer[int]
    priorities: _containers.RepeatedScalarFieldContainer[float]
    delete_keys: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, table: _Optional[str] = ..., keys: _Optional[_Iterable[int]] = ..., priorities: _Optional[_Iterable[float]] = ..., delete_keys: _Optional[_Iterable[int]] = ...) -> None: ...

class MutatePrioritiesResponse(_message.Message):
    __slots__ = ("updated", "deleted", "unknown")
    UPDATED_FIELD_NUMBER: _ClassVar[int]
    DELETED_FIELD_NUMBER: _ClassVar[int]
    UNKNOWN_FIELD_NUMBER: _ClassVar[int]
    updated: int
    deleted: int
    unknown: int
    def __init__(self, updated: _Optional[int] = ..., deleted: _Optional[int] = ..., unknown: _Optional[int] = ...) -> None: ...

class ResetRequest(_message.Message):
    __slots__ = ("table",)
    TABLE_FIELD_NUMBER: _ClassVar[int]
    table: str
    def __init__(self, table: _Optional[str] = ...) -> None: ...

class ResetResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class CheckpointRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class CheckpointResponse(_message.Message):
    __slots__ = ("path",)
    PATH_FIELD_NUMBER: _ClassVar[int]
    path: str
    def __init__(self, path: _Optional[str] = ...) -> None: ...

class ParamsPiece(_message.Message):
    __slots__ = ("version", "total_bytes", "metadata", "data")
    class MetadataEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    VERSION_FIELD_NUMBER: _ClassVar[int]
    TOTAL_BYTES_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    version: int
    total_bytes: int
    metadata: _containers.ScalarMap[str, str]
    data: bytes
    def __init__(self, version: _Optional[int] = ..., total_bytes: _Optional[int] = ..., metadata: _Optional[_Mapping[str, str]] = ..., data: _Optional[bytes] = ...) -> None: ...

class SetParamsResponse(_message.Message):
    __slots__ = ("version",)
    VERSION_FIELD_NUMBER: _ClassVar[int]
    version: int
    def __init__(self, version: _Optional[int] = ...) -> None: ...

class GetParamsRequest(_message.Message):
    __slots__ = ("newer_than",)
    NEWER_THAN_FIELD_NUMBER: _ClassVar[int]
    newer_than: int
    def __init__(self, newer_than: _Optional[int] = ...) -> None: ...
