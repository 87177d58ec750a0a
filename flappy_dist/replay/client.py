"""Client side of the replay service: connect, write episodes, sample batches, get/set params.

Every call has a timeout. A server that is not there is reported with the address tried; the
server's own status codes come back as ``ReplayError`` with its message.
"""

import collections
import dataclasses
import itertools
import pathlib
import queue
import threading
import time

import grpc
import numpy as np

from flappy_dist.proto import replay_pb2, replay_pb2_grpc
from flappy_dist.replay.auth import METADATA as TOKEN_METADATA
from flappy_dist.replay.chunk_codec import Field, encode_column
from flappy_dist.replay.server import (
    ACTOR_METADATA,
    MAX_MESSAGE_BYTES,
    PARAMS_PIECE_BYTES,
    SERVICE,
)
from flappy_dist.replay.tls import diagnose


class ReplayError(RuntimeError):
    """The server refused a call, or could not be reached; ``code`` is the gRPC status."""

    def __init__(self, message: str, code: grpc.StatusCode | None = None):
        super().__init__(message)
        self.code = code

    def __reduce__(self):  # keeps the code when a sampler process sends one to the learner
        return ReplayError, (str(self), self.code)


class WriterCancelled(RuntimeError):
    """A writer's cancel event was set while it waited for the server to take a chunk."""


CANCEL_CHECK_S = 0.5  # how often a waiting writer looks at its cancel event
# A cut link is noticed within keepalive time + timeout (the server allows pings every 5 s),
# and a lost server is tried again at least every 2 s.
CHANNEL_OPTIONS = [
    ("grpc.keepalive_time_ms", 10_000),
    ("grpc.keepalive_timeout_ms", 5_000),
    ("grpc.keepalive_permit_without_calls", 1),
    ("grpc.initial_reconnect_backoff_ms", 250),
    ("grpc.max_reconnect_backoff_ms", 2_000),
    ("grpc.http2.max_frame_size", 1 << 22),
]


def _error(address: str, error: grpc.RpcError) -> ReplayError:
    code = error.code()
    if code == grpc.StatusCode.UNAVAILABLE:
        return ReplayError(f"replay server {address} is unavailable: {error.details()}", code)
    return ReplayError(f"replay server {address}: {code.name}: {error.details()}", code)


def from_tensor(tensor: replay_pb2.Tensor) -> np.ndarray:
    return np.frombuffer(tensor.data, dtype=np.dtype(tensor.dtype)).reshape(tuple(tensor.shape))


@dataclasses.dataclass(frozen=True)
class Security:
    """How a client proves who it is and checks the server: a bearer token, and TLS files
    (PEM): the CA that signed the server's certificate, and the client's own certificate and
    key for mutual TLS. All optional: nothing set is plaintext without a token (loopback)."""

    token: str | None = None
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None

    def credentials(self) -> grpc.ChannelCredentials | None:
        if self.tls_ca is None:
            if self.tls_cert or self.tls_key:
                raise ReplayError("a client certificate (--tls-cert/--tls-key) needs --tls-ca")
            return None
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ReplayError("give --tls-cert and --tls-key together (mutual TLS), or neither")
        return grpc.ssl_channel_credentials(
            root_certificates=_read(self.tls_ca, "--tls-ca"),
            private_key=_read(self.tls_key, "--tls-key") if self.tls_key else None,
            certificate_chain=_read(self.tls_cert, "--tls-cert") if self.tls_cert else None,
        )


def _read(path: str, flag: str) -> bytes:
    try:
        return pathlib.Path(path).read_bytes()
    except OSError as error:
        raise ReplayError(f"cannot read {flag} {path}: {error.strerror}") from None


class _Token(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """Adds ``authorization: Bearer <token>`` to every call of a channel."""

    def __init__(self, token: str):
        self._metadata = ((TOKEN_METADATA, f"Bearer {token}"),)

    def _details(self, details):
        return details._replace(metadata=(*(details.metadata or ()), *self._metadata))

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._details(details), request)

    intercept_unary_stream = intercept_unary_unary
    intercept_stream_unary = intercept_unary_unary
    intercept_stream_stream = intercept_unary_unary


