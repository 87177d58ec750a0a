"""Coded rows (``replay/codebook.py``) back to values, on the learner's device.

On the CPU one compiled pass (numba, ``nogil``) walks each row's mask and codes: 1.1 ms for a
batch of 256 items of 17 LIDAR rows where numpy and torch took five passes and 3.7 ms, and it
lets go of the GIL, so a sampler thread decoding does not stop the train step in the main
thread. On a GPU the same decode is a few torch ops on the device, after the coded bytes went
there through pinned memory. Kept apart from the codebook so that the server and the ``stats``
command import neither numba nor torch.
"""

import numba
import numpy as np
import torch

from flappy_dist.replay.codebook import ESCAPE

BIT_ORDER = np.arange(7, -1, -1, dtype=np.uint8)  # np.packbits' order: the first bit is the MSB


@numba.njit(nogil=True, cache=True)
def _decode_rows(mask, codes, escapes, codebook, out) -> None:  # pragma: no cover (compiled)
    """Fill ``out`` (rows, width) from ``mask`` (rows, mask bytes), codes and escapes."""
    fill = codebook[0]
    code = escaped = 0
    rows, width = out.shape
    for r in range(rows):
        for j in range(width):
            if (mask[r, j >> 3] >> (7 - (j & 7))) & 1:
                c = codes[code]
                code += 1
                if c == ESCAPE:
                    out[r, j] = escapes[escaped]
                    escaped += 1
                else:
                    out[r, j] = codebook[c]
            else:
                out[r, j] = fill


def decode(
    mask: np.ndarray,
    codes: np.ndarray,
    escapes: np.ndarray,
    codebook: torch.Tensor,
    width: int,
) -> torch.Tensor:
    """The (rows, width) values of coded rows on the codebook's device: ``mask`` (rows, mask
    bytes) uint8, ``codes`` uint16 and ``escapes`` (the escaped values) on the host,
    ``codebook`` ESCAPE + 1 values in code order (entry ESCAPE unused)."""
    device = codebook.device
    if device.type == "cpu":
        out = torch.empty((len(mask), width), dtype=codebook.dtype)
        _decode_rows(mask, codes, escapes, codebook.numpy(), out.numpy())
        return out
    arrays = (to_device(a, device) for a in (mask, codes, escapes))
    return decode_with_torch(*arrays, codebook, width)


def decode_with_torch(mask, codes, escapes, codebook, width: int) -> torch.Tensor:
    """``decode`` with torch ops on the tensors' device (a GPU's)."""
    bits = (mask.unsqueeze(-1) >> torch.from_numpy(BIT_ORDER).to(mask.device)) & 1
    differs = bits.flatten(1)[:, :width].bool()
    codes = codes.int()
    values = codebook.index_select(0, codes)
    if escapes.numel():
        values.masked_scatter_(codes == ESCAPE, escapes)
    rows = torch.full(differs.shape, codebook[0].item(), dtype=codebook.dtype, device=mask.device)
    return rows.masked_scatter_(differs, values)


def to_device(array: np.ndarray, device: torch.device) -> torch.Tensor:
    """``array`` on ``device``; for CUDA, into pinned memory, then a non-blocking copy."""
    if device.type != "cuda":
        return torch.from_numpy(array.copy()).to(device)
    pinned = torch.empty(array.shape, dtype=torch_dtype(array.dtype), pin_memory=True)
    pinned.numpy()[...] = array
    return pinned.to(device, non_blocking=True)


def torch_dtype(dtype: np.dtype) -> torch.dtype:
    return torch.from_numpy(np.empty(0, dtype)).dtype


def codebook_tensor(values: np.ndarray, device: torch.device) -> torch.Tensor:
    """A codebook's values padded to ESCAPE + 1 entries, so that any code indexes it."""
    padded = np.zeros(ESCAPE + 1, values.dtype)
    padded[: len(values)] = values
    return torch.from_numpy(padded).to(device)


def decode_windows(batch, codebook: torch.Tensor, dtype, shape) -> torch.Tensor:
    """A sampled batch's (items, window, *shape) values (``batch``: a CodedBatch) on the
    codebook's device."""
    rows = decode(
        np.frombuffer(batch.mask, np.uint8).reshape(batch.items * batch.window, -1),
        np.frombuffer(batch.codes, "<u2"),
        np.frombuffer(batch.escapes, dtype),
        codebook,
        int(np.prod(shape, dtype=np.int64)),
    )
    return rows.view(batch.items, batch.window, *shape)
