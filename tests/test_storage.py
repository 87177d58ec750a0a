"""The storage forms: rows coded and decoded bit for bit in every form (codebook, lz4, raw),
escapes past the codebook's capacity, LIDAR sizes, the chooser's bound (never more than raw)
and a decoder that refuses batches whose parts do not add up."""

import dataclasses

import lz4.block
import numpy as np
import pytest

from flappy_dist.replay.chunk_codec import Field
from flappy_dist.replay.storage.codebook import ESCAPE, Codebook
from flappy_dist.replay.storage.decode import (
    BatchError,
    coded_arrays,
    decode_codebook,
    decode_rows,
    padded,
)
from flappy_dist.replay.storage.forms import TRIAL_EVERY, RowStore
from flappy_dist.replay.storage.parts import CODEBOOK, LZ4, RAW, BatchParts, CodedBatch

try:
    import torch

    from flappy_dist.replay.tensors import decode_with_torch
except ModuleNotFoundError:  # a core install (no torch): the numpy decode alone
    torch = None


def decoded(book: Codebook, coded, rows: int) -> np.ndarray:
    """What a sampler gets back for ``rows`` rows coded as ``coded``: on the CPU (numpy), and
    as on a GPU (torch ops, here on CPU tensors), which must agree bit for bit."""
    mask, codes, escapes = coded_arrays(
        coded.mask, coded.codes, coded.escapes, book.dtype, book.width
    )
    assert len(mask) == rows
    table = padded(book.values())
    compiled = decode_codebook(mask, codes, escapes, table, book.width)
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


@pytest.mark.full  # the env's LIDAR needs numba: the full install
def test_lidar_frames_take_about_a_third_of_their_values():
    pytest.importorskip("gymnasium", reason="the env comes with flappy-dist[train]")
    pytest.importorskip("numba", reason="the LIDAR comes with flappy-dist[train] or [bench]")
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
    batch = batch_of(coded, 4)  # every frame once, as items of 4 consecutive rows
    got = decode_rows(batch, padded(book.values()), np.float32, (180,))
    np.testing.assert_array_equal(got, frames.reshape(-1, 4, 180))


