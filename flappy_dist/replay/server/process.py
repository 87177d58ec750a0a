"""The replay server: tables and the parameter store behind the gRPC service of replay.proto
(its handlers: service.py), with its ports, TLS, health service, checkpoints, timers and
graceful stop.

The service runs on one asyncio event loop (``grpc.aio``): an open stream costs a coroutine and
a few KB, never a thread, so one server holds thousands of actors. Calls that the rate limiter
holds back await a wake-up from their table; building sampled batches (decompressing their
rows) runs in a thread of its own, one batch ahead of each sample stream. Requests are checked
against what they may cost before any work, and with ``--auth-file`` every call but health needs
a token whose role allows it (``AuthInfo`` counts the refusals); the server reads the file again
when it changes and on SIGHUP.

The control plane (ServerInfo, Checkpoint, GetParams, SetParams and health: CONTROL_METHODS)
is also served on a port of its own (``control_port``, announced in ServerInfo), by a second,
synchronous gRPC server (control.py) with threads of its own: a loop serves its calls in
the order their events came, so on the replay port a ServerInfo waits behind a chunk of every
busy insert stream (a second at 1,024 of them), while the control port's threads have nothing
else to do. Clients move their control calls there by themselves (``ReplayClient``). Tables,
parameters and the fleet's records take locks of their own, so any thread may read them. The
control port's health answers for the replay loop too: NOT_SERVING once that loop has not run
for REPLAY_STALL_S (a hung server), whereas a flood of inserts delays only the replay port's
own health answers; so probes ask the control port.
"""

import asyncio
import contextlib
import dataclasses
import os
import pathlib
import threading
import time

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio

from flappy_dist.proto import replay_pb2
from flappy_dist.replay.protocol import CONTROL_METHODS, MAX_MESSAGE_BYTES, SERVICE
from flappy_dist.replay.server.auth import AuthError, Roles
from flappy_dist.replay.server.checkpointer import Checkpointer
from flappy_dist.replay.server.control import ControlEndpoint, bind_port
from flappy_dist.replay.server.params import ParamStore
from flappy_dist.replay.server.service import AuthInterceptor, ReplayService, method_handlers
from flappy_dist.replay.server.table import Table
from flappy_dist.replay.spec import ServerLimits, TableConfig

AUTH_POLL_S = 1.0  # how often the server looks whether --auth-file changed
LOOP_CALL_TIMEOUT_S = 10.0  # the most a start or stop step may take on the event loop
BEAT_S = 1.0  # how often the replay loop marks that it runs, and the control port looks
REPLAY_STALL_S = 10.0  # the replay loop silent this long: the control port's health says so
# Keepalive: the server pings quiet connections and drops a peer that stopped answering (a
# cut link frees its streams); clients may ping every 5 s.
KEEPALIVE_OPTIONS = [
    ("grpc.keepalive_time_ms", 20_000),
    ("grpc.keepalive_timeout_ms", 10_000),
    ("grpc.keepalive_permit_without_calls", 1),
    ("grpc.http2.min_recv_ping_interval_without_data_ms", 5_000),
    ("grpc.http2.max_ping_strikes", 0),
]


@dataclasses.dataclass(frozen=True)
class TlsFiles:
    """The server's certificate and key (PEM), and the CA its clients' certificates must be
    signed by (mutual TLS) or None."""

    cert: str
    key: str
    client_ca: str | None = None

    def credentials(self) -> grpc.ServerCredentials:
        def read(path: str, flag: str) -> bytes:
            try:
                return pathlib.Path(path).read_bytes()
            except OSError as error:
                raise OSError(f"cannot read {flag} {path}: {error.strerror}") from None

        return grpc.ssl_server_credentials(
            [(read(self.key, "--tls-key"), read(self.cert, "--tls-cert"))],
            root_certificates=read(self.client_ca, "--tls-client-ca") if self.client_ca else None,
            require_client_auth=self.client_ca is not None,
        )


