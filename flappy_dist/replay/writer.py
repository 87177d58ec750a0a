"""The writing side of the replay service: episodes of any number of envs written as chunks of
steps over one insert stream, with the server's confirmations as flow control.

A step holds the fields of the table's signature, as the server reports it; each is checked
(name, dtype, shape) before anything is sent. The actor writes the Flappy Bird transition
(``spec.TRANSITION``) with ``begin_episode``/``step``; any other signature goes with ``append``.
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
from flappy_dist.replay.chunk_codec import encode_column
from flappy_dist.replay.client import Retry, connected
from flappy_dist.replay.protocol import ACTOR_METADATA, ReplayError, replay_error
from flappy_dist.replay.spec import Signature


class WriterCancelled(RuntimeError):
    """A writer's cancel event was set while it waited for the server to take a chunk."""


CANCEL_CHECK_S = 0.5  # how often a waiting writer looks at its cancel event


@dataclasses.dataclass
class _Episode:
    """One env's episode as the writer sends it."""

    id: int
    steps: list  # whole steps not sent yet, as dicts of checked arrays
    awaiting: np.ndarray | None = None  # a stacked value that awaits its step (``step``)
    next_step: int = 0  # first step not sent yet
    next_item: int = 0  # first transition not created yet
    terminated: bool = False  # a step's ``terminal`` field was true
    prioritized: bool | None = None  # its steps come with priorities (known from the first)
    priorities: list = dataclasses.field(default_factory=list)  # of transitions next_item..


