"""The actor's side of the replay service: episodes of any number of envs written as chunks of
steps over one insert stream, with the server's confirmations as flow control.

The steps hold the fields of ``spec.TRANSITION``; the table that takes them (its signature, from
the config) holds the same, which config.py checks.
"""

import collections
import dataclasses
import itertools
import queue
import threading
import time

import grpc
import numpy as np

from flappy_dist.proto import replay_pb2
from flappy_dist.replay.chunk_codec import Field, encode_column
from flappy_dist.replay.client import connected
from flappy_dist.replay.protocol import ACTOR_METADATA, ReplayError, replay_error
from flappy_dist.replay.spec import STACKED, TRANSITION


class WriterCancelled(RuntimeError):
    """A writer's cancel event was set while it waited for the server to take a chunk."""


CANCEL_CHECK_S = 0.5  # how often a waiting writer looks at its cancel event


@dataclasses.dataclass
class _Episode:
    """One env's episode as the writer sends it."""

    id: int
    steps: list  # steps not sent yet; the last one may await its action
    next_step: int = 0  # first step not sent yet
    next_item: int = 0  # first transition not created yet
    terminated: bool = False  # a step ended it with terminal=True
    prioritized: bool | None = None  # its steps come with priorities (known from the first)
    priorities: list = dataclasses.field(default_factory=list)  # of transitions next_item..


