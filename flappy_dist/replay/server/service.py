"""The replay service's handlers (replay.proto's Replay), the token check in front of them and
the limits every request is checked against before any work. They run on the server's event
loop (process.py owns it, the ports and the timers).

Every handler turns the table's errors into gRPC status codes and leaves the server running:
NOT_FOUND for an unknown table, INVALID_ARGUMENT for data that do not fit (the table is left
untouched), DEADLINE_EXCEEDED when the rate limiter held a call past its timeout, CANCELLED
when the server shuts down. Items are created whole, so nothing half-written stays. A writer
that goes away leaves its open episodes waiting for it ``writer_grace_s``: it reconnects and
resends what was not confirmed (the table stores nothing twice) and its episodes go on; after
the grace they end. An episode the table cannot continue is answered ``episode_lost``. Limits
(``ServerLimits``: open streams, insert bytes pending) answer RESOURCE_EXHAUSTED naming the
limit, and ServerInfo answers whatever the streams are doing.
"""

import asyncio
import collections
import contextlib
import math
import secrets
import time

import grpc

from flappy_dist.proto import replay_pb2, replay_pb2_grpc
from flappy_dist.replay.chunk_codec import ChunkError
from flappy_dist.replay.protocol import (
    ACTOR_METADATA,
    MAX_MESSAGE_BYTES,
    MAX_MUTATIONS,
    PARAMS_PIECE_BYTES,
    SERVICE,
)
from flappy_dist.replay.server.auth import Roles, Verdict
from flappy_dist.replay.server.episodes import MAX_TEXT, EpisodeLog
from flappy_dist.replay.server.fleet import Fleet
from flappy_dist.replay.server.params import ParamStore
from flappy_dist.replay.server.rate_limiter import Cancelled, DeadlineExceeded
from flappy_dist.replay.server.sampling import (
    MAX_CREDIT,
    CodebookSent,
    Credit,
    CreditError,
    sample_response,
)
from flappy_dist.replay.server.table import EpisodeLost, InvalidInsert, Table
from flappy_dist.replay.spec import ServerLimits

DEFAULT_TIMEOUT_S = 10.0
MAX_TIMEOUT_S = 3600.0  # the longest a call may ask to wait for the rate limiter
ACTIVE_S = 60.0  # an actor that reported within this long counts as active
EXPIRE_EVERY_S = 1.0  # how often episodes awaiting a gone writer are looked at
MAX_CHUNK_STEPS = 1 << 16  # steps one insert request may carry (a writer sends 64)
MAX_REPORT_EPISODES = 10_000  # episodes one report may carry
MAX_METADATA = 64  # entries of a parameter blob's metadata, each key and value <= MAX_TEXT
FIRST_REQUEST_S = 30.0  # how long a new sample stream may take to send its first request


def wait_limit(timeout_s: float) -> float:
    """The wait a request asked for: DEFAULT_TIMEOUT_S if it gave none (or no number),
    at most MAX_TIMEOUT_S."""
    if not math.isfinite(timeout_s) or timeout_s <= 0:
        return DEFAULT_TIMEOUT_S
    return min(timeout_s, MAX_TIMEOUT_S)


