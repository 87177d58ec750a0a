"""A sampled batch's rows back to values, whatever form each row is stored in, with numpy
(a sequence table's coded field: ``decode_sequence``).

Codebook rows (``storage/codebook.py``) decode in four vectorized passes (the mask's bits, the
codes looked up, the escapes put in, the values scattered); lz4 rows (``storage/lz4_rows.py``)
one block at a time, each into its row of the output; raw rows are copied. Nothing here trusts
the sender: the batch's parts must hold exactly the rows, codes, escapes and bytes its forms
and masks call for (``BatchError`` otherwise), checked before anything is decompressed, and an
lz4 block must decompress to exactly one row. The server never imports this module (it sends
rows as it stores them); a GPU's decode of codebook rows is ``replay/tensors.py``'s.
"""

import dataclasses

import lz4.block
import numpy as np

from flappy_dist.replay.storage.codebook import ESCAPE
from flappy_dist.replay.storage.lz4_rows import worst_row_bytes
from flappy_dist.replay.storage.parts import CODEBOOK, LZ4, RAW, CodedBatch


class BatchError(ValueError):
    """A batch whose parts do not add up to its rows (a corrupt or hostile message)."""


def padded(values: np.ndarray) -> np.ndarray:
    """A codebook's values padded to ESCAPE + 1 entries, so that any code indexes it."""
    table = np.zeros(ESCAPE + 1, values.dtype)
    table[: len(values)] = values
    return table


def coded_arrays(mask: bytes, codes: bytes, escapes: bytes, dtype, width: int):
    """Codebook rows' mask (rows, mask bytes), codes and escapes as arrays over their bytes;
    BatchError if the mask is not whole rows."""
    mask_bytes = (width + 7) // 8
    if len(mask) % mask_bytes or len(codes) % 2 or len(escapes) % np.dtype(dtype).itemsize:
        raise BatchError(
            f"codebook rows: {len(mask)} mask bytes for rows of {mask_bytes}, {len(codes)} code "
            f"bytes, {len(escapes)} escape bytes of {np.dtype(dtype)}"
        )
    return (
        np.frombuffer(mask, np.uint8).reshape(-1, mask_bytes),
        np.frombuffer(codes, "<u2"),
        np.frombuffer(escapes, dtype),
    )


def decode_codebook(mask, codes, escapes, codebook: np.ndarray, width: int) -> np.ndarray:
    """The (rows, width) values of codebook rows (``coded_arrays``); ``codebook`` ``padded``."""
    differs = np.unpackbits(mask, axis=1, count=width).view(bool)
    if np.count_nonzero(differs) != len(codes):
        raise BatchError(
            f"codebook rows: their masks name {differs.sum()} codes, {len(codes)} came"
        )
    values = np.take(codebook, codes)  # twice as fast as codebook[codes] (uint16 indices)
    escaped = codes == ESCAPE
    if np.count_nonzero(escaped) != len(escapes):
        raise BatchError(f"codebook rows: {escaped.sum()} escape codes, {len(escapes)} values")
    if len(escapes):
        values[escaped] = escapes
    out = np.full(differs.shape, codebook[0], codebook.dtype)
    out[differs] = values
    return out


