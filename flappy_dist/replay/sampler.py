"""Sampling a table: batches fetched and decoded ahead of use, and priorities sent back.

``Sampler`` fetches and decodes in a thread of the caller's process, into numpy arrays, or
torch tensors on a device when asked (``device=``; the only use of torch here). The CPU
learner's ``ProcessSampler`` (``replay/process_sampler.py``) runs one in a process of its own.
"""

import contextlib
import queue
import threading
import time

import grpc
import numpy as np

from flappy_dist.proto import replay_pb2
from flappy_dist.replay.priority_stream import PriorityStream
from flappy_dist.replay.protocol import ReplayError, from_tensor, replay_error
from flappy_dist.replay.spec import MASK, STACKED
from flappy_dist.replay.storage.codebook import ESCAPE
from flappy_dist.replay.storage.decode import BatchError, decode_rows, decode_sequence, padded
from flappy_dist.replay.storage.parts import CODEBOOK, CodedBatch

CHILD_STOP_S = 1.0  # how long a closing sampler waits (for its last answers, its child process)


class Sampler:
    """Batches of a table, fetched and decoded by a background thread ahead of use.

    ``next()`` returns a dict of arrays: with a stacked field (say ``obs``), ``obs`` (B, stack,
    ...) and ``next_obs``, the window ``horizon`` steps on; every other field of the signature
    at the item's step t, (B, ...), or at steps t .. t + horizon - 1, (B, horizon, ...), when the
    horizon is > 1 (see replay/server/table.py); and what the server says of each item (spec.
    SAMPLE_INFO: ``key`` for ``update_priorities``, ``probability``, ``priority``,
    ``table_size``). A sequence table's batch: every field (B, length, ...) and ``mask``
    (B, length), true at the episode's steps. ``device=None``: numpy arrays; a torch device
    ("cpu", "cuda"): tensors there (torch must be installed). On the CPU the thread decodes
    with numpy (``storage/decode.py``); for CUDA, a batch whose rows are all codebook rows goes
    to pinned memory coded, then to the device without blocking, and is decoded there with
    torch ops on a stream of the sampler's own (rows of other forms, and a sequence table's,
    are decoded here, then sent).
    """

    def __init__(
        self,
        client,
        table: str,
        batch_size: int,
        max_in_flight: int | None = None,
        timeout=None,
        device=None,
    ):
        timeout = client.timeout if timeout is None else timeout
        max_in_flight = 2 * batch_size if max_in_flight is None else max_in_flight
        if max_in_flight < batch_size:
            raise ValueError(
                f"max_in_flight ({max_in_flight} items) must hold at least one batch of "
                f"{batch_size}"
            )
        self.client, self.table, self.timeout = client, table, timeout
        self.device = None
        if device is not None:
            import torch  # only where tensors are asked for

            self.device = torch.device(device)
        self.priorities: PriorityUpdates | None = None  # from the first update_priorities on
        self._queue: queue.Queue = queue.Queue()  # bounded by the credit: max_in_flight
        self._grants: queue.Queue = queue.Queue()  # the stream's requests: credit
        self._grants.put(
            replay_pb2.SampleRequest(
                table=table, batch_size=batch_size, timeout_s=timeout, credit=max_in_flight
            )
        )
        self._grant = replay_pb2.SampleRequest(credit=batch_size)  # one for each batch taken
        self._call = client.stub.SampleStream(iter(self._grants.get, None))
        self._codebook = np.zeros(0)
        self._padded = self._on_device = None  # the codebook as the decode reads it
        self.horizon = 1  # the table's, from its first batch on
        self._closing = False
        self._thread = threading.Thread(target=self._fetch, daemon=True, name="sampler")
        self._thread.start()

    @property
    def _cuda(self) -> bool:
        return self.device is not None and self.device.type == "cuda"

    def _fetch(self) -> None:
        stream = None
        if self.device is not None:
            import torch

            # One thread for this thread's ops (the setting is per thread): a train step
            # keeps the process's threads to itself.
            torch.set_num_threads(1)
            stream = torch.cuda.Stream(self.device) if self._cuda else None
        try:
            with torch.cuda.stream(stream) if stream else contextlib.nullcontext():
                for response in self._call:
                    batch = self._decode(response)
                    if stream:
                        stream.synchronize()  # the sampler's own work only
                    self._queue.put(batch)
        except grpc.RpcError as error:
            if not self._closing:
                self._queue.put(replay_error(self.client.address, error))
        except ReplayError as error:
            self._call.cancel()
            self._queue.put(error)

    def _decode(self, response: replay_pb2.SampleResponse) -> dict:
        fields = {name: from_tensor(t) for name, t in response.fields.items()}
        rows = None  # the stacked field's, or a sequence table's coded field
        if response.window or response.coded:
            rows = self._rows(response, fields.get(MASK) if response.coded else None)
        if self.device is None:
            fields = {name: values.copy() for name, values in fields.items()}  # writable
        else:
            from flappy_dist.replay.tensors import to_device

            fields = {name: to_device(values, self.device) for name, values in fields.items()}
        self.horizon = response.horizon or 1
        if response.coded:
            return {**fields, response.coded: rows}
        if not response.window:  # no stacked field
            return fields
        return as_batch(rows, fields, response.stacked or STACKED, self.horizon)

    def _rows(self, response: replay_pb2.SampleResponse, mask=None):
        """The batch's stacked rows, (items, window, *row_shape), decoded; with a sequence
        table's ``mask``, its coded field's (items, length, *row_shape)."""
        added = from_tensor(response.codebook)
        if (
            response.codebook_start != len(self._codebook)
            or len(self._codebook) + len(added) > ESCAPE
        ):
            raise ReplayError(
                f"replay server {self.client.address} sent codebook codes from "
                f"{response.codebook_start}, this sampler holds {len(self._codebook)}: "
                "a server of another version? open a new sampler"
            )
        if len(added) or self._padded is None:
            self._codebook = np.concatenate([self._codebook.astype(added.dtype), added])
            self._padded = padded(self._codebook)
            if self._cuda:
                from flappy_dist.replay.tensors import to_device

                self._on_device = to_device(self._padded, self.device)
        r = response
        batch = CodedBatch(
            r.forms, r.mask, r.codes, r.escapes, r.row_data, r.row_sizes, r.items, r.window, {}
        )
        shape = tuple(response.row_shape)
        coded_only = batch.forms == bytes([CODEBOOK]) * len(batch.forms)
        if self._cuda and mask is None and coded_only:
            from flappy_dist.replay import tensors

            return tensors.decode_windows(batch, self._on_device, added.dtype, shape)
        try:
            if mask is None:
                rows = decode_rows(batch, self._padded, added.dtype, shape)
            else:
                rows = decode_sequence(batch, mask, self._padded, added.dtype, shape)
        except BatchError as error:
            message = f"replay server {self.client.address} sent a bad batch: {error}"
            raise ReplayError(message) from None
        if self.device is None:
            return rows
        from flappy_dist.replay.tensors import to_device

        return to_device(rows, self.device)

    def next(self) -> dict[str, np.ndarray]:
        item = self.poll(self.timeout + 1.0)
        if item is None:
            raise ReplayError(
                f"no batch from {self.client.address} within {self.timeout + 1:g} s", None
            )
        return item

    def poll(self, timeout: float) -> dict[str, np.ndarray] | None:
        """The next batch, or None if none came within ``timeout`` s (for callers that check
        something else between waits)."""
        try:
            item = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        if isinstance(item, ReplayError):
            raise item
        self._grants.put(self._grant)  # room for one batch more
        if self._cuda:  # made on the sampler's stream, used on this one
            import torch

            for tensor in item.values():
                tensor.record_stream(torch.cuda.current_stream(self.device))
        return item

    def update_priorities(self, keys, priorities) -> None:
        """New priorities of sampled items (by their "key"), sent by a thread of their own."""
        if self.priorities is None:
            self.priorities = PriorityUpdates(self.client, self.table)
        self.priorities.put(keys, priorities)

    def close(self) -> None:
        """Stop fetching; send the priorities not sent yet (waiting for their answers)."""
        self._closing = True
        self._grants.put(None)
        self._call.cancel()
        deadline = time.monotonic() + 5.0
        while self._thread.is_alive() and time.monotonic() < deadline:
            with contextlib.suppress(queue.Empty):  # a thread held by a full queue goes on
                self._queue.get_nowait()
            self._thread.join(timeout=0.05)
        if self.priorities is not None:
            self.priorities.close()


