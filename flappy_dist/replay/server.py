"""The replay server: tables and the parameter store behind the gRPC service of replay.proto.

Every handler turns the table's errors into gRPC status codes and leaves the server running:
NOT_FOUND for an unknown table, INVALID_ARGUMENT for data that do not fit (the table is left
untouched), DEADLINE_EXCEEDED when the rate limiter held a call past its timeout, CANCELLED
when the server shuts down. A writer that goes away ends its open episodes: items are created
whole, so nothing half-written stays, and what was confirmed stays.
"""

import threading
import time
from concurrent import futures

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from flappy_dist.proto import replay_pb2, replay_pb2_grpc
from flappy_dist.replay import checkpoint
from flappy_dist.replay.chunk_codec import ChunkError
from flappy_dist.replay.episodes import EpisodeLog
from flappy_dist.replay.params import ParamStore
from flappy_dist.replay.rate_limiter import Cancelled, DeadlineExceeded
from flappy_dist.replay.table import InvalidInsert, Table, TableConfig

SERVICE = "flappy_dist.v1.Replay"
MAX_MESSAGE_BYTES = 64 << 20  # gRPC's default of 4 MiB is less than a batch of 256 items
PARAMS_PIECE_BYTES = 1 << 20
DEFAULT_TIMEOUT_S = 10.0
KEEP_CHECKPOINTS = 3


def fill_tensor(tensor: replay_pb2.Tensor, array: np.ndarray) -> None:
    """Write ``array`` into a message's tensor field in place: passing a Tensor to a message's
    constructor would copy its megabytes once more (2.9 ms, not 0.8 ms, for a batch of 256)."""
    array = np.ascontiguousarray(array)
    tensor.dtype, tensor.data = array.dtype.str, array.tobytes()
    tensor.shape[:] = array.shape


