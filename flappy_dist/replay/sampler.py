"""The learner's side of sampling: batches decoded into tensors on its device, ahead of use.

``Sampler`` fetches and decodes in a thread of the learner's process (on a GPU the decode runs
on the device). ``ProcessSampler``, the CPU learner's, does the same in a process of its own
and hands the tensors over in shared memory: a sampler thread beside a CPU train step slowed
the step by 20-30 % (the GIL and gRPC's own threads waking hundreds of times a second), a
sampler process by about 3 % (docs/benchmarks.md).
"""

import contextlib
import multiprocessing
import queue
import signal
import threading
import time

import grpc
import numpy as np
import torch
import torch.multiprocessing

from flappy_dist.proto import replay_pb2
from flappy_dist.replay.codebook import ESCAPE, CodedBatch
from flappy_dist.replay.decode import codebook_tensor, decode_windows, to_device
from flappy_dist.replay.priority_stream import PriorityStream
from flappy_dist.replay.protocol import ReplayError, from_tensor, replay_error
from flappy_dist.replay.spec import NEXT_STACKED, STACKED

CHILD_STOP_S = 1.0  # how long ProcessSampler.close waits for its child before killing it


class Sampler:
    """Batches of a table as tensors on ``device``, fetched and decoded by a background thread
    ahead of use.

    ``next()`` returns ``{"obs": (B, T, 180), "next_obs": ..., "action": (B,), ...}``:
    next_obs is the window ``horizon`` steps on (the table's), and with a horizon h > 1 the
    other fields are (B, h) (see replay/table.py). On the
    CPU the thread decodes with one compiled pass that lets go of the GIL; for CUDA, the coded
    bytes go to pinned memory, then to the device without blocking, and are decoded there with
    torch ops on a stream of the sampler's own.
    """

    def __init__(
        self, client, table: str, batch_size: int, prefetch: int = 4, timeout=None, device="cpu"
    ):
        timeout = client.timeout if timeout is None else timeout
        self.client, self.table, self.timeout = client, table, timeout
        self.device = torch.device(device)
        self.priorities: PriorityUpdates | None = None  # from the first update_priorities on
        self._queue: queue.Queue = queue.Queue(maxsize=prefetch)
        request = replay_pb2.SampleRequest(table=table, batch_size=batch_size, timeout_s=timeout)
        self._call = client.stub.SampleStream(request)
        self._codebook = np.zeros(0)
        self._codebook_tensor = None
        self.horizon = 1  # the table's, from its first batch on
        self._closing = False
        self._thread = threading.Thread(target=self._fetch, daemon=True, name="sampler")
        self._thread.start()

    def _fetch(self) -> None:
        # One thread for this thread's ops (the setting is per thread): the train step keeps
        # the learner's threads to itself.
        torch.set_num_threads(1)
        cuda = self.device.type == "cuda"
        stream = torch.cuda.Stream(self.device) if cuda else None
        try:
            with torch.cuda.stream(stream) if cuda else contextlib.nullcontext():
                for response in self._call:
                    batch = self._decode(response)
                    if cuda:
                        stream.synchronize()  # the sampler's own work only
                    self._queue.put(batch)
        except grpc.RpcError as error:
            if not self._closing:
                self._queue.put(replay_error(self.client.address, error))
        except ReplayError as error:
            self._call.cancel()
            self._queue.put(error)

    def _decode(self, response: replay_pb2.SampleResponse) -> dict[str, torch.Tensor]:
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
        if len(added) or self._codebook_tensor is None:
            self._codebook = np.concatenate([self._codebook.astype(added.dtype), added])
            self._codebook_tensor = codebook_tensor(self._codebook, self.device)
        batch = CodedBatch(
            response.mask, response.codes, response.escapes, response.items, response.window, {}
        )
        frames = decode_windows(
            batch, self._codebook_tensor, added.dtype, tuple(response.row_shape)
        )
        fields = {
            name: to_device(from_tensor(t), self.device) for name, t in response.fields.items()
        }
        self.horizon = response.horizon or 1
        return as_batch(frames, fields, self.horizon)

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
        if self.device.type == "cuda":  # made on the sampler's stream, used on this one
            for tensor in item.values():
                tensor.record_stream(torch.cuda.current_stream(self.device))
        return item

    def update_priorities(self, keys, priorities) -> None:
        """New priorities of sampled items (by their "key"), sent by a thread of their own."""
        if self.priorities is None:
            self.priorities = PriorityUpdates(self.client, self.table)
        self.priorities.put(keys, priorities)

    def close(self) -> None:
        self._closing = True
        self._call.cancel()
        self._thread.join(timeout=5)
        if self.priorities is not None:
            self.priorities.close()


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


def as_batch(frames: torch.Tensor, fields: dict, shift: int) -> dict[str, torch.Tensor]:
    """A batch from its rows (B, stack + shift, ...): obs is the first stack, next_obs the
    last, ``shift`` rows on (a window as the server sends it: shift = horizon)."""
    return {STACKED: frames[:, :-shift], NEXT_STACKED: frames[:, shift:], **fields}