class MixedSampler:
    """Each batch drawn from several tables at once (Reverb's multi-table pattern): ``parts``
    [(table, items), ...], a ``Sampler`` of each with ``batches_in_flight`` of its batches in
    flight; a batch is the first table's rows, then the next's, and so on (their signatures
    alike). ``update_priorities`` takes a whole batch's keys and sends the first table's
    rows' back to it; the other tables' items keep theirs."""

    def __init__(self, client, parts, batches_in_flight: int, timeout=None, device=None):
        self.client, self.timeout = client, client.timeout if timeout is None else timeout
        self.first_rows = parts[0][1]
        self.samplers = []
        try:
            for table, items in parts:
                in_flight = batches_in_flight * items
                self.samplers.append(Sampler(client, table, items, in_flight, timeout, device))
        except BaseException:
            self.close()
            raise
        self._held: list[dict | None] = [None] * len(parts)

    @property
    def horizon(self) -> int:
        return self.samplers[0].horizon

    def next(self) -> dict:
        item = self.poll(self.timeout + 1.0)
        if item is None:
            raise ReplayError(
                f"no batch from {self.client.address} within {self.timeout + 1:g} s", None
            )
        return item

    def poll(self, timeout: float) -> dict | None:
        """The next batch, or None if some table's part did not come within ``timeout`` s
        (the parts that came are kept for the next call)."""
        deadline = time.monotonic() + timeout
        for i, sampler in enumerate(self.samplers):
            if self._held[i] is None:
                self._held[i] = sampler.poll(max(0.0, deadline - time.monotonic()))
                if self._held[i] is None:
                    return None
        parts, self._held = self._held, [None] * len(self.samplers)
        return {name: _concatenate([p[name] for p in parts]) for name in parts[0]}

    def update_priorities(self, keys, priorities) -> None:
        rows = self.first_rows
        self.samplers[0].update_priorities(keys[:rows], priorities[:rows])

    def close(self) -> None:
        for sampler in self.samplers:
            sampler.close()


