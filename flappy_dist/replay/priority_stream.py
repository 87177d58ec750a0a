"""MutatePrioritiesStream from the client's side: priority updates sent without waiting for each
answer, so that one request's round trip does not bound how many go per second, and sends that
queue while the stream is busy go out together in one request (gRPC's cost is per message)."""

import collections
import threading
import time

import grpc

from flappy_dist.proto import replay_pb2
from flappy_dist.replay.protocol import MAX_MUTATIONS, ReplayError, replay_error


class PriorityStream:
    """Priority updates and deletes of one table on one stream. ``send`` returns once the
    request is queued: at most ``window`` sends go unanswered, a send past them waits (for up
    to the client's timeout). Sends that queue while the stream is busy go out as one request
    (in their order: a key's later priority wins; none is appended to a request with deletes,
    so that each delete still follows the updates sent before it), up to MAX_MUTATIONS keys;
    ``requests`` counts the requests sent. The answers come in order; their counts add up in
    ``updated``, ``deleted`` and ``unknown`` (keys the table no longer held). A broken or
    refused stream is raised (ReplayError) by the next ``send`` or ``flush``;
    ``unanswered_keys`` then says how many keys may not have been applied."""

    def __init__(self, client, table: str, window: int = 32):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.client, self.table, self.window = client, table, window
        self.updated = self.deleted = self.unknown = self.requests = 0
        self._unanswered: collections.deque[int] = collections.deque()  # keys per send
        self._queued: collections.deque = collections.deque()  # sends not yet on the stream
        self._sends_in: collections.deque[int] = collections.deque()  # sends per request sent
        self._error: ReplayError | None = None
        self._closing = False
        self._lock = threading.Condition()
        self._call = client.stub.MutatePrioritiesStream(self._outgoing())
        self._thread = threading.Thread(target=self._answers, daemon=True, name="priorities")
        self._thread.start()

    @property
    def unanswered_keys(self) -> int:
        with self._lock:
            return sum(self._unanswered)

    def send(self, updates: dict[int, float], deletes=()) -> None:
        """Set the priorities of items by key and delete items (after the updates)."""
        request = replay_pb2.MutatePrioritiesRequest(
            table=self.table,
            keys=list(updates),
            priorities=list(updates.values()),
            delete_keys=list(deletes),
        )
        self._wait_until(lambda: len(self._unanswered) < self.window)
        with self._lock:
            self._unanswered.append(len(request.keys) + len(request.delete_keys))
            self._queued.append(request)
            self._lock.notify_all()

    def flush(self, timeout: float | None = None) -> None:
        """Wait until every request sent has been answered."""
        self._wait_until(lambda: not self._unanswered, timeout)

    def close(self, timeout: float | None = None) -> None:
        """Wait (up to ``timeout`` s, default the client's) for the answers, then end the
        stream; what is still unanswered then is cancelled."""
        with self._lock:
            self._closing = True
            self._lock.notify_all()
        self._thread.join(self.client.timeout if timeout is None else timeout)
        if self._thread.is_alive():
            self._call.cancel()
            self._thread.join(1.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _wait_until(self, ready, timeout: float | None = None) -> None:
        timeout = self.client.timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        with self._lock:
            while not ready() and self._error is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ReplayError(
                        f"replay server {self.client.address} answered no priority update "
                        f"for {timeout:g} s ({len(self._unanswered)} requests unanswered)"
                    )
                self._lock.wait(remaining)
            if self._error is not None:
                raise self._error

    def _outgoing(self):
        """The requests, as gRPC's sending thread asks for them: what queued meanwhile, as one
        request each time. Ends once closing with nothing queued."""
        while True:
            with self._lock:
                while not self._queued and not self._closing:
                    self._lock.wait()
                if not self._queued:
                    return
                request, sends = self._queued.popleft(), 1
                size = len(request.keys) + len(request.delete_keys)
                while self._queued and not request.delete_keys:
                    more = self._queued[0]
                    if size + len(more.keys) + len(more.delete_keys) > MAX_MUTATIONS:
                        break
                    request.MergeFrom(self._queued.popleft())
                    size, sends = size + len(more.keys) + len(more.delete_keys), sends + 1
                self._sends_in.append(sends)
                self.requests += 1
            yield request

    def _answers(self) -> None:
        try:
            for answer in self._call:
                with self._lock:
                    for _ in range(self._sends_in.popleft()):
                        self._unanswered.popleft()
                    self.updated += answer.updated
                    self.deleted += answer.deleted
                    self.unknown += answer.unknown
                    self._lock.notify_all()
        except grpc.RpcError as error:
            with self._lock:
                if not (self._closing and error.code() == grpc.StatusCode.CANCELLED):
                    self._error = replay_error(self.client.address, error)
                self._lock.notify_all()