class ProcessSampler:
    """``Sampler``'s batches (CPU tensors), fetched and decoded by a child process into a ring
    of shared-memory slots, so that the learner's process runs nothing but its train step.
    Only slot numbers travel per batch; a batch stays valid until the next ``poll``/``next``."""

    def __init__(self, client, table: str, batch_size: int, prefetch: int, timeout: float):
        self.address, self.timeout = client.address, timeout
        context = torch.multiprocessing.get_context("spawn")
        # Pipes and a SimpleQueue, not Queues: those start a feeder thread in the learner.
        self._ready, ready = context.Pipe(duplex=False)  # the shared tensors once, then slots
        self._free = context.SimpleQueue()  # slots the child may fill again; -1: stop
        updates, self._updates = context.Pipe(duplex=False)  # (keys, priorities) to the child
        for slot in range(prefetch + 2):  # prefetch filled, one in use, one being filled
            self._free.put(slot)
        self._slots = None
        self._in_use = None
        self._stop = context.Event()
        self._process = context.Process(
            target=_serve_batches,
            args=(client.address, client.timeout, client.security, table, batch_size, prefetch)
            + (timeout, prefetch + 2, ready, self._free, self._stop, updates),
            daemon=True,
            name="sampler",
        )
        self._process.start()

    def next(self) -> dict[str, torch.Tensor]:
        batch = self.poll(self.timeout + 1.0)
        if batch is None:
            raise ReplayError(f"no batch from {self.address} within {self.timeout + 1:g} s", None)
        return batch

    def poll(self, timeout: float) -> dict[str, torch.Tensor] | None:
        """The next batch, or None if none came within ``timeout`` s (the previous batch's
        slot goes back to the child now)."""
        if self._in_use is not None:
            self._free.put(self._in_use)
            self._in_use = None
        deadline = time.monotonic() + timeout
        while True:
            try:
                waiting = self._ready.poll(max(0.0, deadline - time.monotonic()))
                item = self._ready.recv() if waiting else None
            except EOFError:
                item = None
            if item is None:
                if not self._process.is_alive():
                    raise ReplayError(
                        f"the sampler process for {self.address} ended (exit code "
                        f"{self._process.exitcode}) without saying why",
                        None,
                    ) from None
                return None
            if isinstance(item, ReplayError):
                raise item
            if isinstance(item, int):
                self._in_use = item
                frames, fields = self._slots[item]
                return as_batch(frames, fields, self._shift)
            self._slots, self._shift = item  # the shared tensors and next_obs's shift, sent once

    def update_priorities(self, keys, priorities) -> None:
        """New priorities of sampled items (by their "key"): the child sends them. A child
        that has ended drops them (the next ``poll`` says why it ended)."""
        with contextlib.suppress(BrokenPipeError):
            self._updates.send((np.array(keys), np.asarray(priorities)))

    def close(self) -> None:
        """Stop the child; one still waiting for the server after CHILD_STOP_S (a sample the
        limiter or a stopping server holds) is killed: it holds nothing but prefetched batches."""
        self._updates.close()
        self._stop.set()
        self._free.put(-1)  # wakes a child that waits for a slot
        self._process.join(timeout=CHILD_STOP_S)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=5)


def _serve_batches(
    address,
    connect_timeout,
    security,
    table,
    batch_size,
    prefetch,
    timeout,
    slots,
    ready,
    free,
    stop,
    updates,
):
    """The sampler process: a ``Sampler``'s batches copied into shared slots, their numbers
    sent to ``ready`` until ``stop`` is set; a ReplayError is sent there too, and ends it.
    Priorities from ``updates`` go to the server as they come."""
    from flappy_dist.replay.client import ReplayClient

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the learner's to handle
    torch.set_num_threads(1)
    learner = multiprocessing.parent_process()
    shared = None

    def wanted() -> bool:  # a learner killed with -9 cannot set stop
        return not stop.is_set() and learner.is_alive()

    try:
        with ReplayClient(address, connect_timeout, security) as client:
            sampler = Sampler(client, table, batch_size, prefetch, timeout)

            def forward_priorities() -> None:
                with contextlib.suppress(EOFError, OSError):  # the learner closed its end
                    while True:
                        sampler.update_priorities(*updates.recv())

            threading.Thread(target=forward_priorities, daemon=True).start()
            try:
                while wanted():
                    batch = sampler.poll(0.5)
                    if batch is None:
                        continue
                    # obs, then the rows of next_obs past it: obs + horizon rows, or both
                    # stacks whole where the horizon is past the stack
                    shift = min(sampler.horizon, batch[STACKED].shape[1])
                    frames = torch.cat([batch[STACKED], batch[NEXT_STACKED][:, -shift:]], dim=1)
                    fields = {k: v for k, v in batch.items() if k not in (STACKED, NEXT_STACKED)}
                    if shared is None:
                        shared = [
                            (
                                frames.clone().share_memory_(),
                                {k: v.clone().share_memory_() for k, v in fields.items()},
                            )
                            for _ in range(slots)
                        ]
                        ready.send((shared, shift))
                    while free.empty() and wanted():  # SimpleQueue.get cannot time out
                        time.sleep(0.005)  # the learner holds prefetched batches
                    slot = free.get() if wanted() else -1
                    if slot < 0 or stop.is_set():
                        break
                    shared[slot][0].copy_(frames)
                    for name, values in fields.items():
                        shared[slot][1][name].copy_(values)
                    ready.send(slot)
            finally:
                sampler.close()
    except ReplayError as error:
        if not stop.is_set():
            with contextlib.suppress(OSError):
                ready.send(error)
    except (EOFError, OSError):  # the learner is gone (killed): nothing to send to
        pass
