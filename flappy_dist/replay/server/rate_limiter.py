"""Reverb's rate limiter: how far sampling may run ahead of, or behind, inserting.

Semantics of DeepMind Reverb 0.14 (SPEC section 3), on lifetime counters ``inserts``,
``samples`` (one per sampled item: a batch of 256 counts 256) and ``deletes``:

- an insert of n items may go ahead if ``inserts + n - deletes <= min_size_to_sample``, or
  ``(inserts + n) * samples_per_insert - samples <= max_diff``;
- a sample of n items may go ahead if ``inserts - deletes >= min_size_to_sample`` and
  ``inserts * samples_per_insert - samples - n >= min_diff``.

The limiter does not lock: its owner (a table) calls it under its own ``threading.Condition``
and the waits below release that condition while they sleep. Waits never spin, honour their
timeout, wake when the other side moves (the owner notifies), and end with ``Cancelled`` when
the limiter is closed.
"""

import contextlib
import math
import sys
import threading
import time

from flappy_dist.replay.spec import RateLimiterConfig


class DeadlineExceeded(TimeoutError):
    """A blocked insert or sample waited its whole timeout."""


class Cancelled(RuntimeError):
    """The table was closed (server shutdown or reset) while a call waited."""


class RateLimiter:
    """Counters and admission of one table; callers hold ``condition`` around every method."""

    def __init__(self, config: RateLimiterConfig, condition: threading.Condition):
        self.config = config
        self._condition = condition
        self.inserts = 0
        self.samples = 0
        self.deletes = 0
        self.closed = False
        self.blocked_insert_seconds = 0.0
        self.blocked_sample_seconds = 0.0
        self.waiting_inserts = 0  # calls blocked right now
        self.waiting_samples = 0

    @property
    def size(self) -> int:
        return self.inserts - self.deletes

    def insertable(self) -> int:
        """The most items that may be inserted now, in one go (sys.maxsize: no bound)."""
        c = self.config
        if math.isinf(c.max_diff):
            return sys.maxsize
        guess = max(
            0,
            c.min_size_to_sample - self.size,
            math.floor((c.max_diff + self.samples) / c.samples_per_insert) - self.inserts,
        )
        return _largest(guess, self.can_insert)

    def sampleable(self) -> int:
        """The most items that may be sampled now, in one go (sys.maxsize: no bound)."""
        c = self.config
        if self.size < c.min_size_to_sample:
            return 0
        if math.isinf(c.min_diff):
            return sys.maxsize
        guess = max(0, math.floor(self.inserts * c.samples_per_insert - self.samples - c.min_diff))
        return _largest(guess, self.can_sample)

    def can_insert(self, n: int = 1) -> bool:
        c = self.config
        if self.inserts + n - self.deletes <= c.min_size_to_sample:
            return True
        return (self.inserts + n) * c.samples_per_insert - self.samples <= c.max_diff

    def can_sample(self, n: int = 1) -> bool:
        c = self.config
        if self.size < c.min_size_to_sample:
            return False
        return self.inserts * c.samples_per_insert - self.samples - n >= c.min_diff

    def wait_to_insert(self, timeout: float) -> int:
        """Block until at least one item may be inserted; return how many may."""
        self.wait(lambda: self.insertable() > 0, timeout, True)
        return self.insertable()

    def wait_to_sample(self, n: int, timeout: float) -> None:
        """Block until ``n`` items may be sampled at once."""
        self.wait(lambda: self.can_sample(n), timeout, False)

    def record(self, inserts: int = 0, samples: int = 0, deletes: int = 0) -> None:
        """Count what the table did and wake the waiters of the other side."""
        self.inserts += inserts
        self.samples += samples
        self.deletes += deletes
        self._condition.notify_all()

    def close(self) -> None:
        """Cancel every waiting call, and every call after this one."""
        self.closed = True
        self._condition.notify_all()

    def check_open(self, inserting: bool) -> None:
        if self.closed:
            raise Cancelled(f"{_what(inserting)} cancelled: the table is closed")

    def timed_out(self, inserting: bool, timeout: float) -> DeadlineExceeded:
        return DeadlineExceeded(
            f"{_what(inserting)} waited {timeout:g} s for the rate limiter "
            f"(size {self.size}, inserts {self.inserts}, samples {self.samples})"
        )

    @contextlib.contextmanager
    def waiting(self, inserting: bool):
        """Count one blocked call (``waiting_*`` now, ``blocked_*_seconds`` in all) while the
        body runs. Callers hold the condition, or run where nothing else changes the counters
        (the async server's event loop)."""
        start = time.monotonic()
        if inserting:
            self.waiting_inserts += 1
        else:
            self.waiting_samples += 1
        try:
            yield
        finally:
            blocked = time.monotonic() - start
            if inserting:
                self.waiting_inserts -= 1
                self.blocked_insert_seconds += blocked
            else:
                self.waiting_samples -= 1
                self.blocked_sample_seconds += blocked

    def wait(self, ready, timeout: float, inserting: bool) -> None:
        """Block, on the condition, until ``ready()`` (called with the condition held)."""
        self.check_open(inserting)
        if ready():
            return
        deadline = time.monotonic() + timeout
        with self.waiting(inserting):
            while not ready():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise self.timed_out(inserting, timeout)
                self._condition.wait(remaining)
                if self.closed:
                    raise Cancelled(
                        f"{_what(inserting)} cancelled: the table was closed while it waited"
                    )


def _what(inserting: bool) -> str:
    return "insert" if inserting else "sample"


def _largest(guess: int, allowed) -> int:
    """The largest n >= 0 with allowed(n), starting from a float-computed guess."""
    while guess > 0 and not allowed(guess):
        guess -= 1
    while allowed(guess + 1):
        guess += 1
    return guess