class ReplayService(replay_pb2_grpc.ReplayServicer):
    def __init__(self, tables: dict[str, Table], params: ParamStore, checkpointer=None):
        self.tables = tables
        self.params = params
        self.checkpointer = checkpointer  # None: no --checkpoint-dir
        self.started = time.monotonic()
        self._lock = threading.Lock()
        self.writers = 0
        self.samplers = 0
        self.episodes = EpisodeLog()

    def _table(self, name: str, context) -> Table:
        table = self.tables.get(name)
        if table is None:
            context.abort(
                grpc.StatusCode.NOT_FOUND,
                f"no table {name!r} on this server; its tables: {sorted(self.tables)}",
            )
        return table

    def _count(self, attribute: str, delta: int) -> None:
        with self._lock:
            setattr(self, attribute, getattr(self, attribute) + delta)

    def _watch_client(self, context):
        """A ``gone()`` for the tables' waits: true once the client cancelled or vanished
        (a killed actor must not hold a server thread in the rate limiter)."""
        context.add_callback(lambda: [table.wake() for table in self.tables.values()])
        return lambda: not context.is_active()

    def InsertStream(self, requests, context):
        self._count("writers", 1)
        gone = self._watch_client(context)
        open_episodes: set[tuple[str, int]] = set()
        try:
            for request in requests:
                table = self._table(request.table, context)
                key = (request.table, request.episode_id)
                open_episodes.add(key)
                try:
                    inserted = table.insert(
                        request.episode_id,
                        request.first_step,
                        request.steps,
                        {column.name: column.data for column in request.columns},
                        list(request.items),
                        end_of_episode=request.end_of_episode,
                        timeout=request.timeout_s or DEFAULT_TIMEOUT_S,
                        gone=gone,
                    )
                except (ChunkError, InvalidInsert) as error:
                    context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(error))
                except DeadlineExceeded as error:
                    context.abort(
                        grpc.StatusCode.DEADLINE_EXCEEDED,
                        f"{error}; {error.inserted} of {len(request.items)} items inserted",
                    )
                except Cancelled as error:
                    context.abort(grpc.StatusCode.CANCELLED, str(error))
                if request.end_of_episode:
                    open_episodes.discard(key)
                yield replay_pb2.InsertResponse(
                    request_id=request.request_id, items_inserted=inserted
                )
        finally:
            for name, episode_id in open_episodes:
                self.tables[name].end_episode(episode_id)
            self._count("writers", -1)

    def SampleStream(self, request, context):
        table = self._table(request.table, context)
        if request.batch_size < 1:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "batch_size must be >= 1")
        self._count("samplers", 1)
        gone = self._watch_client(context)
        try:
            sent = 0
            while context.is_active() and (request.batches == 0 or sent < request.batches):
                try:
                    batch = table.sample_rows(
                        request.batch_size, request.timeout_s or DEFAULT_TIMEOUT_S, gone
                    )
                except DeadlineExceeded as error:
                    context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, str(error))
                except Cancelled as error:
                    context.abort(grpc.StatusCode.CANCELLED, str(error))
                response = replay_pb2.SampleResponse()
                fill_tensor(response.rows, batch.rows)
                fill_tensor(response.window, batch.window)
                for name, values in batch.fields.items():
                    fill_tensor(response.fields[name], values)
                yield response
                sent += 1
        finally:
            self._count("samplers", -1)

    def ServerInfo(self, request, context):
        version, size, age, metadata = self.params.info()
        reported, actors, recent = self.episodes.info()
        with self._lock:
            writers, samplers = self.writers, self.samplers
        return replay_pb2.ServerInfoResponse(
            tables=[replay_pb2.TableInfo(**t.stats()) for t in self.tables.values()],
            params=replay_pb2.ParamsInfo(
                version=version, size_bytes=size, age_seconds=age, metadata=metadata
            ),
            writers=writers,
            samplers=samplers,
            uptime_seconds=time.monotonic() - self.started,
            episodes=replay_pb2.EpisodesInfo(reported=reported, actors=actors, recent=recent),
        )

    def Reset(self, request, context):
        self._table(request.table, context).reset()
        return replay_pb2.ResetResponse()

    def Checkpoint(self, request, context):
        if self.checkpointer is None:
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                "this server keeps no checkpoints: start it with --checkpoint-dir",
            )
        return replay_pb2.CheckpointResponse(path=str(self.checkpointer()))

    def SetParams(self, pieces, context):
        first, data = None, bytearray()
        for piece in pieces:
            if first is None:
                first = piece
                if piece.total_bytes > self.params.max_bytes:
                    context.abort(
                        grpc.StatusCode.RESOURCE_EXHAUSTED,
                        f"a parameter blob of {piece.total_bytes} bytes is over this server's "
                        f"limit of {self.params.max_bytes}",
                    )
            data += piece.data
            if len(data) > first.total_bytes:
                context.abort(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"the pieces hold more than the {first.total_bytes} bytes announced",
                )
        if first is None or len(data) != first.total_bytes:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"incomplete parameter blob: {len(data)} of "
                f"{first.total_bytes if first else '?'} bytes arrived",
            )
        self.params.set(first.version, bytes(data), dict(first.metadata))
        return replay_pb2.SetParamsResponse(version=first.version)

    def GetParams(self, request, context):
        newer = self.params.newer_than(request.newer_than)
        if newer is None:
            return
        version, blob, metadata = newer
        for start in range(0, max(len(blob), 1), PARAMS_PIECE_BYTES):
            yield replay_pb2.ParamsPiece(
                version=version if start == 0 else 0,
                total_bytes=len(blob) if start == 0 else 0,
                metadata=metadata if start == 0 else {},
                data=blob[start : start + PARAMS_PIECE_BYTES],
            )

    def ReportEpisodes(self, request, context):
        try:
            self.episodes.add(request.episodes)
        except ValueError as error:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(error))
        return replay_pb2.ReportEpisodesResponse()