def _file_state(path) -> tuple | None:
    """What tells a changed file: its inode, size and modification time (None: no file)."""
    if path is None:
        return None
    try:
        status = os.stat(path)
    except OSError:
        return None
    return (status.st_ino, status.st_size, status.st_mtime_ns)


class PortTaken(OSError):
    """A port the server could not listen on (``port``)."""

    def __init__(self, message: str, port: int):
        super().__init__(message)
        self.port = port


class _Endpoint:
    """The replay port's gRPC server with a health service, on an event loop of its own in a
    thread of its own."""

    def __init__(self, name: str):
        self.name = name
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name=name, daemon=True)
        self.thread.start()
        self.grpc_server = self.health = None

    def run(self, coroutine, timeout: float = LOOP_CALL_TIMEOUT_S):
        """Run ``coroutine`` on this loop and wait for it at most ``timeout`` s."""
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout)

    def listen(self, address: str, options, handlers, interceptors, credentials) -> int:
        """Make the gRPC server and bind ``address`` (host:port); returns the port bound."""
        return self.run(self._listen(address, options, handlers, interceptors, credentials))

    async def _listen(self, address, options, handlers, interceptors, credentials) -> int:
        self.grpc_server = grpc.aio.server(options=options, interceptors=interceptors)
        self.grpc_server.add_generic_rpc_handlers((handlers,))
        self.health = health_aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.grpc_server)
        return bind_port(self.grpc_server, address, credentials)

    async def start(self) -> None:
        await self.grpc_server.start()
        await self.set_health(True)

    async def set_health(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse
        for name in ("", SERVICE):
            await self.health.set(name, status.SERVING if serving else status.NOT_SERVING)

    def close(self, log) -> None:
        """Stop the loop and its thread (the gRPC server stopped first)."""
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(LOOP_CALL_TIMEOUT_S)
        if self.thread.is_alive():
            log(
                f"the {self.name} event loop did not stop in {LOOP_CALL_TIMEOUT_S:g} s: left behind"
            )
            return
        self.loop.close()


class ReplayServer:
    """The gRPC server with its tables, health service and graceful stop (on an event loop of
    its own in a thread of its own), and its control port; the methods here are called from
    any other thread."""

    def __init__(
        self,
        tables: list[TableConfig],
        host: str = "127.0.0.1",
        port: int = 8000,
        limits: ServerLimits | None = None,
        max_message_bytes: int = MAX_MESSAGE_BYTES,
        max_params_bytes: int = 1 << 30,
        checkpoint_dir=None,
        checkpoint_every_s: float | None = None,
        auth_file=None,
        tls: TlsFiles | None = None,
        control_port: int | None = 0,
        log=print,
    ):
        """``control_port``: the control plane's port (0: any free one; None: none, the
        control calls are then served on ``port`` only)."""
        self.tables = {config.name: Table(config) for config in tables}
        self.params = ParamStore(max_params_bytes)
        self.checkpoint_dir = checkpoint_dir
        self.checkpoint_every_s = checkpoint_every_s
        self.log = log
        self.auth_file = auth_file
        roles = Roles.load(auth_file) if auth_file is not None else None  # AuthError: refused
        self._auth_seen = _file_state(auth_file)
        self._auth_watch: asyncio.Future | None = None
        self._expiry: asyncio.Future | None = None  # both set by start()
        self._beating: asyncio.Future | None = None  # on the replay loop, with a control port
        self._replay_beat = time.monotonic()  # when the replay loop last ran its beat
        self._stopping = threading.Event()
        self.checkpoints = None
        if checkpoint_dir is not None:
            self.checkpoints = Checkpointer(checkpoint_dir, self._snapshot, log)
            self._restore(self.checkpoints.load())
        options = [
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.so_reuseport", 0),
            ("grpc.http2.max_frame_size", 1 << 22),
            *KEEPALIVE_OPTIONS,
        ]
        auth = replay_pb2.AuthInfo(
            tokens=roles is not None, tls=tls is not None, mutual_tls=bool(tls and tls.client_ca)
        )
        self.interceptor = AuthInterceptor(roles, auth, self.log) if roles is not None else None
        interceptors = [self.interceptor] if roles is not None else []
        self._replay = _Endpoint("replay")
        self._control: ControlEndpoint | None = None
        try:
            credentials = tls.credentials() if tls is not None else None
            self.service = ReplayService(
                self.tables,
                self.params,
                limits or ServerLimits(),
                self._replay.loop,
                self.checkpoints,
                max_message_bytes,
                auth,
            )
            handlers = method_handlers(self.service)
            self.port = self._bind(
                self._replay, host, port, options, handlers, interceptors, credentials, ""
            )
            if control_port is not None:
                self._control = ControlEndpoint()
                control = method_handlers(self.service, CONTROL_METHODS)
                self.service.control_port = self._bind(
                    self._control,
                    host,
                    control_port,
                    options,
                    control,
                    interceptors,
                    credentials,
                    " (the control port)",
                )
        except Exception:
            self._replay.close(self.log)
            raise
        self.address = f"{host}:{self.port}"

    @property
    def control_port(self) -> int:
        """The control port bound (0: none); ServerInfo announces it."""
        return self.service.control_port

    @staticmethod
    def _bind(endpoint, host, port, options, handlers, interceptors, credentials, which) -> int:
        bound = endpoint.listen(f"{host}:{port}", options, handlers, interceptors, credentials)
        if bound == 0:
            raise PortTaken(
                f"cannot listen on {host}:{port}{which}: the port is taken, "
                "or the address is not one of this machine's",
                port,
            )
        return bound

    async def _start_timers(self) -> None:
        self._expiry = asyncio.ensure_future(self.service.expire_awaiting_writers())
        if self.auth_file is not None:
            self._auth_watch = asyncio.ensure_future(self._watch_auth_file())
        if self._control is not None:
            self._beating = asyncio.ensure_future(self._beat())

    def start(self) -> None:
        self._replay.run(self._replay.start())
        self._replay.run(self._start_timers())
        if self._control is not None:
            self._control.start()
            watch = threading.Thread(target=self._watch_replay_loop, daemon=True, name="watch")
            watch.start()
        if self.checkpoints is not None and self.checkpoint_every_s:
            every = (self.checkpoint_every_s, self._stopping)
            threading.Thread(target=self.checkpoints.every, args=every, daemon=True).start()

    def stop(self, grace: float = 5.0) -> None:
        """Stop taking calls, cancel the waiting ones, checkpoint (with --checkpoint-dir), and
        let the calls still running finish for ``grace`` s."""
        self._stopping.set()
        self._stop_step(
            self._replay, "health service", self._replay.health.enter_graceful_shutdown()
        )
        if self._control is not None:
            self._control.health.enter_graceful_shutdown()
        for table in self.tables.values():
            table.close()
        if self.checkpoints is not None:
            try:
                self.log(f"checkpoint written to {self.checkpoints.write()}")
            except OSError:
                pass  # logged: the newest whole one is what a restart loads
        stopped = self._replay.grpc_server.stop(grace)
        self._stop_step(self._replay, "gRPC server", stopped, grace + LOOP_CALL_TIMEOUT_S)
        if self._control is not None and not self._control.stop(grace, LOOP_CALL_TIMEOUT_S):
            self.log(f"stopping the control port's calls took over {grace:g} s: left behind")
        timers = (self._expiry, self._auth_watch, self._beating)
        self._stop_step(self._replay, "server's timers", self._cancel(*timers))
        self._replay.close(self.log)

    def _stop_step(self, endpoint, what: str, coroutine, timeout: float = LOOP_CALL_TIMEOUT_S):
        """One step of stop(): one that hangs is logged and left behind, so that the process
        still ends (its checkpoint is written by then)."""
        try:
            endpoint.run(coroutine, timeout)
        except TimeoutError:
            self.log(f"stopping the {endpoint.name} {what} took over {timeout:g} s: left behind")

    async def _beat(self) -> None:
        while True:
            self._replay_beat = time.monotonic()
            await asyncio.sleep(BEAT_S)

    def _watch_replay_loop(self) -> None:
        """In a thread of its own: the control port's health follows whether the replay loop
        still runs."""
        serving = True
        while not self._stopping.wait(BEAT_S):
            silent = time.monotonic() - self._replay_beat
            if (silent < REPLAY_STALL_S) != serving:
                serving = not serving
                self._control.set_health(serving)
                self.log(
                    "the replay port's event loop runs again: health SERVING"
                    if serving
                    else f"the replay port's event loop has not run for {silent:.0f} s: "
                    "health NOT_SERVING on the control port"
                )

    @staticmethod
    async def _cancel(*tasks) -> None:
        """Cancel the tasks of this loop (None: none) and wait for them to end."""
        for task in tasks:
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task

    def reload_auth(self) -> None:
        """Read --auth-file again now (SIGHUP); from any thread."""
        if self.auth_file is not None and not self._stopping.is_set():
            self._replay.loop.call_soon_threadsafe(self._reload_auth)

    async def _watch_auth_file(self) -> None:
        """Read the auth file again whenever it changes, and end the open calls of tokens
        that expired (looked at every AUTH_POLL_S)."""
        while True:
            await asyncio.sleep(AUTH_POLL_S)
            if _file_state(self.auth_file) != self._auth_seen:
                self._reload_auth()
            elif ended := self.interceptor.replace(self.interceptor.roles):
                self.log(f"tokens expired: {ended} of their open calls ended")

    def _reload_auth(self) -> None:
        """Put the auth file's tokens in force, ending removed tokens' open calls; a file that
        cannot be read keeps the tokens in force. Logs counts, never a token."""
        self._auth_seen = _file_state(self.auth_file)
        try:
            roles = Roles.load(self.auth_file)
        except AuthError as error:
            self.log(f"{error}; the tokens read before stay in force")
            return
        before = self.interceptor.roles
        removed = len(set(before.role_of_digest.items()) - set(roles.role_of_digest.items()))
        ended = self.interceptor.replace(roles)
        self.log(
            f"auth file {self.auth_file} read again: tokens {roles.counts()} (before: "
            f"{before.counts()}); {removed} removed or moved, {ended} of their open calls ended"
        )

    def _snapshot(self):
        snapshots = [table.snapshot() for table in self.tables.values()]
        newer = self.params.newer_than(-1)
        return snapshots, (newer[0], newer[1], newer[2]) if newer else (0, b"", {})

    def _restore(self, found) -> None:
        """Tables and params from a checkpoint's (snapshots, params); None: nothing."""
        if found is None:
            return
        snapshots, params = found
        path = self.checkpoints.restored
        for snap in snapshots:
            table = self.tables.get(snap["name"])
            if table is None:
                self.log(f"checkpoint {path}: table {snap['name']!r} is not in the config, dropped")
                continue
            layout = table.signature.layout()
            if snap.get("layout", layout) != layout:  # older checkpoints have none: as before
                self.log(
                    f"checkpoint {path}: table {snap['name']!r} was stored with the signature "
                    f"{snap['layout']}, the config gives {layout}: its items are dropped (put "
                    "the old signature back and restart to keep them)"
                )
                continue
            table.restore(snap)
        if params is not None and params[0] > 0:
            self.params.set(*params)
        sizes = ", ".join(f"{t.config.name} {t.size:,} items" for t in self.tables.values())
        self.log(
            f"restored checkpoint {path}: {sizes}; params version {params[0] if params else 0}"
        )
