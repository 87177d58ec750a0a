"""Columns of steps to compressed bytes and back.

On the wire, one column holds one field (say, the LIDAR frames) of consecutive steps as an lz4
frame with a content checksum. LIDAR frames compress about 2.2x with plain lz4 (runs of rays
that hit nothing read exactly 1.0); byte shuffling or XOR deltas between frames made them
larger, so neither is used. The server, once it has checked a column, keeps the stacked field
in the form that suits it (``replay/storage/``) and the others as they are.

Decoding never trusts the sender: the frame must declare its decompressed size, that size must
be what the field's dtype, shape and step count call for (checked before decompressing, so a
small message cannot expand into a huge one), and the checksum must match.
"""

from dataclasses import dataclass

import lz4.frame
import numpy as np


class ChunkError(ValueError):
    """A column that is not a valid lz4 frame, fails its checksum or has the wrong size."""


@dataclass(frozen=True)
class Field:
    """One per-step field of a table's signature."""

    name: str
    dtype: np.dtype
    shape: tuple[int, ...] = ()
    # how a table stores it (replay/storage/forms.py): auto, codebook, lz4 or raw; a field
    # other than the stacked one is kept raw with each item
    codec: str = "auto"

    def __post_init__(self):
        object.__setattr__(self, "dtype", np.dtype(self.dtype))
        object.__setattr__(self, "shape", tuple(int(d) for d in self.shape))
        size = self.dtype.itemsize * int(np.prod(self.shape, dtype=np.int64))
        object.__setattr__(self, "step_bytes", size)

    def nbytes(self, steps: int) -> int:
        return steps * self.step_bytes


def encode_column(field: Field, values: np.ndarray) -> bytes:
    """Compress ``values`` (steps, *field.shape) of field.dtype; raise ValueError if they aren't."""
    values = np.asarray(values)
    if values.dtype != field.dtype or values.shape[1:] != field.shape:
        raise ValueError(
            f"field {field.name!r}: got {values.dtype} values of shape {values.shape[1:]} "
            f"per step, the signature says {field.dtype} of shape {field.shape}"
        )
    return lz4.frame.compress(
        np.ascontiguousarray(values).tobytes(), content_checksum=True, store_size=True
    )


def decode_column(field: Field, data: bytes, steps: int) -> np.ndarray:
    """The (steps, *field.shape) array that ``data`` holds; ChunkError if it holds anything else."""
    expected = field.nbytes(steps)
    try:
        declared = lz4.frame.get_frame_info(data)["content_size"]
    except (RuntimeError, ValueError, TypeError) as error:
        raise ChunkError(f"field {field.name!r}: not an lz4 frame ({error})") from None
    if declared != expected:
        raise ChunkError(
            f"field {field.name!r}: the frame declares {declared} bytes, {steps} steps of "
            f"{field.shape} {field.dtype} take {expected}"
        )
    try:
        raw = lz4.frame.decompress(data)
    except RuntimeError as error:
        raise ChunkError(
            f"field {field.name!r}: corrupt lz4 frame or checksum mismatch ({error})"
        ) from None
    if len(raw) != expected:
        raise ChunkError(
            f"field {field.name!r}: decompressed to {len(raw)} bytes, expected {expected}"
        )
    return np.frombuffer(raw, dtype=field.dtype).reshape((steps, *field.shape))
