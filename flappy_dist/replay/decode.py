"""Coded rows (``replay/codebook.py``) back to values, with torch, on the learner's device.

Torch ops (and numpy's nonzero) let go of the GIL, so a sampler thread decoding does not stop
the train step in the main thread. Kept apart from the codebook so that the server and the
``stats`` command never import torch.
"""

import numpy as np
import torch

from flappy_dist.replay.codebook import ESCAPE

BIT_ORDER = np.arange(7, -1, -1, dtype=np.uint8)  # np.packbits' order: the first bit is the MSB


def decode(
    mask: np.ndarray,
    codes: torch.Tensor,
    escapes: torch.Tensor,
    codebook: torch.Tensor,
    width: int,
) -> torch.Tensor:
    """The (rows, width) values of coded rows on the codebook's device: ``mask`` (rows, mask
    bytes) uint8 on the host, ``codes`` uint16, ``escapes`` the escaped values, ``codebook``
    ESCAPE + 1 values in code order (entry ESCAPE unused)."""
    device = codebook.device
    if device.type == "cpu":  # numpy finds the positions 5x faster than torch here
        bits = np.unpackbits(mask, axis=1, count=width)
        positions = torch.from_numpy(np.flatnonzero(bits))
    else:
        mask = to_device(mask, np.dtype(np.uint8), device).view(len(mask), -1)
        shifts = torch.from_numpy(BIT_ORDER).to(device)
        bits = ((mask.unsqueeze(-1) >> shifts) & 1).flatten(1)[:, :width]
        positions = bits.flatten().nonzero().squeeze(1)
    codes = codes.int()
    values = codebook.index_select(0, codes)
    if escapes.numel():
        values.masked_scatter_(codes == ESCAPE, escapes)
    rows = torch.full((len(mask) * width,), codebook[0].item(), dtype=codebook.dtype, device=device)
    return rows.index_copy_(0, positions, values).view(len(mask), width)


def torch_dtype(dtype: np.dtype) -> torch.dtype:
    return torch.from_numpy(np.empty(0, dtype)).dtype


def to_device(data, dtype: np.dtype, device: torch.device) -> torch.Tensor:
    """A tensor of the bytes ``data`` as ``dtype`` on ``device``, in one copy (into pinned
    memory, then a non-blocking copy, for CUDA)."""
    source = np.frombuffer(data, np.uint8)
    if not len(source):
        return torch.empty(0, dtype=torch_dtype(dtype), device=device)
    if device.type != "cuda":
        return torch.from_numpy(source.copy()).view(torch_dtype(dtype))
    pinned = torch.empty(len(source), dtype=torch.uint8, pin_memory=True)
    pinned.numpy()[:] = source
    return pinned.to(device, non_blocking=True).view(torch_dtype(dtype))


def codebook_tensor(values: np.ndarray, device: torch.device) -> torch.Tensor:
    """A codebook's values padded to ESCAPE + 1 entries, so that any code indexes it."""
    padded = np.zeros(ESCAPE + 1, values.dtype)
    padded[: len(values)] = values
    return torch.from_numpy(padded).to(device)


def decode_windows(batch, codebook: torch.Tensor, dtype, shape, device) -> torch.Tensor:
    """A sampled batch's (batch, stack + 1, *shape) windows (``batch``: a CodedBatch) on
    ``device``."""
    width = int(np.prod(shape, dtype=np.int64))
    rows = decode(
        np.frombuffer(batch.mask, np.uint8).reshape(batch.rows, -1),
        to_device(batch.codes, np.dtype("<u2"), device),
        to_device(batch.escapes, np.dtype(dtype), device),
        codebook,
        width,
    )
    window = torch.from_numpy(np.ascontiguousarray(batch.window, np.int64)).to(device)
    return rows.index_select(0, window.flatten()).view(*window.shape, *shape)
