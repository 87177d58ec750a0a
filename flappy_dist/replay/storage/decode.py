"""A sampled batch's rows back to values, whatever form each row is stored in, with numpy.

Codebook rows (``storage/codebook.py``) decode in four vectorized passes (the mask's bits, the
codes looked up, the escapes put in, the values scattered); lz4 rows (``storage/lz4_rows.py``)
one block at a time, each into its row of the output; raw rows are copied. Nothing here trusts
the sender: the batch's parts must hold exactly the rows, codes, escapes and bytes its forms
and masks call for (``BatchError`` otherwise), checked before anything is decompressed, and an
lz4 block must decompress to exactly one row. The server never imports this module (it sends
rows as it stores them); a GPU's decode of codebook rows is ``replay/tensors.py``'s.
"""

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
    values = codebook[codes]
    if len(escapes) or len(codes):
        escaped = codes == ESCAPE
        if np.count_nonzero(escaped) != len(escapes):
            raise BatchError(f"codebook rows: {escaped.sum()} escape codes, {len(escapes)} values")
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
    out = np.empty((count, width), dtype)
    coded = forms == CODEBOOK
    if coded.any():
        arrays = coded_arrays(batch.mask, batch.codes, batch.escapes, dtype, width)
        if len(arrays[0]) != np.count_nonzero(coded):
            raise BatchError(f"{len(arrays[0])} codebook rows sent, the forms name {coded.sum()}")
        rows = decode_codebook(*arrays, codebook, width)
        if coded.all():
            return rows.reshape(batch.items, batch.window, *shape)
        out[coded] = rows
    elif batch.mask or batch.codes or batch.escapes:
        raise BatchError("codebook bytes in a batch without codebook rows")
    _decode_blocks(batch, forms, out)
    return out.reshape(batch.items, batch.window, *shape)


def _decode_blocks(batch: CodedBatch, forms: np.ndarray, out: np.ndarray) -> None:
    """The lz4 and raw rows into ``out`` (rows, width)."""
    row_bytes = out.shape[1] * out.itemsize
    bad = (forms != CODEBOOK) & (forms != LZ4) & (forms != RAW)
    if bad.any():
        raise BatchError(f"unknown row form {int(forms[bad][0])}")
    lz4_rows = forms == LZ4
    if len(batch.sizes) != 4 * np.count_nonzero(lz4_rows):
        raise BatchError(f"{len(batch.sizes) // 4} lz4 sizes for {lz4_rows.sum()} lz4 rows")
    sizes = np.full(len(forms), row_bytes, np.int64)
    sizes[lz4_rows] = np.frombuffer(batch.sizes, "<u4")
    sizes[forms == CODEBOOK] = 0
    if sizes.max(initial=0) > worst_row_bytes(row_bytes) or sizes.sum() != len(batch.data):
        raise BatchError(f"row sizes add up to {sizes.sum()}, {len(batch.data)} bytes came")
    if (forms == RAW).all():  # one copy
        out[:] = np.frombuffer(batch.data, out.dtype).reshape(out.shape)
        return
    starts, sizes, kinds = (np.cumsum(sizes) - sizes).tolist(), sizes.tolist(), forms.tolist()
    data, flat = memoryview(batch.data), out.view(np.uint8)
    for row in np.flatnonzero(forms != CODEBOOK).tolist():
        block = data[starts[row] : starts[row] + sizes[row]]
        if kinds[row] == LZ4:
            try:
                block = lz4.block.decompress(block, uncompressed_size=row_bytes)
            except lz4.block.LZ4BlockError as error:
                raise BatchError(f"row {row}: not an lz4 block of one row ({error})") from None
            if len(block) != row_bytes:
                raise BatchError(f"row {row}: decompressed to {len(block)} bytes, not {row_bytes}")
        flat[row] = np.frombuffer(block, np.uint8)