def open_sampler(client, parts, batches_in_flight: int, timeout=None, device=None):
    """Batches of ``parts`` [(table, items), ...]: a ``Sampler`` of the one table, or a
    ``MixedSampler`` of several; ``batches_in_flight`` batches fetched ahead."""
    if len(parts) == 1:
        (table, items), in_flight = parts[0], batches_in_flight * parts[0][1]
        return Sampler(client, table, items, in_flight, timeout, device)
    return MixedSampler(client, parts, batches_in_flight, timeout, device)


def _concatenate(values: list):
    """Arrays or tensors joined along their first axis."""
    if isinstance(values[0], np.ndarray):
        return np.concatenate(values)
    import torch

    return torch.cat(values)


class PriorityUpdates:
    """Priorities sent back to the server (a PriorityStream) by a thread of their own, so that
    the learner never waits for it, not even for a stream to open again: what comes while the
    thread is busy goes in its next send (a key's newest priority wins). Keys whose stream
    broke before their answer are counted (``failed``) and dropped: the items keep their old
    priorities; the next update opens a new stream."""

    def __init__(self, client, table: str):
        self.client, self.table = client, table
        self.sent = self.failed = 0  # keys
        self._pending: dict[int, float] = {}
        self._closed, self._stop_timeout = False, CHILD_STOP_S
        self._lock = threading.Condition()
        self._thread = threading.Thread(target=self._send, daemon=True, name="priorities")
        self._thread.start()

    def put(self, keys, priorities) -> None:
        keys, priorities = np.asarray(keys).tolist(), np.asarray(priorities).tolist()
        with self._lock:
            self._pending.update(zip(keys, priorities, strict=True))
            self._lock.notify()

    def _send(self) -> None:
        stream = None
        while True:
            with self._lock:
                while not self._pending and not self._closed:
                    self._lock.wait()
                updates, self._pending = self._pending, {}
            if not updates:  # closed, and everything handed over
                break
            try:
                stream = stream or PriorityStream(self.client, self.table)
                stream.send(updates)
                self.sent += len(updates)
            except ReplayError:
                self.failed += len(updates)
                self._drop(stream, 0)
                stream = None
        if stream is not None:  # the last answers
            self._drop(stream, self._stop_timeout)

    def _drop(self, stream: PriorityStream | None, timeout: float) -> None:
        """Close ``stream`` (waiting up to ``timeout`` s for its answers); what it left
        unanswered counts as failed."""
        if stream is not None:
            stream.close(timeout)
            lost = stream.unanswered_keys
            self.sent -= lost
            self.failed += lost

    def close(self, timeout: float = CHILD_STOP_S) -> None:
        """Send what is pending and wait for the answers (for up to ``timeout`` s), then stop."""
        with self._lock:
            self._closed, self._stop_timeout = True, timeout
            self._lock.notify()
        self._thread.join(timeout + 1.0)


def as_batch(rows, fields: dict, stacked: str, shift: int) -> dict:
    """A batch from its stacked field's rows (B, stack + shift, ...): the field is the first
    stack rows, next_<field> the last, ``shift`` rows on (a window as the server sends it:
    shift = horizon); numpy arrays or tensors."""
    return {stacked: rows[:, :-shift], f"next_{stacked}": rows[:, shift:], **fields}
