"""Client side of the replay service: connect, write episodes, sample batches, get/set params.

Every call has a timeout. A server that is not there is reported with the address tried; the
server's own status codes come back as ``ReplayError`` with its message.
"""

import dataclasses
import pathlib
import threading
import time

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from flappy_dist.proto import replay_pb2, replay_pb2_grpc
from flappy_dist.replay.protocol import (
    MAX_MESSAGE_BYTES,
    PARAMS_PIECE_BYTES,
    SERVICE,
    TOKEN_METADATA,
    ReplayError,
    replay_error,
)
from flappy_dist.replay.spec import Signature
from flappy_dist.replay.tls import diagnose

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
CONTROL_CONNECT_S = 2.0  # the most a client waits for a server's control port to answer


def connected(channel: grpc.Channel, timeout: float) -> bool:
    """Whether ``channel`` reaches a server within ``timeout`` s: a health check that waits for
    the connection. (grpc.channel_ready_future would leave a polling thread behind that raises
    'Channel closed!' as a traceback once the channel closes.) Any answer, even an error from
    the server, means it is there."""
    request = health_pb2.HealthCheckRequest(service=SERVICE)
    try:
        health_pb2_grpc.HealthStub(channel).Check(request, timeout=timeout, wait_for_ready=True)
    except grpc.RpcError as error:
        return error.code() != grpc.StatusCode.DEADLINE_EXCEEDED
    return True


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
    """A channel to one replay server. Its control calls (ServerInfo, Checkpoint, params) go
    to the server's control port once the first of them has learnt it from ServerInfo, so
    that they never wait behind insert traffic; where that port does not answer within
    CONTROL_CONNECT_S (not published by a container, a firewall) or is another server's (a
    tunnel or proxy to the replay port: ServerInfo's ``server_id`` tells), they stay on the
    replay port (``control_address`` says which)."""

    def __init__(self, address: str, timeout: float = 10.0, security: Security | None = None):
        self.address = address
        self.timeout = timeout
        self.security = security = security or Security()
        self.channel = self._channel(address)
        if not connected(self.channel, timeout):
            self.channel.close()
            raise ReplayError(
                f"no replay server answered at {address} within {timeout:g} s: "
                + diagnose(address, security, timeout)
            ) from None
        self.stub = self._stub(self.channel)
        self.control_address: str | None = None  # the control port's host:port, once in use
        self._control_channel = None
        self._control_stub = None  # None: not looked for yet
        self._control_lock = threading.Lock()

    def _channel(self, address: str) -> grpc.Channel:
        options = [
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            *CHANNEL_OPTIONS,
        ]
        credentials = self.security.credentials()
        if credentials is None:
            return grpc.insecure_channel(address, options=options)
        return grpc.secure_channel(address, credentials, options=options)

    def _stub(self, channel: grpc.Channel) -> replay_pb2_grpc.ReplayStub:
        if self.security.token:
            channel = grpc.intercept_channel(channel, _Token(self.security.token))
        return replay_pb2_grpc.ReplayStub(channel)

    def _control(self) -> replay_pb2_grpc.ReplayStub:
        """The stub for control calls: the control port's, once found, else the replay port's."""
        with self._control_lock:
            if self._control_stub is None:
                info = self._call(self.stub.ServerInfo, replay_pb2.ServerInfoRequest())
                self._control_stub = self.stub
                host = self.address.rpartition(":")[0]
                if info.control_port and host:
                    address = f"{host}:{info.control_port}"
                    channel, stub = self._channel(address), None
                    if connected(channel, min(self.timeout, CONTROL_CONNECT_S)):
                        stub = self._stub(channel)
                        try:  # the same server's, not another's behind a tunnel or proxy
                            same = (
                                stub.ServerInfo(
                                    replay_pb2.ServerInfoRequest(), timeout=self.timeout
                                ).server_id
                                == info.server_id
                            )
                        except grpc.RpcError:
                            same = False
                        stub = stub if same else None
                    if stub is not None:
                        self._control_channel, self.control_address = channel, address
                        self._control_stub = stub
                    else:
                        channel.close()
            return self._control_stub

    def _control_call(self, name: str, request, stream: bool = False):
        """Make control call ``name`` with ``request`` (or the pieces ``request()`` yields, for
        a client stream). A control port that stopped answering (a restarted server may have
        another) is looked for again at once, and the call made once more."""
        for last in (False, True):
            stub = self._control()
            try:
                sent = request() if callable(request) else request
                answer = getattr(stub, name)(sent, timeout=self.timeout)
                return list(answer) if stream else answer
            except grpc.RpcError as error:
                lost = error.code() == grpc.StatusCode.UNAVAILABLE
                if lost:
                    self._forget_control()
                if last or not lost or stub is self.stub:
                    raise replay_error(self.address, error) from None

    def _forget_control(self) -> None:
        with self._control_lock:
            if self._control_channel is not None:
                self._control_channel.close()
            self._control_channel = self._control_stub = self.control_address = None

    def close(self) -> None:
        self.channel.close()
        self._forget_control()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _call(self, method, request):
        try:
            return method(request, timeout=self.timeout)
        except grpc.RpcError as error:
            raise replay_error(self.address, error) from None

    def health(self) -> str:
        """The grpc.health.v1 status of the replay service (SERVING, NOT_SERVING, ...)."""
        request = health_pb2.HealthCheckRequest(service=SERVICE)
        answer = self._call(health_pb2_grpc.HealthStub(self.channel).Check, request)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(answer.status)

    def server_info(self) -> replay_pb2.ServerInfoResponse:
        return self._control_call("ServerInfo", replay_pb2.ServerInfoRequest())

    def signature(self, table: str) -> Signature:
        """``table``'s signature as this server reports it; ReplayError (NOT_FOUND) naming the
        tables it has if it has no such table."""
        request = replay_pb2.TableSignatureRequest(table=table)
        got = self._call(self.stub.TableSignature, request)
        return Signature.from_described(
            dict(got.fields),
            got.stacked,
            got.stack,
            got.horizon,
            got.sequence_length,
            got.sequence_period,
        )

    def checkpoint(self) -> str:
        """Have the server write a checkpoint; returns its path on the server's machine."""
        return self._control_call("Checkpoint", replay_pb2.CheckpointRequest()).path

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

        self._control_call("SetParams", pieces)

    def get_params(self, newer_than: int = 0) -> tuple[int, bytes, dict[str, str]] | None:
        """The blob if the server holds one newer than ``newer_than``, else None (cheap)."""
        request = replay_pb2.GetParamsRequest(newer_than=newer_than)
        pieces = self._control_call("GetParams", request, stream=True)
        if not pieces:
            return None
        return (
            pieces[0].version,
            b"".join(p.data for p in pieces),
            dict(pieces[0].metadata),
        )

    def mutate_priorities(
        self, table: str, updates: dict[int, float], deletes=()
    ) -> tuple[int, int, int]:
        """Set the priorities of items by key (a sampled batch's "key") and delete items;
        returns (updated, deleted, unknown): keys the table no longer holds are skipped."""
        request = replay_pb2.MutatePrioritiesRequest(
            table=table,
            keys=list(updates),
            priorities=list(updates.values()),
            delete_keys=list(deletes),
        )
        answer = self._call(self.stub.MutatePriorities, request)
        return answer.updated, answer.deleted, answer.unknown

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