class ReplayServer:
    """The gRPC server with its tables, health service and graceful stop."""

    def __init__(
        self,
        tables: list[TableConfig],
        host: str = "127.0.0.1",
        port: int = 8000,
        max_workers: int = 64,
        max_message_bytes: int = MAX_MESSAGE_BYTES,
        max_params_bytes: int = 1 << 30,
        checkpoint_dir=None,
        checkpoint_every: float | None = None,
        log=print,
    ):
        self.tables = {config.name: Table(config) for config in tables}
        self.params = ParamStore(max_params_bytes)
        self.checkpoint_dir = checkpoint_dir
        self.checkpoint_every = checkpoint_every
        self.log = log
        self._stopping = threading.Event()
        self._checkpoint_lock = threading.Lock()
        if checkpoint_dir is not None:
            self._load_checkpoint()
        self.service = ReplayService(
            self.tables, self.params, self.checkpoint if checkpoint_dir is not None else None
        )
        options = [
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.so_reuseport", 0),
        ]
        self.grpc_server = grpc.server(
            futures.ThreadPoolExecutor(max_workers, thread_name_prefix="replay"), options=options
        )
        replay_pb2_grpc.add_ReplayServicer_to_server(self.service, self.grpc_server)
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.grpc_server)
        try:
            self.port = self.grpc_server.add_insecure_port(f"{host}:{port}")
        except RuntimeError:
            self.port = 0
        if self.port == 0:
            raise OSError(
                f"cannot listen on {host}:{port}: the port is taken, "
                "or the address is not one of this machine's"
            )
        self.address = f"{host}:{self.port}"

    def start(self) -> None:
        self.grpc_server.start()
        for name in ("", SERVICE):
            self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        if self.checkpoint_dir is not None and self.checkpoint_every:
            threading.Thread(target=self._checkpoint_periodically, daemon=True).start()

    def stop(self, grace: float = 5.0) -> None:
        """Stop taking calls, cancel the waiting ones, checkpoint (with --checkpoint-dir), and
        let the calls still running finish for ``grace`` s."""
        self._stopping.set()
        self.health.enter_graceful_shutdown()
        for table in self.tables.values():
            table.close()
        if self.checkpoint_dir is not None:
            self.log(f"checkpoint written to {self.checkpoint()}")
        self.grpc_server.stop(grace).wait()

    def checkpoint(self):
        """Write a checkpoint; keep the newest KEEP_CHECKPOINTS. Returns its path."""
        with self._checkpoint_lock:  # the RPC, the timer and SIGTERM may overlap
            snapshots = [table.snapshot() for table in self.tables.values()]
            newer = self.params.newer_than(-1)
            params = (newer[0], newer[1], newer[2]) if newer else (0, b"", {})
            path = checkpoint.write(self.checkpoint_dir, snapshots, params)
            for old in sorted(path.parent.glob(f"*{checkpoint.SUFFIX}"))[:-KEEP_CHECKPOINTS]:
                old.unlink()
            return path

    def _checkpoint_periodically(self) -> None:
        while not self._stopping.wait(self.checkpoint_every):
            try:
                self.log(f"checkpoint written to {self.checkpoint()}")
            except OSError as error:
                self.log(f"checkpoint failed, will retry: {error}")

    def _load_checkpoint(self) -> None:
        found = checkpoint.newest_valid(self.checkpoint_dir, self.log)
        if found is None:
            self.log(f"no checkpoint in {self.checkpoint_dir}: starting empty")
            return
        path, snapshots, params = found
        for snap in snapshots:
            table = self.tables.get(snap["name"])
            if table is None:
                self.log(f"checkpoint {path}: table {snap['name']!r} is not in the config, dropped")
                continue
            table.restore(snap)
        if params is not None and params[0] > 0:
            self.params.set(*params)
        sizes = ", ".join(f"{t.config.name} {t.size:,} items" for t in self.tables.values())
        self.log(
            f"restored checkpoint {path}: {sizes}; params version {params[0] if params else 0}"
        )

    def wait(self, timeout: float | None = None) -> bool:
        return self.grpc_server.wait_for_termination(timeout)
