"""A table's items read back and decoded in this process: what tests and the checkpoint audit
look at. The server never decodes (it sends coded rows)."""

import hashlib

import numpy as np

from flappy_dist.replay.server.table import Table
from flappy_dist.replay.spec import MASK
from flappy_dist.replay.storage.decode import decode_rows, decode_sequence, padded
from flappy_dist.replay.storage.parts import CodedBatch


def windows(table: Table, batch: CodedBatch) -> np.ndarray:
    """A batch's rows decoded: (batch, stack + horizon, *shape); a sequence table's coded
    field, (batch, length, *shape); (batch, 0) without either."""
    sig = table.signature
    if sig.coded is None:
        return np.zeros((batch.items, 0))
    field, codebook = sig.field(sig.coded), padded(table.codebook.values())
    if sig.sequence is not None:
        return decode_sequence(batch, batch.fields[MASK], codebook, field.dtype, field.shape)
    return decode_rows(batch, codebook, field.dtype, field.shape)


def stack(table: Table, batch: CodedBatch) -> dict[str, np.ndarray]:
    """A batch decoded: ``stacked`` (the window ending at t) and ``next_<stacked>`` (the one
    ending at t + horizon), each (batch, stack, *shape), the other fields (batch, *shape), or
    (batch, horizon, *shape) when horizon > 1; a sequence table's fields (batch, length, ...)."""
    sig = table.signature
    if sig.coded is None:
        return dict(batch.fields)
    frames = windows(table, batch)
    if sig.sequence is not None:
        return {**batch.fields, sig.coded: frames}
    return {
        sig.stacked: frames[:, : sig.stack],
        f"next_{sig.stacked}": frames[:, sig.horizon :],
        **batch.fields,
    }


def sample(table: Table, batch_size: int, timeout: float = 10.0) -> dict[str, np.ndarray]:
    """``batch_size`` items drawn by the table's sampler, as arrays (see ``stack``): waits for
    the rate limiter up to ``timeout`` s."""
    return stack(table, table.assemble(table.draw(batch_size, timeout)))


def digests(table: Table, batch: int = 4096) -> list[tuple[int, int, bytes]]:
    """(episode id, step t, digest of what a sample of it holds) for every live item, oldest
    first: what a checkpoint audit compares. The digest covers the item's rows (``windows``)
    and its signature's other fields."""
    found = []
    for keys, draw in table.live_items(batch):
        coded = table.assemble(draw)
        frames = windows(table, coded)
        for i, (episode, t) in enumerate(keys):
            digest = hashlib.blake2b(frames[i].tobytes(), digest_size=16)
            for name in sorted(coded.fields):
                digest.update(coded.fields[name][i].tobytes())
            found.append((episode, t, digest.digest()))
    return found