class _Wakeup:
    """Wakes the coroutines waiting on one table's rate limiter. The table calls ``notify``
    from whichever thread changed it; the waiters live on the event loop. Samples wait on
    ``event``; inserts queue in ``inserts`` in the order they came, each on an event of its
    own, and a change wakes only the oldest: it is admitted first."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self._loop = loop
        self.event = asyncio.Event()
        self.waiters = 0
        self.inserts: collections.deque[asyncio.Event] = collections.deque()

    def notify(self) -> None:
        if self.waiters:
            self._loop.call_soon_threadsafe(self.wake)

    def wake(self) -> None:
        """Wake the waiting samples and the oldest waiting insert; on the event loop."""
        self.event.set()
        self.event = asyncio.Event()
        if self.inserts:
            self.inserts[0].set()


_HANDLERS = {
    (False, False): grpc.unary_unary_rpc_method_handler,
    (False, True): grpc.unary_stream_rpc_method_handler,
    (True, False): grpc.stream_unary_rpc_method_handler,
    (True, True): grpc.stream_stream_rpc_method_handler,
}
LOGGED_REFUSALS = 100  # refusals logged one by one; after that, one in every 1,000


def method_handlers(service, names=None) -> grpc.GenericRpcHandler:
    """The service's handlers (those of ``names`` only, if given) as replay_pb2_grpc makes them,
    except that SampleStream's responses go out as the bytes its handler serialized
    (``sample_response``)."""
    handlers = {}
    for method in replay_pb2.DESCRIPTOR.services_by_name["Replay"].methods:
        if names is not None and method.name not in names:
            continue
        request = getattr(replay_pb2, method.input_type.name)
        response = getattr(replay_pb2, method.output_type.name)
        serializer = None if method.name == "SampleStream" else response.SerializeToString
        make = _HANDLERS[method.client_streaming, method.server_streaming]
        handlers[method.name] = make(getattr(service, method.name), request.FromString, serializer)
    return grpc.method_handlers_generic_handler(SERVICE, handlers)


def behavior_of(handler: grpc.RpcMethodHandler):
    """The function behind an RpcMethodHandler, whichever of the four kinds it is."""
    kinds = (handler.unary_unary, handler.unary_stream, handler.stream_unary, handler.stream_stream)
    return next(f for f in kinds if f is not None)


def with_behavior(handler: grpc.RpcMethodHandler, behavior) -> grpc.RpcMethodHandler:
    """A handler of ``handler``'s kind and (de)serializers whose function is ``behavior``."""
    make = _HANDLERS[handler.request_streaming, handler.response_streaming]
    return make(behavior, handler.request_deserializer, handler.response_serializer)


class AuthInterceptor(grpc.aio.ServerInterceptor):
    """Lets a call through only if its token's role allows its method (health is open);
    counts the refusals in ``auth`` (an AuthInfo) and logs them with the peer's address.
    ``replace`` puts new roles in force and ends the open calls of tokens they no longer
    hold (UNAUTHENTICATED)."""

    def __init__(self, roles: Roles, auth: replay_pb2.AuthInfo, log):
        self.roles, self.auth, self.log = roles, auth, log
        self._open: dict[asyncio.Task, tuple[str, str]] = {}  # call -> (its token's hash, role)
        self._revoked: set[asyncio.Task] = set()

    def replace(self, roles: Roles) -> int:
        """Put ``roles`` in force; end the open calls whose token they lack, give another
        role, or that has expired. Returns how many calls it ended. Runs on the replay port's
        loop; a control port's call runs on a loop of its own (control.py)."""
        self.roles = roles
        ended = [
            task
            for task, (digest, role) in list(self._open.items())
            if not roles.holds(digest, role)
        ]
        for task in ended:
            self._revoked.add(task)
            with contextlib.suppress(RuntimeError):  # a control call's loop closed: it ended
                task.get_loop().call_soon_threadsafe(task.cancel)
        return len(ended)

    def _guarded(self, handler, verdict: Verdict):
        """``handler`` with its call registered under its token while it runs."""
        behavior = behavior_of(handler)
        key = (verdict.digest, verdict.role)

        @contextlib.asynccontextmanager
        async def registered(context):
            task = asyncio.current_task()
            self._open[task] = key
            try:
                yield
            except asyncio.CancelledError:
                if task not in self._revoked:
                    raise
                await context.abort(grpc.StatusCode.UNAUTHENTICATED, "token revoked")
            finally:
                self._open.pop(task, None)
                self._revoked.discard(task)

        if handler.response_streaming:

            async def call(request, context):
                async with registered(context):
                    async for response in behavior(request, context):
                        yield response

        else:

            async def call(request, context):
                async with registered(context):
                    return await behavior(request, context)

        return with_behavior(handler, call)

    async def intercept_service(self, continuation, details):
        handler = await continuation(details)
        verdict = self.roles.check(details.method, details.invocation_metadata or ())
        if handler is None or (verdict.code is None and verdict.digest is None):
            return handler  # no such method, or a health check
        if verdict.code is None:
            return self._guarded(handler, verdict)
        field = verdict.code.lower()
        setattr(self.auth, field, getattr(self.auth, field) + 1)
        refused = self.auth.unauthenticated + self.auth.permission_denied
        code = getattr(grpc.StatusCode, verdict.code)

        async def refuse(request, context):
            if refused <= LOGGED_REFUSALS or refused % 1000 == 0:
                self.log(f"refused {verdict.code} from {context.peer()}: {verdict.message}")
            await context.abort(code, verdict.message)

        return with_behavior(handler, refuse)