def batch_of(chunks: list, window: int) -> CodedBatch:
    """Every row of ``chunks`` (stored rows, in order) once, as items of ``window`` rows."""
    parts = BatchParts()
    pieces = [(rows, 0, rows.steps) for rows in chunks]
    for rows, a, b in pieces:
        rows.add_to(parts, a, b)
    total = sum(rows.steps for rows in chunks)
    parts.add_forms(pieces, {rows.form for rows in chunks}, total)
    return CodedBatch.joined(parts, total // window, window, {})


def decoded_batch(store: RowStore, chunks: list, window: int) -> np.ndarray:
    batch = batch_of(chunks, window)
    return decode_rows(batch, padded(store.codebook.values()), store.field.dtype, store.field.shape)


def random_rows(rng, dtype, steps: int, shape) -> np.ndarray:
    """Values that no codebook holds and lz4 cannot shrink: random bits of every byte."""
    size = steps * int(np.prod(shape)) * np.dtype(dtype).itemsize
    return np.frombuffer(rng.bytes(size), dtype).reshape(steps, *shape).copy()


@pytest.mark.parametrize("codec", ["auto", "codebook", "lz4", "raw"])
@pytest.mark.parametrize(
    "dtype, shape",
    [
        (np.float32, (17,)),
        (np.float64, (3, 5)),
        (np.int64, (6,)),
        (np.uint8, (84, 84)),
        (np.uint8, (1,)),
    ],
)
def test_any_data_comes_back_exactly_and_never_takes_more_than_raw(codec, dtype, shape):
    """Random values of several dtypes and shapes (a codebook that fills, lz4 that cannot
    compress), then compressible ones: each chunk at most its raw bytes, indices included, and
    every row back bit for bit, the forms mixed in one batch."""
    rng = np.random.default_rng(5)
    store = RowStore(Field("obs", dtype, shape), codec)
    store.codebook = Codebook(dtype, store.width, capacity=300)  # random values fill it at once
    chunks, values = [], []
    for k in range(12):
        rows = random_rows(rng, dtype, 16, shape)
        if k % 3 == 2:  # compressible: few values, long runs
            rows = np.zeros_like(rows)
            rows.reshape(16, -1)[:, :1] = rng.integers(0, 3, (16, 1))
        stored = store.encode(rows)
        assert stored.steps == 16
        assert stored.nbytes <= rows.nbytes, (k, stored.form, stored.nbytes, rows.nbytes)
        chunks.append(stored)
        values.append(rows)
        store.count(stored, 1)
    got = decoded_batch(store, chunks, 4)
    expected = np.concatenate(values).reshape(-1, 4, *shape)
    np.testing.assert_array_equal(got.view(np.uint8), expected.view(np.uint8))
    assert sum(store.stored_bytes.values()) <= sum(store.raw_bytes.values())
    if codec == "raw":
        assert {c.form for c in chunks} == {RAW}


def test_auto_keeps_the_smallest_form_for_each_kind_of_data():
    """LIDAR-like rows (few values, many 1.0): the codebook; an Atari-like frame (one
    background value, a few objects): lz4; random float32 state vectors: the codebook while
    the first trial fills it, raw from the next (its values never repeat)."""
    rng = np.random.default_rng(6)
    lidar = rng.choice(np.float32([1.0, 1.0, 1.0, 0.25, 0.5, 0.75]), size=(64, 180))
    frame = np.full((64, 84, 84), 87, np.uint8)
    frame[:, 10:14, 20:60] = 236
    frame[np.arange(64), rng.integers(0, 84, 64), rng.integers(0, 84, 64)] = 200
    for rows, form, name in ((lidar, CODEBOOK, "codebook"), (frame, LZ4, "lz4")):
        store = RowStore(Field("obs", rows.dtype, rows.shape[1:]))
        assert [store.encode(rows).form for _ in range(TRIAL_EVERY + 2)] == [form] * (
            TRIAL_EVERY + 2
        )
        assert store.described() == f"auto: {name}"
    store = RowStore(Field("obs", np.float32, (17,)))
    forms = [store.encode(rng.standard_normal((64, 17)).astype(np.float32)) for _ in range(80)]
    assert forms[0].form == CODEBOOK and {f.form for f in forms[TRIAL_EVERY + 1 :]} == {RAW}
    assert all(f.nbytes <= 64 * 68 for f in forms)


def test_a_batch_whose_parts_do_not_add_up_is_refused():
    """A decoder checks the parts against the forms before it decompresses: a missing row,
    sizes that do not add up, an lz4 block that would decompress into more than a row."""
    rng = np.random.default_rng(7)
    store = RowStore(Field("obs", np.uint8, (84, 84)), "lz4")
    rows = np.zeros((8, 84, 84), np.uint8)
    rows[:, 3] = rng.integers(0, 255, (8, 84))
    good = batch_of([store.encode(rows)], 4)
    decode_rows(good, padded(np.zeros(0, np.uint8)), np.uint8, (84, 84))
    huge = lz4.block.compress(bytes(64 << 20), store_size=False)  # 256 KB that would be 64 MB
    bad = {
        "a row short": dataclasses.replace(good, forms=good.forms[:-1]),
        "an unknown form": dataclasses.replace(good, forms=b"\x07" + good.forms[1:]),
        "sizes short": dataclasses.replace(good, sizes=good.sizes[:-4]),
        "data cut": dataclasses.replace(good, data=good.data[:-1]),
        "codebook bytes with no codebook rows": dataclasses.replace(good, mask=b"\x00" * 882),
        "a block of 64 MB": dataclasses.replace(
            good,
            forms=bytes([LZ4]) * 8,
            data=huge + good.data[: -len(huge)] if len(huge) < len(good.data) else huge,
            sizes=np.uint32([len(huge)] + [0] * 7).tobytes(),
        ),
        "a block of the wrong size": dataclasses.replace(
            good,
            data=lz4.block.compress(bytes(100), store_size=False) * 8,
            sizes=np.uint32([len(lz4.block.compress(bytes(100), store_size=False))] * 8).tobytes(),
        ),
    }
    for what, batch in bad.items():
        with pytest.raises(BatchError):
            decode_rows(batch, padded(np.zeros(0, np.uint8)), np.uint8, (84, 84))
            pytest.fail(f"{what}: decoded")
