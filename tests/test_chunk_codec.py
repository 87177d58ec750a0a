"""Columns round-trip bit for bit; corrupt, truncated or lying frames are refused."""

import lz4.frame
import numpy as np
import pytest

from flappy_dist.env import FlappyBirdVectorEnv
from flappy_dist.env.scripted import ScriptedPolicy
from flappy_dist.replay.chunk_codec import ChunkError, Field, decode_column, encode_column

FRAME = Field("observation", np.float32, (180,))
FIELDS = [FRAME, Field("action", np.int64), Field("reward", np.float32), Field("terminal", bool)]


def lidar_frames(steps=200, seed=0):
    env = FlappyBirdVectorEnv(1)
    obs, _ = env.reset(seed=seed)
    policy, frames = ScriptedPolicy(), [obs[0]]
    for _ in range(steps - 1):
        obs, *_ = env.step(policy(env.game))
        frames.append(obs[0])
    return np.array(frames)


def values_for(field, steps, rng):
    if field.dtype == bool:
        return rng.random((steps, *field.shape)) < 0.5
    if field.dtype.kind == "i":
        return rng.integers(-(2**62), 2**62, (steps, *field.shape))
    bits = rng.integers(0, 2**32, (steps, *field.shape), dtype=np.uint32)
    return bits.view(np.float32)  # every bit pattern, NaNs and infinities included


@pytest.mark.parametrize("field", FIELDS, ids=lambda f: f.name)
@pytest.mark.parametrize("steps", [1, 64])
def test_columns_round_trip_bit_for_bit(field, steps):
    values = values_for(field, steps, np.random.default_rng(steps))
    decoded = decode_column(field, encode_column(field, values), steps)
    assert decoded.dtype == field.dtype and decoded.shape == values.shape
    assert decoded.tobytes() == values.tobytes()


def test_lidar_frames_compress_and_round_trip():
    frames = lidar_frames()
    data = encode_column(FRAME, frames)
    assert len(data) < 0.6 * frames.nbytes  # about 2.2x on LIDAR frames
    np.testing.assert_array_equal(decode_column(FRAME, data, len(frames)), frames)


def test_values_that_do_not_fit_the_field_are_refused():
    with pytest.raises(ValueError, match="'observation'.*float64 values of shape .90,."):
        encode_column(FRAME, np.zeros((3, 90)))


def test_a_flipped_byte_fails_the_checksum():
    frames = lidar_frames(64)
    data = bytearray(encode_column(FRAME, frames))
    data[len(data) // 2] ^= 0xFF
    with pytest.raises(ChunkError, match="'observation': corrupt lz4 frame or checksum mismatch"):
        decode_column(FRAME, bytes(data), 64)


@pytest.mark.parametrize("data", [b"", b"not lz4 at all", b"\x04\x22\x4d\x18garbage"])
def test_garbage_is_not_an_lz4_frame(data):
    with pytest.raises(ChunkError, match="'observation'"):
        decode_column(FRAME, data, 1)


def test_truncated_frame_is_refused():
    data = encode_column(FRAME, lidar_frames(64))
    with pytest.raises(ChunkError, match="'observation'"):
        decode_column(FRAME, data[: len(data) - 10], 64)


def test_a_frame_of_another_size_is_refused_before_decompressing():
    bomb = lz4.frame.compress(bytes(1 << 26), store_size=True)  # 64 MiB of zeros, ~250 KB sent
    with pytest.raises(
        ChunkError, match="declares 67108864 bytes, 1 steps of .180,. float32 take 720"
    ):
        decode_column(FRAME, bomb, 1)
    unsized = lz4.frame.compress(bytes(720), store_size=False)
    with pytest.raises(ChunkError, match="declares 0 bytes"):
        decode_column(FRAME, unsized, 1)