class Retry:
    """Calls again, with backoff, what failed because the server is away (restarting, a cut
    link), until it has been away ``timeout`` s in a row; then ReplayError naming the server.
    ``retries`` counts the calls that failed; ``log`` hears when the server goes and returns."""

    AWAY = (
        grpc.StatusCode.UNAVAILABLE,
        grpc.StatusCode.CANCELLED,
        grpc.StatusCode.DEADLINE_EXCEEDED,
    )
    MAX_DELAY_S = 8.0

    def __init__(
        self, address: str, timeout: float, log=print, stop: threading.Event | None = None
    ):
        self.address, self.timeout, self.log = address, timeout, log
        self.stop = stop or threading.Event()  # once set, a wait ends at once
        self.retries = 0
        self.away_since: float | None = None
        self._delay = 0.25

    def call(self, method, *args, what: str = "a call"):
        """``method(*args)``, retried while the server is away."""
        while True:
            try:
                result = method(*args)
            except ReplayError as error:
                self.failed(error, what)
                continue
            self.succeeded()
            return result

    def failed(self, error: ReplayError, what: str) -> None:
        """After a failure: raise it unless the server is away, else wait before the retry."""
        if error.code not in self.AWAY or self.stop.is_set():
            raise error
        now = time.monotonic()
        if self.away_since is None:
            self.away_since = now
            self.log(
                f"replay server {self.address} is away ({what}: {error}); retrying for up to "
                f"{self.timeout:g} s"
            )
        if now - self.away_since >= self.timeout:
            raise ReplayError(
                f"replay server {self.address} has been away for {self.timeout:g} s ({what}): "
                "giving up; start it again, or check the address and the link",
                error.code,
            ) from None
        self.retries += 1
        self.stop.wait(self._delay)
        self._delay = min(2 * self._delay, self.MAX_DELAY_S)

    def succeeded(self) -> None:
        if self.away_since is not None:
            self.log(
                f"replay server {self.address} is back after "
                f"{time.monotonic() - self.away_since:.1f} s"
            )
        self.away_since, self._delay = None, 0.25


