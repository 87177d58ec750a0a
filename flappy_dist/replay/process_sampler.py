"""The CPU learner's sampler: ``Sampler``'s batches fetched and decoded by a process of its
own, handed over in shared memory. A sampler thread beside a CPU train step slowed the step by
20-30 % (the GIL and gRPC's own threads waking hundreds of times a second), a sampler process
by about 3 % (docs/benchmarks.md).
"""

import contextlib
import multiprocessing
import signal
import threading
import time

import numpy as np
import torch
import torch.multiprocessing

from flappy_dist.replay.protocol import ReplayError
from flappy_dist.replay.sampler import CHILD_STOP_S, as_batch, open_sampler
from flappy_dist.replay.spec import NEXT_STACKED, STACKED


class ProcessSampler:
    """``Sampler``'s batches (CPU tensors), fetched and decoded by a child process into a ring
    of shared-memory slots, so that the learner's process runs nothing but its train step.
    Only slot numbers travel per batch; a batch stays valid until the next ``poll``/``next``."""

    def __init__(self, client, table: str, batch_size: int, prefetch: int, timeout: float, also=()):
        """Batches of ``batch_size`` items of ``table``, ``prefetch`` of them ahead; ``also``:
        [(table, items), ...] drawn into each batch after them (``MixedSampler``)."""
        self.address, self.timeout = client.address, timeout
        parts = [(table, batch_size), *also]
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
            args=(client.address, client.timeout, client.security, parts, timeout)
            + (prefetch, prefetch + 2, ready, self._free, self._stop, updates),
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
                return as_batch(frames, fields, STACKED, self._shift)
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
    parts,
    timeout,
    prefetch,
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
            sampler = open_sampler(client, parts, prefetch, timeout, device="cpu")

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
