"""Sampled batches as torch tensors on a device: what ``Sampler(device=...)`` hands a torch
learner. On the CPU the numpy decode's arrays become tensors without a copy; on a GPU the
coded bytes go there through pinned memory, without blocking, and are decoded with torch ops.
The only replay module that imports torch (a core install has none)."""

import numpy as np
import torch

from flappy_dist.replay.storage.codebook import ESCAPE
from flappy_dist.replay.storage.decode import coded_arrays

BIT_ORDER = np.arange(7, -1, -1, dtype=np.uint8)  # np.packbits' order: the first bit is the MSB


def to_device(array: np.ndarray, device: torch.device) -> torch.Tensor:
    """``array`` on ``device``: on the CPU without a copy where it is writable; for CUDA,
    into pinned memory, then a non-blocking copy."""
    if device.type == "cpu":
        return torch.from_numpy(array if array.flags.writeable else array.copy())
    if device.type != "cuda":
        return torch.from_numpy(array.copy()).to(device)
    pinned = torch.empty(array.shape, dtype=torch_dtype(array.dtype), pin_memory=True)
    pinned.numpy()[...] = array
    return pinned.to(device, non_blocking=True)


def torch_dtype(dtype: np.dtype) -> torch.dtype:
    return torch.from_numpy(np.empty(0, dtype)).dtype


def decode_with_torch(mask, codes, escapes, codebook, width: int) -> torch.Tensor:
    """``decode.decode_codebook`` with torch ops on the tensors' device (a GPU's); ``codebook``
    padded."""
    bits = (mask.unsqueeze(-1) >> torch.from_numpy(BIT_ORDER).to(mask.device)) & 1
    differs = bits.flatten(1)[:, :width].bool()
    codes = codes.int()
    values = codebook.index_select(0, codes)
    if escapes.numel():
        values.masked_scatter_(codes == ESCAPE, escapes)
    rows = torch.full(differs.shape, codebook[0].item(), dtype=codebook.dtype, device=mask.device)
    return rows.masked_scatter_(differs, values)


def decode_windows(batch, codebook: torch.Tensor, dtype, shape) -> torch.Tensor:
    """``decode.decode_rows`` of a batch of codebook rows only, on the codebook's device."""
    width = int(np.prod(shape, dtype=np.int64))
    coded = coded_arrays(batch.mask, batch.codes, batch.escapes, dtype, width)
    rows = decode_with_torch(*(to_device(a, codebook.device) for a in coded), codebook, width)
    return rows.view(batch.items, batch.window, *shape)