class ReplayClient:
    """A channel to one replay server."""

    def __init__(self, address: str, timeout: float = 10.0, security: Security | None = None):
        self.address = address
        self.timeout = timeout
        self.security = security = security or Security()
        options = [
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            *CHANNEL_OPTIONS,
        ]
        credentials = security.credentials()
        if credentials is None:
            self.channel = grpc.insecure_channel(address, options=options)
        else:
            self.channel = grpc.secure_channel(address, credentials, options=options)
        try:
            grpc.channel_ready_future(self.channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            self.channel.close()
            raise ReplayError(
                f"no replay server answered at {address} within {timeout:g} s: "
                + diagnose(address, security, timeout)
            ) from None
        calls = self.channel
        if security.token:
            calls = grpc.intercept_channel(self.channel, _Token(security.token))
        self.stub = replay_pb2_grpc.ReplayStub(calls)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _call(self, method, request):
        try:
            return method(request, timeout=self.timeout)
        except grpc.RpcError as error:
            raise _error(self.address, error) from None

    def health(self) -> str:
        """The grpc.health.v1 status of the replay service (SERVING, NOT_SERVING, ...)."""
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        request = health_pb2.HealthCheckRequest(service=SERVICE)
        answer = self._call(health_pb2_grpc.HealthStub(self.channel).Check, request)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(answer.status)

    def server_info(self) -> replay_pb2.ServerInfoResponse:
        return self._call(self.stub.ServerInfo, replay_pb2.ServerInfoRequest())

    def checkpoint(self) -> str:
        """Have the server write a checkpoint; returns its path on the server's machine."""
        return self._call(self.stub.Checkpoint, replay_pb2.CheckpointRequest()).path

    def reset(self, table: str) -> None:
        self._call(self.stub.Reset, replay_pb2.ResetRequest(table=table))

    def set_params(self, blob: bytes, version: int, metadata: dict[str, str] | None = None) -> None:
        """Publish a blob of any size (sent in pieces)."""

        def pieces():
            for start in range(0, max(len(blob), 1), PARAMS_PIECE_BYTES):
                yield replay_pb2.ParamsPiece(
                    version=version if start == 0 else 0,
                    total_bytes=len(blob) if start == 0 else 0,
                    metadata=(metadata or {}) if start == 0 else {},
                    data=blob[start : start + PARAMS_PIECE_BYTES],
                )

        self._call(self.stub.SetParams, pieces())

    def get_params(self, newer_than: int = 0) -> tuple[int, bytes, dict[str, str]] | None:
        """The blob if the server holds one newer than ``newer_than``, else None (cheap)."""
        try:
            pieces = list(
                self.stub.GetParams(
                    replay_pb2.GetParamsRequest(newer_than=newer_than), timeout=self.timeout
                )
            )
        except grpc.RpcError as error:
            raise _error(self.address, error) from None
        if not pieces:
            return None
        return (
            pieces[0].version,
            b"".join(p.data for p in pieces),
            dict(pieces[0].metadata),
        )

    def report_episodes(
        self, episodes: list[dict], status: dict | None = None
    ) -> replay_pb2.ParamsInfo:
        """Tell the server about finished episodes (dicts of the Episode message's fields) and,
        from an actor, about itself (ActorStatus fields); returns the newest params' info."""
        request = replay_pb2.ReportEpisodesRequest(
            episodes=[replay_pb2.Episode(**e) for e in episodes],
            status=replay_pb2.ActorStatus(**(status or {})),
        )
        return self._call(self.stub.ReportEpisodes, request).params

    def sampler(
        self,
        table: str,
        batch_size: int,
        prefetch: int = 4,
        timeout: float | None = None,
        device="cpu",
    ):
        """Batches of ``table`` as torch tensors on ``device`` (replay/sampler.py)."""
        from flappy_dist.replay.sampler import Sampler  # torch: not for every client

        return Sampler(self, table, batch_size, prefetch, timeout or self.timeout, device)

    def writer(
        self,
        table: str,
        chunk_length: int = 64,
        max_in_flight: int = 8,
        cancel: threading.Event | None = None,
        timeout: float | None = None,
        name: str = "",
        horizon: int = 1,
    ):
        return Writer(self, table, chunk_length, max_in_flight, cancel, timeout, name, horizon)


@dataclasses.dataclass
class _Episode:
    """One env's episode as the writer sends it."""

    id: int
    steps: list  # steps not sent yet; the last one may await its action
    next_step: int = 0  # first step not sent yet
    next_item: int = 0  # first transition not created yet
    terminated: bool = False  # a step ended it with terminal=True


class Writer:
    """Writes the episodes of any number of envs over one insert stream, a chunk of
    ``chunk_length`` steps of one env at a time.

    For each env: ``begin_episode(obs, env=i)``, then ``step(action, reward, terminal,
    next_obs, env=i)`` for each transition, then ``end_episode(env=i)``. Each step makes one
    item once the ``horizon`` steps after it are sent (the table's: n-step returns look that far
    ahead); at the end of an episode that terminated, its last items too (their windows repeat
    the last step and their terminal flag ends the return), while an episode cut short (a score
    limit, a stop) keeps its last horizon - 1 steps out, as they cannot be bootstrapped right.
    At most ``max_in_flight`` chunks wait for the server's confirmation: the rate
    limiter's backpressure reaches the caller as a wait (up to the writer's timeout) in
    ``step``. ``name`` (an actor's) travels with the stream, so the server's fleet counts it.

    Nothing is lost, nothing doubled: every chunk is kept until the server confirms it. If the
    server goes away (or restarts), the writer reconnects with backoff, for up to the writer's
    timeout, and sends again what was not confirmed (``reconnects``, ``resent`` count it); the
    server stores nothing twice. Where the server cannot continue an episode (it restarted from
    a checkpoint without the episode's latest steps) it says so, and the writer sends that
    episode's unconfirmed chunks again as a new episode, which then goes on
    (``episodes_lost``): no item's window ever mixes two episodes.
    """

    RECONNECT = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED)

    def __init__(
        self,
        client: ReplayClient,
        table: str,
        chunk_length: int,
        max_in_flight: int,
        cancel: threading.Event | None = None,
        timeout: float | None = None,
        name: str = "",
        horizon: int = 1,
    ):
        if chunk_length < 1:
            raise ValueError(f"chunk_length must be >= 1, got {chunk_length}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.client, self.table, self.chunk_length = client, table, chunk_length
        self.horizon = horizon
        self._max_in_flight = max_in_flight
        self._cancel = cancel  # once set, a send waiting for room raises WriterCancelled
        self._metadata = ((ACTOR_METADATA, name),) if name else None
        # How long a chunk may wait for room (the rate limiter) or a reconnect; the client's.
        self.timeout = client.timeout if timeout is None else timeout
        self._ids = itertools.count(1)
        self._episode_ids = itertools.count(int(np.random.default_rng().integers(1 << 62)))
        self.items_confirmed = 0
        self.reconnects = 0
        self.resent = 0  # chunks sent again after a reconnect
        self.episodes_lost = 0  # episodes the server could not continue: begun anew
        self.waiting: tuple[str, float] | None = None  # (for what, since when) a send waits
        self._episodes: dict[int, _Episode] = {}  # by env
        self._lock = threading.Condition()  # guards what the confirmation thread changes:
        self._unconfirmed: collections.deque = collections.deque()  # requests sent, in order
        self._lost: list = []  # requests answered episode_lost, in order
        self._open_stream()

    def _open_stream(self) -> None:
        self._requests: queue.Queue = queue.Queue()
        self._error: ReplayError | None = None
        self._call = self.client.stub.InsertStream(
            iter(self._requests.get, None), metadata=self._metadata
        )
        self._thread = threading.Thread(target=self._confirmations, daemon=True, name="writer")
        self._thread.start()

    def _confirmations(self) -> None:
        call = self._call
        try:
            for response in call:
                with self._lock:
                    request = self._unconfirmed.popleft()  # answers come in request order
                    self.items_confirmed += response.items_inserted
                    if response.episode_lost:
                        self._lost.append(request)
                    self._lock.notify_all()
        except grpc.RpcError as error:
            with self._lock:
                if call is self._call:
                    self._error = _error(self.client.address, error)
                self._lock.notify_all()  # wake a waiting sender to see the error

    def _reconnect(self) -> None:
        """Open a new stream once the server answers again; send what was not confirmed."""
        self._requests.put(None)
        self._call.cancel()
        deadline = time.monotonic() + self.timeout
        delay = 0.05
        while True:
            try:
                wait = min(delay, self._wait_slice(deadline))
                grpc.channel_ready_future(self.client.channel).result(timeout=wait)
                break
            except grpc.FutureTimeoutError:
                if time.monotonic() >= deadline:
                    raise ReplayError(
                        f"lost replay server {self.client.address} and could not reconnect "
                        f"within {self.timeout:g} s"
                    ) from None
                delay = min(2 * delay, 2.0)
        self._open_stream()
        self.reconnects += 1
        for request in list(self._unconfirmed):  # the old stream's thread has ended
            self._requests.put(request)
            self.resent += 1

    def begin_episode(self, obs, env: int = 0) -> None:
        if env in self._episodes:
            self.end_episode(env)
        self._episodes[env] = _Episode(next(self._episode_ids), [{"obs": np.asarray(obs)}])

    def step(self, action, reward, terminal, next_obs, env: int = 0) -> None:
        episode = self._episodes.get(env)
        if episode is None:
            raise RuntimeError(f"step() before begin_episode() of env {env}: start one first")
        last = episode.steps[-1]
        last["action"], last["reward"], last["terminal"] = action, reward, terminal
        episode.terminated = episode.terminated or bool(terminal)
        episode.steps.append({"obs": np.asarray(next_obs)})
        if len(episode.steps) > self.chunk_length:
            self._send(episode, self.chunk_length, end=False)

    def end_episode(self, env: int = 0) -> None:
        """Send what is left of env's episode, its last observation included."""
        episode = self._episodes.get(env)
        if episode is None:
            return
        last = episode.steps[-1]
        last.setdefault("action", 0)
        last.setdefault("reward", 0.0)
        last.setdefault("terminal", False)
        self._send(episode, len(episode.steps), end=True)
        del self._episodes[env]

    def _send(self, episode: _Episode, count: int, end: bool) -> None:
        """Send the first ``count`` unsent steps of ``episode`` as one chunk."""
        self._wait_until(
            lambda: len(self._unconfirmed) < self._max_in_flight,
            lambda: (
                f"replay server {self.client.address} confirmed nothing for "
                f"{self.timeout:g} s: the table's rate limiter is holding inserts back"
            ),
        )
        if self._lost:
            self._begin_lost_episodes_anew()
        steps = episode.steps[:count]
        stored = episode.next_step + len(steps)  # steps sent once this one is
        # items whose window is sent: horizon steps on, or the episode's end if it terminated
        items_end = stored - (1 if end and episode.terminated else self.horizon)
        columns = []
        for name, dtype in (
            ("obs", np.float32),
            ("action", np.int64),
            ("reward", np.float32),
            ("terminal", bool),
        ):
            values = np.asarray([s[name] for s in steps], dtype=dtype)
            field = Field(name, dtype, values.shape[1:])
            columns.append(replay_pb2.Column(name=name, data=encode_column(field, values)))
        request = replay_pb2.InsertRequest(
            table=self.table,
            episode_id=episode.id,
            first_step=episode.next_step,
            steps=len(steps),
            columns=columns,
            items=list(range(episode.next_item, items_end)),
            end_of_episode=end,
            request_id=next(self._ids),
            timeout_s=self.timeout,
        )
        episode.next_step = stored
        episode.next_item = max(episode.next_item, items_end)
        episode.steps = episode.steps[count:]
        self._put(request)

    def _put(self, request) -> None:
        with self._lock:
            self._unconfirmed.append(request)
        self._requests.put(request)

    def _begin_lost_episodes_anew(self) -> None:
        """Send the chunks the server answered episode_lost again, each lost episode as a new
        one from its first chunk not stored, and go on with the new ids."""
        ids = {request.episode_id for request in self._lost}
        self._wait_until(  # every answer for those episodes in: they are in self._lost now
            lambda: not any(r.episode_id in ids for r in self._unconfirmed),
            lambda: f"replay server {self.client.address} did not answer for {self.timeout:g} s",
        )
        with self._lock:
            lost, self._lost = self._lost, []
        renamed: dict[int, tuple[int, int]] = {}  # old id -> (new id, its first step's old)
        for request in lost:
            if request.episode_id not in renamed:
                renamed[request.episode_id] = (next(self._episode_ids), request.first_step)
                self.episodes_lost += 1
            new_id, offset = renamed[request.episode_id]
            again = replay_pb2.InsertRequest()
            again.CopyFrom(request)
            again.episode_id, again.first_step = new_id, request.first_step - offset
            again.request_id = next(self._ids)
            del again.items[:]
            again.items.extend(t - offset for t in request.items if t >= offset)
            self._put(again)
        for episode in self._episodes.values():
            if episode.id in renamed:
                episode.id, offset = renamed[episode.id]
                episode.next_step -= offset
                episode.next_item = max(0, episode.next_item - offset)

    def _wait_until(self, done, timed_out, timeout: float | None = None) -> None:
        """Wait until ``done()`` (looked at under the lock), for up to ``timeout`` s (the
        writer's); reconnect while the stream is broken, raise on the server's other errors,
        ReplayError(``timed_out()``) at the end. ``waiting`` says meanwhile for what."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        try:
            while True:
                if self._error is not None:
                    if self._error.code not in self.RECONNECT:
                        raise self._error
                    self.waiting = ("the lost server", time.monotonic())
                    self._reconnect()
                    self.waiting = None
                with self._lock:
                    if done():
                        return
                    if self._error is not None:
                        continue
                    if self.waiting is None:
                        self.waiting = ("the table's rate limiter", time.monotonic())
                    if time.monotonic() >= deadline:
                        raise ReplayError(timed_out())
                    self._lock.wait(self._wait_slice(deadline))
        finally:
            self.waiting = None

    def _wait_slice(self, deadline: float) -> float:
        """How long to wait before looking again; WriterCancelled once cancelled."""
        if self._cancel is not None and self._cancel.is_set():
            raise WriterCancelled(
                "the writer was cancelled while the server held it back or was away"
            )
        return max(0.0, min(deadline - time.monotonic(), CANCEL_CHECK_S))

    def flush(self, timeout: float | None = None) -> None:
        """Wait until every chunk sent so far is confirmed (sent again after a reconnect)."""
        wait = self.timeout if timeout is None else timeout
        while True:
            self._wait_until(
                lambda: not self._unconfirmed,
                lambda: (
                    f"{len(self._unconfirmed)} chunks sent to {self.client.address} "
                    f"unconfirmed after {wait:g} s"
                ),
                wait,
            )
            if not self._lost:
                return
            self._begin_lost_episodes_anew()

    def close(self) -> None:
        """End every episode, wait for confirmations, close the stream. Cancelled
        (WriterCancelled), it drops what the server has not confirmed and closes at once."""
        try:
            for env in list(self._episodes):
                self.end_episode(env)
            self.flush()
        except WriterCancelled:
            self._call.cancel()
            raise
        finally:
            self._requests.put(None)
            self._thread.join(timeout=self.timeout)
