"""The control port: the control plane's handlers (the service's own coroutines) on a
synchronous gRPC server, with a health service of its own.

Not a second ``grpc.aio`` server: every event loop that serves gRPC in a process shares one
poller, and the loop that picks up its wake-up hands the other loop's events over one by one
(``call_soon_threadsafe``). An idle control loop picked up most of them: it cost the replay
loop ~5 µs of CPU per item inserted. A synchronous server has a completion queue of its own,
polled by a thread of its own, and touches the replay loop's events never.

Each call runs its coroutine on an event loop of its own in the server's worker thread, so the
handlers are the same code on both ports; a coroutine's ``await context.abort(...)`` works on a
synchronous context too (its ``abort`` raises before anything is awaited)."""

import asyncio
import functools
from concurrent import futures

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from flappy_dist.replay.protocol import SERVICE
from flappy_dist.replay.server.service import behavior_of, with_behavior

WORKERS = 8  # control calls at once (each holds a thread while it runs)


def synchronous(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    """A handler whose behaviour is a coroutine or an async generator (as grpc.aio takes it)
    as one a synchronous server runs: each call on an event loop of its own."""
    behavior = behavior_of(handler)

    def requests_of(request):
        if not handler.request_streaming:
            return request

        async def pieces():  # reading blocks this call's thread only
            for piece in request:
                yield piece

        return pieces()

    if handler.response_streaming:

        def call(request, context):
            loop = asyncio.new_event_loop()
            responses = behavior(requests_of(request), context)
            try:
                while True:
                    try:
                        yield loop.run_until_complete(responses.__anext__())
                    except StopAsyncIteration:
                        return
            finally:
                loop.run_until_complete(responses.aclose())
                loop.close()

    else:

        def call(request, context):
            return asyncio.run(behavior(requests_of(request), context))

    return with_behavior(handler, call)


def bind_port(grpc_server, address: str, credentials) -> int:
    """Bind ``address`` (host:port) on a gRPC server, sync or aio, with TLS ``credentials`` or
    none; returns the port bound (0: it could not listen there)."""
    try:
        if credentials is None:
            return grpc_server.add_insecure_port(address)
        return grpc_server.add_secure_port(address, credentials)
    except RuntimeError:
        return 0


class _Handlers(grpc.GenericRpcHandler):
    """The aio-style ``handlers`` behind ``interceptors`` (aio ServerInterceptors, the first
    outermost, as a server applies them), served synchronously."""

    def __init__(self, handlers: grpc.GenericRpcHandler, interceptors):
        self.handlers, self.interceptors = handlers, list(interceptors)

    def service(self, details):
        if not self.interceptors:
            handler = self.handlers.service(details)
        else:

            async def found(asked):
                return self.handlers.service(asked)

            continuation = found
            for interceptor in reversed(self.interceptors):
                continuation = functools.partial(interceptor.intercept_service, continuation)
            handler = asyncio.run(continuation(details))
        return None if handler is None else synchronous(handler)


class ControlEndpoint:
    """The control port's gRPC server (synchronous) and its health service."""

    def __init__(self):
        self.grpc_server = None
        self.health = health.HealthServicer()

    def listen(self, address: str, options, handlers, interceptors, credentials) -> int:
        """Make the gRPC server and bind ``address`` (host:port); returns the port bound (0:
        none). ``interceptors``: aio ServerInterceptors, applied to every call but health."""
        pool = futures.ThreadPoolExecutor(WORKERS, thread_name_prefix="replay-control")
        self.grpc_server = grpc.server(pool, options=options)
        self.grpc_server.add_generic_rpc_handlers((_Handlers(handlers, interceptors),))
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.grpc_server)
        return bind_port(self.grpc_server, address, credentials)

    def start(self) -> None:
        self.grpc_server.start()
        self.set_health(True)

    def set_health(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse
        for name in ("", SERVICE):
            self.health.set(name, status.SERVING if serving else status.NOT_SERVING)

    def stop(self, grace: float, timeout: float) -> bool:
        """Stop taking calls; let those running finish for ``grace`` s. False: they had not
        ended ``timeout`` s after that."""
        return self.grpc_server.stop(grace).wait(grace + timeout)