class Writer:
    """Writes the episodes of any number of envs over one insert stream, a chunk of
    ``chunk_length`` steps of one env at a time.

    For each env: ``begin_episode(obs, env=i)``, then ``step(action, reward, terminal,
    next_obs, env=i)`` for each transition, then ``end_episode(env=i)``. Each step makes one
    item once the ``horizon`` steps after it are sent (the table's: n-step returns look that far
    ahead); at the end of an episode that terminated, its last items too (their windows repeat
    the last step and their terminal flag ends the return), while an episode cut short (a score
    limit, a stop) keeps its last horizon - 1 steps out, as they cannot be bootstrapped right.
    The steps not yet admitted to the table (kept here or sent and waiting for the rate
    limiter) are at most ``max_in_flight`` chunks' worth beyond a chunk per env: the server
    reports each admission while a chunk waits, so the limiter's backpressure reaches the
    caller as a wait in ``step`` of about one admitted item, never a chunk's burst (up to
    the writer's timeout without an admission). ``name`` (an actor's) travels with the
    stream, so the server's fleet counts it.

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
        client,
        table: str,
        chunk_length: int = 64,
        max_in_flight: int = 8,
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
        self._kept = 0  # steps held in self._episodes, not sent yet
        self._envs = 0  # the most envs whose episodes were open at once
        self._unadmitted = 0  # items of the unconfirmed requests the table has not admitted
        self._head_admitted = 0  # of them, those of the oldest request (progress reports)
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
                    if response.progress:  # of the oldest request: answers come in order
                        self._unadmitted -= response.items_inserted - self._head_admitted
                        self._head_admitted = response.items_inserted
                        self._lock.notify_all()
                        continue
                    request = self._unconfirmed.popleft()
                    self._unadmitted -= len(request.items) - self._head_admitted
                    self._head_admitted = 0
                    self.items_confirmed += response.items_inserted
                    if response.episode_lost:
                        self._lost.append(request)
                    self._lock.notify_all()
        except grpc.RpcError as error:
            with self._lock:
                if call is self._call:
                    self._error = replay_error(self.client.address, error)
                self._lock.notify_all()  # wake a waiting sender to see the error

    def _reconnect(self) -> None:
        """Open a new stream once the server answers again; send what was not confirmed."""
        self._requests.put(None)
        self._call.cancel()
        deadline = time.monotonic() + self.timeout
        delay = 0.05
        while not connected(self.client.channel, min(delay, self._wait_slice(deadline))):
            if time.monotonic() >= deadline:
                raise ReplayError(
                    f"lost replay server {self.client.address} and could not reconnect "
                    f"within {self.timeout:g} s"
                )
            delay = min(2 * delay, 2.0)
        self._open_stream()
        self.reconnects += 1
        with self._lock:  # the new stream starts every unconfirmed request afresh
            self._unadmitted = sum(len(request.items) for request in self._unconfirmed)
            self._head_admitted = 0
        for request in list(self._unconfirmed):  # the old stream's thread has ended
            self._requests.put(request)
            self.resent += 1

    def begin_episode(self, obs, env: int = 0) -> None:
        if env in self._episodes:
            self.end_episode(env)
        self._episodes[env] = _Episode(next(self._episode_ids), [{STACKED: np.asarray(obs)}])
        self._kept += 1
        self._envs = max(self._envs, len(self._episodes))

    def step(self, action, reward, terminal, next_obs, env: int = 0, priority=None) -> None:
        """One transition of env's episode; ``priority``: its item's (None: the table's
        largest so far), given for every step of an episode or for none."""
        episode = self._episodes.get(env)
        if episode is None:
            raise RuntimeError(f"step() before begin_episode() of env {env}: start one first")
        if self._kept + self._unadmitted >= self._room():
            self._wait_until(
                lambda: self._kept + self._unadmitted < self._room(),
                lambda: (
                    f"replay server {self.client.address} admitted no item for "
                    f"{self.timeout:g} s: the table's rate limiter is holding inserts back"
                ),
            )
        given = priority is not None
        if episode.prioritized is None:
            episode.prioritized = given
        elif episode.prioritized != given:
            raise ValueError(f"env {env}: give every step of an episode a priority, or none")
        if given:
            episode.priorities.append(float(priority))
        last = episode.steps[-1]
        last["action"], last["reward"], last["terminal"] = action, reward, terminal
        episode.terminated = episode.terminated or bool(terminal)
        episode.steps.append({STACKED: np.asarray(next_obs)})
        self._kept += 1
        if len(episode.steps) > self.chunk_length:
            self._send(episode, self.chunk_length, end=False)

    def end_episode(self, env: int = 0) -> None:
        """Send what is left of env's episode, its last observation included."""
        episode = self._episodes.get(env)
        if episode is None:
            return
        last = episode.steps[-1]
        for name, dtype in TRANSITION.items():  # the last step's action, reward, terminal: 0
            last.setdefault(name, dtype.type(0))
        self._send(episode, len(episode.steps), end=True)
        del self._episodes[env]

    def _send(self, episode: _Episode, count: int, end: bool) -> None:
        """Send the first ``count`` unsent steps of ``episode`` as one chunk."""
        self._wait_until(  # a bound for chunks without items; the room in step() comes first
            lambda: len(self._unconfirmed) < self._room(),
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
        for name, dtype in TRANSITION.items():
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
            priorities=episode.priorities[: max(0, items_end - episode.next_item)],
        )
        del episode.priorities[: len(request.priorities)]
        episode.next_step = stored
        episode.next_item = max(episode.next_item, items_end)
        episode.steps = episode.steps[count:]
        self._kept -= count
        self._put(request)

    def _room(self) -> int:
        """How many steps may wait for admission: max_in_flight chunks, and a chunk (and the
        step that awaits its action) per env, so that what the envs keep never fills it. The
        envs: the most that were open at once (an env between two episodes still counts)."""
        return (self._max_in_flight * self.chunk_length) + self._envs * (self.chunk_length + 1)

    def _put(self, request) -> None:
        with self._lock:
            self._unconfirmed.append(request)
            self._unadmitted += len(request.items)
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
            kept = [i for i, t in enumerate(request.items) if t >= offset]
            del again.items[:], again.priorities[:]
            again.items.extend(request.items[i] - offset for i in kept)
            again.priorities.extend(request.priorities[i] for i in kept if request.priorities)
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
