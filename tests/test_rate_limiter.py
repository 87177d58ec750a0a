"""The rate limiter's exact bounds (Reverb's semantics), its waits, timeouts and cancellation."""

import threading
import time

import numpy as np
import pytest
from replay_helpers import wait_until

from flappy_dist.replay.server.rate_limiter import Cancelled, DeadlineExceeded, RateLimiter
from flappy_dist.replay.spec import RateLimiterConfig

PAPER = RateLimiterConfig.sample_to_insert_ratio(32, 1000, 3200)


def limiter(config=PAPER):
    return RateLimiter(config, threading.Condition())


def held(config=PAPER):
    """A limiter whose condition this thread holds (as a table holds it around every call)."""
    rl = limiter(config)
    rl._condition.acquire()
    return rl


def test_paper_settings():
    assert (PAPER.min_diff, PAPER.max_diff) == (28800, 35200)


def test_table_nobody_samples_fills_to_exactly_1100_items():
    rl = held()
    while rl.can_insert():
        rl.record(inserts=1)
    assert rl.size == 1100
    assert rl.insertable() == 0


def test_insertable_and_sampleable_match_can_insert_and_can_sample():
    rng = np.random.default_rng(0)
    for config in (PAPER, RateLimiterConfig.sample_to_insert_ratio(0.3, 7, 5.5)):
        rl = held(config)
        for _ in range(3000):
            m, n = rl.insertable(), rl.sampleable()
            assert (m == 0 or rl.can_insert(m)) and not rl.can_insert(m + 1)
            assert (n == 0 or rl.can_sample(n)) and not rl.can_sample(n + 1)
            move = rng.integers(3)
            if move == 0 and m:
                rl.record(inserts=int(rng.integers(1, min(m, 50) + 1)))
            elif move == 1 and n:
                rl.record(samples=int(rng.integers(1, min(n, 300) + 1)))
            elif move == 2 and rl.size > 0:
                rl.record(deletes=1)


def test_sampling_stays_within_the_error_buffer():
    rl = held()
    rl.record(inserts=1100)
    # inserts * 32 - samples - n >= 28800  ->  at most 35200 - 28800 = 6400 samples now
    assert rl.sampleable() == 6400
    assert rl.can_sample(6400) and not rl.can_sample(6401)
    rl.record(samples=6400)
    assert rl.insertable() == 200  # (1100 + m) * 32 - 6400 <= 35200


def test_no_sampling_below_min_size():
    rl = held()
    rl.record(inserts=999)
    assert rl.sampleable() == 0 and not rl.can_sample(1)
    rl.record(inserts=1)
    assert rl.can_sample(1)
    rl.record(deletes=1)  # FIFO eviction brings the size under min size again
    assert not rl.can_sample(1)


def test_min_size_limiter_only_gates_sampling():
    rl = held(RateLimiterConfig.min_size(10))
    rl.record(inserts=9)
    assert rl.insertable() > 10**9 and rl.sampleable() == 0
    rl.record(inserts=1)
    assert rl.sampleable() > 10**9


@pytest.mark.parametrize(
    "args, message",
    [
        ((32, 1000, 10), "error_buffer=10 is too small.*at least max.1, samples_per_insert. = 32"),
        ((0, 1000, 10), "samples_per_insert must be > 0"),
        ((32, 0, 3200), "min_size_to_sample must be >= 1"),
    ],
)
def test_bad_settings_are_rejected(args, message):
    with pytest.raises(ValueError, match=message):
        RateLimiterConfig.sample_to_insert_ratio(*args)


def test_blocked_sample_times_out():
    rl = limiter()
    start = time.monotonic()
    with rl._condition, pytest.raises(DeadlineExceeded, match="sample waited 0.2 s"):
        rl.wait_to_sample(256, timeout=0.2)
    assert 0.2 <= time.monotonic() - start < 1.0
    assert rl.blocked_sample_seconds >= 0.2 and rl.waiting_samples == 0


def run_in_thread(fn):
    result = {}

    def target():
        try:
            result["value"] = fn()
        except Exception as error:  # handed to the test
            result["error"] = error

    thread = threading.Thread(target=target)
    thread.start()
    return thread, result


def test_blocked_insert_wakes_when_the_sampler_moves():
    rl = limiter()
    cond = rl._condition
    with cond:
        rl.record(inserts=1100)

    def insert():
        with cond:
            return rl.wait_to_insert(timeout=5)

    thread, result = run_in_thread(insert)

    def waiting() -> bool:
        with cond:
            return rl.waiting_inserts == 1

    assert wait_until(waiting, timeout=5)  # it is in the wait, holding nothing
    time.sleep(0.1)
    with cond:
        assert result == {} and rl.waiting_inserts == 1  # still there: blocked, no answer
        rl.record(samples=64)  # 64 samples make room for 2 inserts
    thread.join(2)
    assert result == {"value": 2}
    assert rl.blocked_insert_seconds >= 0.1


def test_close_cancels_waiters_at_once():
    rl = limiter()
    cond = rl._condition

    def sample():
        with cond:
            rl.wait_to_sample(1, timeout=30)

    thread, result = run_in_thread(sample)
    time.sleep(0.1)
    start = time.monotonic()
    with cond:
        rl.close()
    thread.join(2)
    assert time.monotonic() - start < 1.0
    assert isinstance(result["error"], Cancelled)
    with cond, pytest.raises(Cancelled):
        rl.wait_to_insert(timeout=1)