def decode_rows(batch: CodedBatch, codebook: np.ndarray, dtype, shape) -> np.ndarray:
    """A batch's (items, window, *shape) rows; ``codebook``: the table's, ``padded`` (any array
    of ``dtype`` when no row is a codebook row)."""
    dtype = np.dtype(dtype)
    width = int(np.prod(shape, dtype=np.int64))
    count = batch.items * batch.window
    forms = np.frombuffer(batch.forms, np.uint8)
    if len(forms) != count:
        raise BatchError(f"{len(forms)} row forms for {batch.items} items of {batch.window} rows")
    coded = forms == CODEBOOK
    if not coded.any():
        if batch.mask or batch.codes or batch.escapes:
            raise BatchError("codebook bytes in a batch without codebook rows")
        return _decode_blocks(batch, forms, dtype, width).reshape(batch.items, batch.window, *shape)
    arrays = coded_arrays(batch.mask, batch.codes, batch.escapes, dtype, width)
    if len(arrays[0]) != np.count_nonzero(coded):
        raise BatchError(f"{len(arrays[0])} codebook rows sent, the forms name {coded.sum()}")
    rows = decode_codebook(*arrays, codebook, width)
    if not coded.all():  # mixed forms: both into one array
        out = np.empty((count, width), dtype)
        out[coded] = rows
        out[~coded] = _decode_blocks(batch, forms, dtype, width)
        rows = out
    elif batch.data or batch.sizes:
        raise BatchError("lz4 or raw bytes in a batch of codebook rows only")
    return rows.reshape(batch.items, batch.window, *shape)


def decode_sequence(batch: CodedBatch, mask, codebook: np.ndarray, dtype, shape) -> np.ndarray:
    """A sequence table's coded field, (items, length, *shape): ``batch``'s rows, one per true
    entry of ``mask`` (items, length; bool) in order, and zeros where it is false (the padding
    after an episode's end)."""
    if not isinstance(mask, np.ndarray) or mask.dtype != bool or mask.ndim != 2:
        raise BatchError("a sequence batch's coded field needs its mask (items x length, bool)")
    steps = int(np.count_nonzero(mask))
    rows = decode_rows(dataclasses.replace(batch, items=steps, window=1), codebook, dtype, shape)
    if steps == mask.size:  # no padding: most batches
        return rows.reshape(*mask.shape, *shape)
    out = np.zeros((*mask.shape, *shape), rows.dtype)
    out[mask] = rows[:, 0]
    return out


def _decode_blocks(batch: CodedBatch, forms: np.ndarray, dtype, width: int) -> np.ndarray:
    """The (rows, width) values of the lz4 and raw rows, in order: their bytes joined once."""
    row_bytes = width * dtype.itemsize
    bad = (forms != CODEBOOK) & (forms != LZ4) & (forms != RAW)
    if bad.any():
        raise BatchError(f"unknown row form {int(forms[bad][0])}")
    lz4_rows = forms == LZ4
    if len(batch.sizes) != 4 * np.count_nonzero(lz4_rows):
        raise BatchError(f"{len(batch.sizes) // 4} lz4 sizes for {lz4_rows.sum()} lz4 rows")
    blocks = forms != CODEBOOK
    sizes = np.full(len(forms), row_bytes, np.int64)
    sizes[lz4_rows] = np.frombuffer(batch.sizes, "<u4")
    sizes = sizes[blocks]
    if sizes.max(initial=0) > worst_row_bytes(row_bytes) or sizes.sum() != len(batch.data):
        raise BatchError(f"row sizes add up to {sizes.sum()}, {len(batch.data)} bytes came")
    if not lz4_rows.any():  # raw rows only
        rows = bytearray(batch.data)
    else:
        data, ends, kinds = memoryview(batch.data), np.cumsum(sizes).tolist(), forms[blocks]
        decompress = lz4.block.decompress
        try:  # a block decompresses into a row at most: lz4 is given the row's size
            rows = bytearray().join(
                decompress(data[end - size : end], uncompressed_size=row_bytes)
                if kind == LZ4
                else data[end - size : end]
                for kind, size, end in zip(kinds.tolist(), sizes.tolist(), ends, strict=True)
            )
        except lz4.block.LZ4BlockError as error:
            raise BatchError(f"a row is not an lz4 block of one row ({error})") from None
    if len(rows) != len(sizes) * row_bytes:  # a block that decompressed short
        raise BatchError(f"the rows decompressed to {len(rows)} bytes, not rows of {row_bytes}")
    return np.frombuffer(rows, dtype).reshape(len(sizes), width)  # writable: a bytearray