class Writer:
    """Writes the episodes of any number of envs over one insert stream, a chunk of
    ``chunk_length`` steps of one env at a time, into table ``table`` (its signature as the
    server reports it: ``signature``).

    For each env: ``append(step, env=i)`` for each step, a value for every field (a dict, or
    keyword arguments), then ``end_episode(env=i)``. With a stacked field (say ``obs``), a step
    is the observation and what followed it, and ``end_episode(env=i, obs=last)`` gives the
    last observation (the window of the last step's item ends there; without it, the last
    step appended is the end, its own item not made). The Flappy Bird transition goes as
    ``begin_episode(obs, env=i)``, then ``step(action, reward, terminal, next_obs, env=i)``,
    then ``end_episode(env=i)``.

    Each step makes one item once its window is sent (``Signature.ahead``: n-step returns look
    ``horizon`` steps ahead); at the end of an episode that terminated (a step's ``terminal``
    field was true, or ``end_episode(terminated=True)``), its last items too (their windows
    repeat the last step and their fields past it are zeros), while an episode cut short (a
    score limit, a stop) keeps out the items whose windows it did not fill. A step that does
    not fit the signature raises ValueError naming the field, and nothing of it is kept. In a
    sequence table (``Signature.sequence``) every period-th step begins an item, made once its
    length of steps is sent, and at any end of the episode its last ones (padded by the table);
    an item's priority is the one its first step was given.

    The steps not yet admitted to the table (kept here or sent and waiting for the rate
    limiter) are at most ``max_in_flight`` chunks' worth beyond a chunk per env: the server
    reports each admission while a chunk waits, so the limiter's backpressure reaches the
    caller as a wait in ``append`` or ``step`` of about one admitted item, never a chunk's
    burst (up to the writer's timeout without an admission). ``name`` (an actor's) travels
    with the stream, so the server's fleet counts it.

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
    ):
        if chunk_length < 1:
            raise ValueError(f"chunk_length must be >= 1, got {chunk_length}")
        self.client, self.table, self.chunk_length = client, table, chunk_length
        self._max_in_flight = max_in_flight
        self._cancel = cancel  # once set, a send waiting for room raises WriterCancelled
        self._metadata = ((ACTOR_METADATA, name),) if name else None
        # How long a chunk may wait for room (the rate limiter) or a reconnect; the client's.
        self.timeout = client.timeout if timeout is None else timeout
        retry = Retry(client.address, self.timeout, log=lambda _: None, stop=cancel)
        self.signature: Signature = retry.call(client.signature, table, what="TableSignature")
        self._fields = {f.name: f for f in self.signature.fields}
        self._dtypes = {name: set() for name in self._fields}  # those each field accepts
        # Python and numpy scalar types a field of shape () accepted: such a value is kept as
        # it is (its column is made in one go at sending), which halves what a step costs.
        self._scalar_types = {name: set() for name in self._fields}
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
        self._kept = 0  # steps held in self._episodes, not sent yet (awaiting ones too)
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

    def begin_episode(self, obs=None, env: int = 0, first_item: int = 0) -> None:
        """Begin env's episode (ending the one still open); ``obs``: its first observation,
        the stacked field's value that ``step`` completes. ``first_item``: the steps before it
        make no item, they are stored for the windows of later ones (a slice of an episode,
        such as the steps before a crash, written with the frames that precede it); their
        priorities, if given, are dropped."""
        if env in self._episodes:
            self.end_episode(env)
        episode = _Episode(next(self._episode_ids), [], next_item=first_item)
        if obs is not None:
            episode.awaiting = self._stacked_value(obs)
            self._kept += 1
        self._episodes[env] = episode
        self._envs = max(self._envs, len(self._episodes))

    def append(self, step: dict | None = None, /, *, env: int = 0, priority=None, **fields):
        """One step of env's episode (begun if none is open): a value for every field of the
        signature, as a dict or keyword arguments. ``priority``: its item's (None: the table's
        largest so far), given for every step of an episode or for none."""
        episode = self._episodes.get(env)
        if episode is None:
            self.begin_episode(env=env)
            episode = self._episodes[env]
        if episode.awaiting is not None:
            raise RuntimeError(
                f"env {env}: begin_episode(obs) began it for step(); go on with step(), or "
                "begin it with begin_episode() for append()"
            )
        self._add(episode, self._checked({**(step or {}), **fields}), priority, env)

    def step(self, action, reward, terminal, next_obs, env: int = 0, priority=None) -> None:
        """One transition of env's episode: the observation that ``begin_episode`` or the last
        ``step`` gave, the action taken, the reward it brought, whether it ended the episode,
        and the observation after it. ``priority`` as in ``append``."""
        episode = self._episodes.get(env)
        if episode is None or episode.awaiting is None:
            raise RuntimeError(
                f"step() before begin_episode(obs) of env {env}: start one first with its "
                "first observation"
            )
        values = {self.signature.stacked: episode.awaiting}
        values.update(action=action, reward=reward, terminal=terminal)
        checked = self._checked(values)
        next_value = self._stacked_value(next_obs)
        self._add(episode, checked, priority, env)
        episode.awaiting = next_value  # kept in place of the one that is a step now

    def end_episode(self, env: int = 0, *, terminated: bool | None = None, **last) -> None:
        """Send what is left of env's episode, ending it. ``last``: the stacked field's last
        value (``obs=...``), if ``append`` wrote the episode; ``terminated``: whether it ended
        the task (None: whether a step's ``terminal`` field was true)."""
        episode = self._episodes.get(env)
        if episode is None:
            return
        stacked = self.signature.stacked
        if last and stacked is None:
            raise ValueError(
                f"table {self.table!r} has no stacked field: end_episode() takes no last value"
            )
        if last and (set(last) != {stacked} or episode.awaiting is not None):
            raise ValueError(
                f"end_episode() of env {env}: pass only the last value of the stacked field "
                f"({stacked!r}), and only where append() wrote the episode; got {sorted(last)}"
            )
        final = episode.awaiting if not last else self._stacked_value(last[stacked])
        if final is not None:  # the last observation: a step with zeros for the rest
            step = {f.name: np.zeros(f.shape, f.dtype) for f in self.signature.fields}
            step[stacked] = final
            episode.steps.append(step)
            self._kept += episode.awaiting is None
            episode.awaiting = None
        if terminated is not None:
            episode.terminated = terminated
        if episode.steps or episode.next_step:  # an episode with no step is no news
            self._send(episode, len(episode.steps), end=True)
        del self._episodes[env]

    def _add(self, episode: _Episode, step: dict, priority, env: int) -> None:
        """Keep one checked step of ``episode``, once there is room; send a whole chunk."""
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
        if given and episode.next_step + len(episode.steps) >= episode.next_item:
            episode.priorities.append(float(priority))
        terminal = step.get("terminal")
        if not episode.terminated and terminal is not None:
            episode.terminated = bool(
                terminal.any() if isinstance(terminal, np.ndarray) else terminal
            )
        episode.steps.append(step)
        self._kept += 1
        if len(episode.steps) >= self.chunk_length:
            self._send(episode, self.chunk_length, end=False)

    def _checked(self, step: dict) -> dict:
        """``step``'s values as arrays of the signature's fields; ValueError naming the field
        that is missing, unknown, or of the wrong dtype or shape."""
        if step.keys() != self._fields.keys():
            missing = sorted(self._fields.keys() - step.keys())
            unknown = sorted(step.keys() - self._fields.keys())
            raise ValueError(
                f"table {self.table!r}: a step has {self._described()}"
                + (f"; missing {missing}" if missing else "")
                + (f"; not in the signature: {unknown}" if unknown else "")
            )
        return {name: self._array(name, value) for name, value in step.items()}

    def _stacked_value(self, value) -> np.ndarray:
        if self.signature.stacked is None:
            raise ValueError(
                f"table {self.table!r} has no stacked field: write its steps with append()"
            )
        return self._array(self.signature.stacked, value)

    def _array(self, name: str, value):
        """``value`` checked against field ``name``: as an array, or as the scalar it is."""
        if type(value) in self._scalar_types[name]:
            return value
        field, array = self._fields[name], np.asarray(value)
        if array.dtype not in self._dtypes[name]:
            if not np.can_cast(array.dtype, field.dtype, "same_kind"):
                raise ValueError(
                    f"table {self.table!r}: field {name!r} is {self._described(name)}; got a "
                    f"{array.dtype} value, which does not convert to {field.dtype} safely"
                )
            self._dtypes[name].add(array.dtype)
        if array.shape != field.shape:
            raise ValueError(
                f"table {self.table!r}: field {name!r} is {self._described(name)}; got a value "
                f"of shape {list(array.shape)}"
            )
        if not isinstance(value, np.ndarray) and array.shape == ():
            self._scalar_types[name].add(type(value))
        return array

    def _described(self, name: str | None = None) -> str:
        described = self.signature.described()
        if name is not None:
            return described[name]
        return "fields " + ", ".join(f"{n}: {d}" for n, d in described.items())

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
        # items whose window is sent, up to the episode's end if it terminated (a sequence
        # table's whenever it ends: its last sequences are padded)
        final = end and (episode.terminated or self.signature.sequence is not None)
        items_end = max(0, stored - self.signature.ahead(final))
        items = self.signature.items_in(episode.next_item, items_end)
        columns = []
        for field in self.signature.fields:
            values = np.asarray([s[field.name] for s in steps], dtype=field.dtype)
            values = values.reshape(len(steps), *field.shape)  # 0 steps: an empty column
            columns.append(replay_pb2.Column(name=field.name, data=encode_column(field, values)))
        request = replay_pb2.InsertRequest(
            table=self.table,
            episode_id=episode.id,
            first_step=episode.next_step,
            steps=len(steps),
            columns=columns,
            items=items,
            end_of_episode=end,
            request_id=next(self._ids),
            timeout_s=self.timeout,
            # each item's is the one given with its first step
            priorities=[episode.priorities[t - episode.next_item] for t in items]
            if episode.priorities
            else [],
        )
        del episode.priorities[: max(0, items_end - episode.next_item)]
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
        begun: dict[int, int] = {}  # a sequence table's new episodes: items considered so far
        for request in lost:
            if request.episode_id not in renamed:
                renamed[request.episode_id] = (next(self._episode_ids), request.first_step)
                self.episodes_lost += 1
            new_id, offset = renamed[request.episode_id]
            again = replay_pb2.InsertRequest()
            again.CopyFrom(request)
            again.episode_id, again.first_step = new_id, request.first_step - offset
            again.request_id = next(self._ids)
            del again.items[:], again.priorities[:]
            if self.signature.sequence is None:
                kept = [i for i, t in enumerate(request.items) if t >= offset]
                again.items.extend(request.items[i] - offset for i in kept)
                again.priorities.extend(request.priorities[i] for i in kept if request.priorities)
            else:  # the new episode's sequences begin at its first step (default priorities)
                end = again.first_step + again.steps - self.signature.ahead(again.end_of_episode)
                again.items.extend(self.signature.items_in(begun.get(new_id, 0), end))
                begun[new_id] = max(begun.get(new_id, 0), end)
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