class ReplayService(replay_pb2_grpc.ReplayServicer):
    """The handlers; every method runs on the replay port's event loop, and CONTROL_METHODS
    also on the control port's (they touch only what takes a lock of its own)."""

    def __init__(
        self,
        tables: dict[str, Table],
        params: ParamStore,
        limits: ServerLimits,
        loop: asyncio.AbstractEventLoop,
        checkpoints=None,
        max_message_bytes: int = MAX_MESSAGE_BYTES,
        auth: replay_pb2.AuthInfo | None = None,
    ):
        self.tables = tables
        self.params = params
        self.limits = limits
        self.max_message_bytes = max_message_bytes
        self.auth = auth or replay_pb2.AuthInfo()  # the interceptor counts refusals in it
        self.checkpoints = checkpoints  # a Checkpointer; None: no --checkpoint-dir
        self.control_port = 0  # the server's control port, once bound (0: none)
        self.server_id = secrets.token_hex(8)
        self.started = time.monotonic()
        self.writers = 0
        self.samplers = 0
        self.pending_insert_bytes = 0
        self.refused_streams = 0
        self.refused_inserts = 0
        self.episodes = EpisodeLog()
        self.fleet = Fleet()
        # (table, episode id) -> loop time its writer's stream broke: the episode waits for it
        self.awaiting_writer: dict[tuple[str, int], float] = {
            (name, episode): loop.time()  # a restored table's open episodes, too
            for name, table in tables.items()
            for episode in table.open_episodes()
        }
        self.episodes_abandoned = 0
        # (table, episode id) -> the open-episode set of the stream that wrote it last: a
        # stream that breaks leaves only its own episodes awaiting (not one a writer that
        # reconnected goes on with on a new stream while the old one lingers)
        self._writing: dict[tuple[str, int], set] = {}
        self._loop = loop
        self._wakeups = {}
        for name, table in tables.items():
            self._wakeups[name] = wakeup = _Wakeup(loop)
            table.on_change(wakeup.notify)

    async def _table(self, name: str, context) -> Table:
        table = self.tables.get(name)
        if table is None:
            await context.abort(
                grpc.StatusCode.NOT_FOUND,
                f"no table {name[:MAX_TEXT]!r} on this server; its tables: {sorted(self.tables)}",
            )
        return table

    @contextlib.asynccontextmanager
    async def _stream(self, kind: str, context):
        """Count an open stream of ``kind`` ('writers' or 'samplers'), within max_streams."""
        if self.writers + self.samplers >= self.limits.max_streams:
            self.refused_streams += 1
            await context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"this server already holds its limit of {self.limits.max_streams} open streams "
                "(replay.max_streams in its config): raise it, or run fewer actors per server",
            )
        setattr(self, kind, getattr(self, kind) + 1)
        try:
            yield
        finally:
            setattr(self, kind, getattr(self, kind) - 1)

    async def _wait(self, table: Table, ready, timeout: float, inserting: bool) -> None:
        """Await ``ready()``, a non-blocking attempt, until it succeeds: DeadlineExceeded after
        ``timeout`` s, Cancelled once the table closes. A client that goes away cancels the
        handler's task, and with it this wait. Inserts take their turns in the order they came
        to wait (only the oldest tries), so that a stream whose chunks keep coming cannot take
        what the limiter admits from the others: a rationed fleet moves evenly."""
        limiter = table.limiter
        limiter.check_open(inserting)
        wakeup = self._wakeups[table.config.name]
        if not (inserting and wakeup.inserts) and ready():
            return
        turn = asyncio.Event() if inserting else None
        if inserting:
            wakeup.inserts.append(turn)
        deadline = self._loop.time() + timeout
        wakeup.waiters += 1
        try:
            with limiter.waiting(inserting):
                while True:
                    if inserting:
                        event = turn
                        event.clear()  # before trying: a change after the try sets it
                        tries = wakeup.inserts[0] is turn
                    else:
                        event, tries = wakeup.event, True
                    if tries and ready():
                        return
                    limiter.check_open(inserting)
                    remaining = deadline - self._loop.time()
                    if remaining <= 0:
                        raise limiter.timed_out(inserting, timeout)
                    # Not asyncio.wait_for: on Python < 3.12 it can swallow a cancellation that
                    # comes as the event is set, and a gone client's wait would linger on.
                    timer = self._loop.call_later(remaining, event.set)
                    try:
                        await event.wait()
                    finally:
                        timer.cancel()
        finally:
            wakeup.waiters -= 1
            if inserting:
                first = wakeup.inserts[0] is turn
                wakeup.inserts.remove(turn)
                if first and wakeup.inserts:  # the next one's turn, whatever ended this one
                    wakeup.inserts[0].set()

    async def InsertStream(self, requests, context):
        actor = dict(context.invocation_metadata()).get(ACTOR_METADATA, "")
        open_episodes: set[tuple[str, int]] = set()
        async with self._stream("writers", context):
            if actor:
                self.fleet.stream_opened(actor)
            try:
                async for request in requests:
                    table = await self._table(request.table, context)
                    size = request.ByteSize()
                    limit = self.limits.max_pending_insert_bytes
                    if self.pending_insert_bytes + size > limit:
                        self.refused_inserts += 1
                        await context.abort(
                            grpc.StatusCode.RESOURCE_EXHAUSTED,
                            f"the server holds {self.pending_insert_bytes:,} bytes of inserts "
                            f"waiting for its tables; this request of {size:,} would pass its "
                            f"limit of {limit:,} (replay.max_pending_insert_bytes)",
                        )
                    self.pending_insert_bytes += size
                    try:
                        async for response in self._insert(table, request, open_episodes, context):
                            yield response
                    finally:
                        self.pending_insert_bytes -= size
            finally:
                broke = self._loop.time()
                for key in open_episodes:  # they wait for the writer to come back
                    if self._writing.get(key) is open_episodes:
                        del self._writing[key]
                        self.awaiting_writer[key] = broke
                if actor:
                    self.fleet.stream_closed(actor)

    async def _insert(self, table: Table, request, open_episodes: set, context):
        """The answers to one chunk: a progress report each time the rate limiter admits some of
        its items while it waits, then its own answer. The wait may last ``timeout_s`` without
        an item admitted."""
        ahead = table.signature.lookahead  # an episode's end brings its last items
        if request.steps > MAX_CHUNK_STEPS or len(request.items) > request.steps + ahead:
            await context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"an insert request carries at most {MAX_CHUNK_STEPS} steps and {ahead} "
                f"item(s) more than its steps (the steps the table's items look on); this one: "
                f"{request.steps} steps, {len(request.items)} items",
            )
        key = (request.table, request.episode_id)
        self.awaiting_writer.pop(key, None)  # its writer is back
        open_episodes.add(key)
        self._writing[key] = open_episodes
        try:
            pending = table.begin_insert(
                request.episode_id,
                request.first_step,
                request.steps,
                {column.name: column.data for column in request.columns},
                list(request.items),
                end_of_episode=request.end_of_episode,
                priorities=list(request.priorities) or None,
            )
        except EpisodeLost:
            open_episodes.discard(key)
            self._writing.pop(key, None)
            table.end_episode(request.episode_id)  # what it holds stays; it takes no more
            yield replay_pb2.InsertResponse(request_id=request.request_id, episode_lost=True)
            return
        except (ChunkError, InvalidInsert) as error:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(error))
        try:
            reported = 0
            while not pending.done:
                if pending.created > reported:
                    reported = pending.created
                    yield replay_pb2.InsertResponse(
                        request_id=request.request_id, items_inserted=reported, progress=True
                    )

                def admitted(before=pending.created) -> bool:  # all, or some since before
                    return table.advance(pending) or pending.created > before

                await self._wait(table, admitted, wait_limit(request.timeout_s), True)
        except DeadlineExceeded as error:
            await context.abort(
                grpc.StatusCode.DEADLINE_EXCEEDED,
                f"{error}; {pending.created} of {len(pending.items)} items inserted",
            )
        except Cancelled as error:
            await context.abort(grpc.StatusCode.CANCELLED, str(error))
        finally:
            table.finish(pending)
        if request.end_of_episode:
            open_episodes.discard(key)
            self._writing.pop(key, None)
        yield replay_pb2.InsertResponse(
            request_id=request.request_id, items_inserted=pending.created
        )

    async def expire_awaiting_writers(self) -> None:
        """End the episodes whose writer has been gone longer than writer_grace_s."""
        while True:
            await asyncio.sleep(EXPIRE_EVERY_S)
            too_old = self._loop.time() - self.limits.writer_grace_s
            for key, since in list(self.awaiting_writer.items()):
                if since < too_old:
                    del self.awaiting_writer[key]
                    self.tables[key[0]].end_episode(key[1])
                    self.episodes_abandoned += 1

    async def _batch(self, table: Table, request, sent, credit: "Credit") -> bytes | None:
        """Once the client's credit covers a batch, wait for the rate limiter, draw one, and
        build its response (on the loop: a thread of its own for it only traded the GIL back
        and forth). None: the client half-closed and its credit is spent."""
        if not await credit.take(request.batch_size):
            return None
        drawn = None

        def draw() -> bool:
            nonlocal drawn
            drawn = table.try_draw(request.batch_size)
            return drawn is not None

        await self._wait(table, draw, wait_limit(request.timeout_s), False)
        return sample_response(table, drawn, sent)

    async def SampleStream(self, requests, context):
        requests = requests.__aiter__()
        try:
            request = await asyncio.wait_for(anext(requests, None), FIRST_REQUEST_S)
        except TimeoutError:
            request = None
        if request is None:
            await context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"a sample stream begins with a SampleRequest (table, batch_size, credit) "
                f"within {FIRST_REQUEST_S:g} s",
            )
        table = await self._table(request.table, context)
        if not 1 <= request.batch_size <= self.limits.max_batch_size:
            await context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"batch_size must be from 1 to {self.limits.max_batch_size} "
                f"(replay.max_batch_size), got {request.batch_size}",
            )
        if not request.batch_size <= request.credit <= MAX_CREDIT:
            await context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"a sample stream's first request grants credit for at least one batch "
                f"({request.batch_size} items) and at most {MAX_CREDIT:,}, got {request.credit} "
                "(a sampler older than this server's flow control? update flappy-dist)",
            )
        size = request.batch_size * table.max_item_bytes
        if size > self.max_message_bytes:
            await context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"a batch of {request.batch_size} items may take {size:,} bytes, over this "
                f"server's message limit of {self.max_message_bytes:,} (--max-message-mb): "
                f"ask for at most {self.max_message_bytes // table.max_item_bytes} items",
            )
        async with self._stream("samplers", context):
            # One batch ahead, within the credit: the next is drawn and built while this one
            # is on its way (a closed stream may leave one drawn batch unsent, counted).
            credit = Credit(request.credit)
            grants = asyncio.ensure_future(credit.read(requests))
            codebook = CodebookSent()
            sent, pending = 0, asyncio.ensure_future(self._batch(table, request, codebook, credit))
            try:
                while True:
                    try:
                        response = await pending
                    except DeadlineExceeded as error:
                        await context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, str(error))
                    except Cancelled as error:
                        await context.abort(grpc.StatusCode.CANCELLED, str(error))
                    except CreditError as error:
                        await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(error))
                    if response is None:  # half-closed, its credit spent
                        return
                    sent += 1
                    more = request.batches == 0 or sent < request.batches
                    if more:
                        pending = asyncio.ensure_future(
                            self._batch(table, request, codebook, credit)
                        )
                    yield response
                    if not more:
                        return
            finally:
                pending.cancel()
                grants.cancel()

    async def ServerInfo(self, request, context):
        return self.info()

    async def TableSignature(self, request, context):
        sig = (await self._table(request.table, context)).signature
        return replay_pb2.TableSignatureResponse(
            fields=sig.described(),
            stacked=sig.stacked or "",
            stack=sig.stack,
            horizon=sig.horizon,
            sequence_length=sig.sequence.length if sig.sequence else 0,
            sequence_period=sig.sequence.period if sig.sequence else 0,
        )

    def info(self) -> replay_pb2.ServerInfoResponse:
        """Everything ServerInfo answers (the metrics read it too, from their thread)."""
        version, size, age, metadata = self.params.info()
        reported, recent, rungs = self.episodes.info()
        return replay_pb2.ServerInfoResponse(
            tables=[replay_pb2.TableInfo(**t.stats()) for t in self.tables.values()],
            params=replay_pb2.ParamsInfo(
                version=version, size_bytes=size, age_seconds=age, metadata=metadata
            ),
            writers=self.writers,
            samplers=self.samplers,
            uptime_seconds=time.monotonic() - self.started,
            episodes=replay_pb2.EpisodesInfo(
                reported=reported,
                actors=self.fleet.active(ACTIVE_S),
                recent=recent,
                rungs=rungs,
            ),
            actors=[replay_pb2.ActorStatus(**a) for a in self.fleet.info()],
            limits=replay_pb2.ServerLimits(
                max_streams=self.limits.max_streams,
                max_pending_insert_bytes=self.limits.max_pending_insert_bytes,
                pending_insert_bytes=self.pending_insert_bytes,
                refused_streams=self.refused_streams,
                refused_inserts=self.refused_inserts,
                max_batch_size=self.limits.max_batch_size,
                writer_grace_s=self.limits.writer_grace_s,
                episodes_awaiting_writer=len(self.awaiting_writer),
                episodes_abandoned=self.episodes_abandoned,
            ),
            auth=self.auth,
            control_port=self.control_port,
            server_id=self.server_id,
            checkpoints=self.checkpoints.info() if self.checkpoints else None,
        )

    async def Reset(self, request, context):
        (await self._table(request.table, context)).reset()
        return replay_pb2.ResetResponse()

    async def Checkpoint(self, request, context):
        if self.checkpoints is None:
            await context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                "this server keeps no checkpoints: start it with --checkpoint-dir",
            )
        try:
            path = await asyncio.get_running_loop().run_in_executor(None, self.checkpoints.write)
        except OSError:
            await context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"the checkpoint failed: {self.checkpoints.last_error}; nothing was left "
                "behind and the server serves on: free space there and ask again",
            )
        return replay_pb2.CheckpointResponse(path=str(path))

    async def SetParams(self, pieces, context):
        first, data = None, bytearray()
        async for piece in pieces:
            if first is None:
                first = piece
                if piece.total_bytes > self.params.max_bytes:
                    await context.abort(
                        grpc.StatusCode.RESOURCE_EXHAUSTED,
                        f"a parameter blob of {piece.total_bytes} bytes is over this server's "
                        f"limit of {self.params.max_bytes}",
                    )
                texts = [*piece.metadata.keys(), *piece.metadata.values()]
                if len(piece.metadata) > MAX_METADATA or max(map(len, texts), default=0) > MAX_TEXT:
                    await context.abort(
                        grpc.StatusCode.INVALID_ARGUMENT,
                        f"parameter metadata may hold {MAX_METADATA} entries of at most "
                        f"{MAX_TEXT} characters each",
                    )
            elif piece.version not in (0, first.version):
                await context.abort(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"one SetParams stream carries one version: a piece of version "
                    f"{piece.version} came after pieces of version {first.version}",
                )
            data += piece.data
            if len(data) > first.total_bytes:
                await context.abort(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"the pieces hold more than the {first.total_bytes} bytes announced",
                )
        if first is None or len(data) != first.total_bytes:
            await context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"incomplete parameter blob: {len(data)} of "
                f"{first.total_bytes if first else '?'} bytes arrived",
            )
        self.params.set(first.version, bytes(data), dict(first.metadata))
        return replay_pb2.SetParamsResponse(version=first.version)

    async def GetParams(self, request, context):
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

    async def MutatePriorities(self, request, context):
        return await self._mutate_priorities(request, context)

    async def MutatePrioritiesStream(self, request_iterator, context):
        async for request in request_iterator:
            yield await self._mutate_priorities(request, context)

    async def _mutate_priorities(self, request, context):
        table = await self._table(request.table, context)
        count = len(request.keys) + len(request.delete_keys)
        if count > MAX_MUTATIONS:
            await context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"a MutatePriorities request carries at most {MAX_MUTATIONS:,} keys (updates and "
                f"deletes); this one: {count:,}: send them in several",
            )
        try:
            updated, deleted, unknown = table.mutate_priorities(
                request.keys, request.priorities, request.delete_keys
            )
        except ValueError as error:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(error))
        return replay_pb2.MutatePrioritiesResponse(
            updated=updated, deleted=deleted, unknown=unknown
        )

    async def ReportEpisodes(self, request, context):
        if len(request.episodes) > MAX_REPORT_EPISODES or len(request.status.name) > MAX_TEXT:
            await context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"a report carries at most {MAX_REPORT_EPISODES} episodes and an actor name of "
                f"at most {MAX_TEXT} characters",
            )
        try:
            self.episodes.add(request.episodes)
        except ValueError as error:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(error))
        if request.status.name:
            self.fleet.report(request.status, context.peer())
        version, size, age, metadata = self.params.info()
        return replay_pb2.ReportEpisodesResponse(
            params=replay_pb2.ParamsInfo(
                version=version, size_bytes=size, age_seconds=age, metadata=metadata
            )
        )
