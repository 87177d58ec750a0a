"""The codebook: rows coded and decoded bit for bit, escapes past its capacity, LIDAR sizes."""

import numpy as np
import pytest

from flappy_dist.replay.codebook import ESCAPE, Codebook, CodedBatch
from flappy_dist.replay.decode import decode, decode_windows, padded

try:
    import torch

    from flappy_dist.replay.tensors import decode_with_torch
except ModuleNotFoundError:  # a core install (no torch): the compiled decode alone
    torch = None


def decoded(book: Codebook, coded, rows: int) -> np.ndarray:
    """What a sampler gets back for ``rows`` rows coded as ``coded``: on the CPU (compiled),
    and as on a GPU (torch ops, here on CPU tensors), which must agree bit for bit."""
    mask = np.frombuffer(coded.mask, np.uint8).reshape(rows, -1)
    codes = np.frombuffer(coded.codes, "<u2")
    escapes = np.frombuffer(coded.escapes, book.dtype)
    table = padded(book.values())
    compiled = decode(mask, codes, escapes, table, book.width)
    if torch is not None:
        tensors = (torch.from_numpy(a.copy()) for a in (mask, codes, escapes, table))
        with_torch = decode_with_torch(*tensors, book.width).numpy()
        np.testing.assert_array_equal(with_torch.view(np.uint8), compiled.view(np.uint8))
    return compiled


def awkward_values(rng, rows: int, width: int) -> np.ndarray:
    """float32 rows with repeats, 1.0 runs, -0.0 beside 0.0, infinities and NaN payloads."""
    values = rng.choice(np.float32([0.25, 0.5, 1.0, 1.0, 1.0, 3.0]), size=(rows, width))
    bits = values.view(np.uint32)
    bits[:, 0] = 0x80000000  # -0.0
    bits[:, 1] = 0x00000000  # 0.0
    bits[:, 2] = 0x7FC00001  # a NaN with a payload
    bits[:, 3] = 0x7F800000  # +inf
    values[:, 4] = rng.random(rows, dtype=np.float32)  # one distinct value per row
    return values


def test_rows_come_back_bit_for_bit():
    rng = np.random.default_rng(0)
    book = Codebook(np.float32, 37)  # not a multiple of 8: the mask's last byte is partial
    for _ in range(5):
        rows = awkward_values(rng, 64, 37)
        coded = book.encode(rows)
        fill = book.values()[:1].view(np.uint32)
        assert coded.code_ends[-1] == np.count_nonzero(rows.view(np.uint32) != fill)
        got = decoded(book, coded, 64)
        np.testing.assert_array_equal(got.view(np.uint32), rows.view(np.uint32))
    assert book.escaped == 0 and book.values()[0] == 1.0  # the most frequent value is the fill


def test_values_past_the_capacity_are_kept_behind_the_escape_code():
    rng = np.random.default_rng(1)
    book = Codebook(np.float32, 16, capacity=50)
    rows = rng.random((40, 16), dtype=np.float32)  # 640 distinct values
    coded = book.encode(rows)
    codes = np.frombuffer(coded.codes, "<u2")
    assert book.size == 50 and (codes == ESCAPE).sum() == book.escaped > 500
    assert coded.escape_ends[-1] == book.escaped
    np.testing.assert_array_equal(decoded(book, coded, 40), rows)
    again = book.encode(rows[:3])  # known values keep their codes, the rest escape again
    np.testing.assert_array_equal(decoded(book, again, 3), rows[:3])


@pytest.mark.parametrize("dtype", [np.uint8, np.int64, np.float64, bool])
def test_other_dtypes(dtype):
    rng = np.random.default_rng(2)
    rows = rng.integers(0, 3, size=(10, 2, 5)).astype(dtype)
    book = Codebook(rows.dtype, 10)
    coded = book.encode(rows)
    np.testing.assert_array_equal(decoded(book, coded, 10).reshape(rows.shape), rows)


def test_lidar_frames_take_about_a_third_of_their_values():
    pytest.importorskip("gymnasium", reason="the env comes with flappy-dist[train]")
    from flappy_dist.env import FlappyBirdVectorEnv
    from flappy_dist.env.scripted import ScriptedPolicy

    env = FlappyBirdVectorEnv(16, private_zone=15)
    obs, _ = env.reset(seed=0)
    policy, frames = ScriptedPolicy(), [obs]
    for _ in range(300):
        frames.append(env.step(policy(env.game))[0])
    frames = np.concatenate(frames).astype(np.float32)
    book = Codebook(np.float32, 180)
    coded = [book.encode(frames[s : s + 64]) for s in range(0, len(frames), 64)]
    per_row = sum(c.nbytes for c in coded) / len(frames)
    assert per_row < 720 / 2.5, per_row
    batch = CodedBatch(  # every frame once, as items of 4 consecutive rows
        b"".join(bytes(c.mask) for c in coded),
        b"".join(bytes(c.codes) for c in coded),
        b"",
        len(frames) // 4,
        4,
        {},
    )
    got = decode_windows(batch, padded(book.values()), np.float32, (180,))
    np.testing.assert_array_equal(got, frames.reshape(-1, 4, 180))
