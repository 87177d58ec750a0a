"""What drawn items read: the pieces of a table's chunks that hold their rows (the stacked
field's windows) or steps (a sequence table's), and a draw (``Draw``) as the batch is built
from it, outside the table's lock (chunks are immutable)."""

import bisect
from dataclasses import dataclass

import numpy as np


def row_pieces(ring, signature, positions: np.ndarray) -> list:
    """The (rows, first row, end row) pieces of chunks that hold the stack + horizon rows
    of the items at ``positions``, in item order (a window that reaches before step 0
    repeats step 0's row, one past an ended episode's last step repeats that step's row)."""
    stack, horizon = signature.stack, signature.horizon
    pieces = []
    append = pieces.append
    for episode, t in zip(
        ring.episode[positions].tolist(), ring.step[positions].tolist(), strict=True
    ):
        lo, end = t - stack + 1, t + horizon + 1  # steps lo .. t + horizon
        if lo < 0:
            pieces.extend([(episode.chunks[0].rows, 0, 1)] * -lo)
            lo = 0
        past_end = end - episode.next_step  # > 0 only for an ended episode's last items
        if past_end > 0:
            end = episode.next_step
        i = bisect.bisect_right(episode.firsts, lo) - 1
        chunk = episode.chunks[i]
        first = chunk.first_step
        if end <= first + chunk.steps:  # the whole window in one chunk: most items
            append((chunk.rows, lo - first, end - first))
        else:
            for chunk in episode.chunks[i : bisect.bisect_right(episode.firsts, end - 1)]:
                first = chunk.first_step
                append((chunk.rows, max(lo, first) - first, min(end, chunk.end) - first))
        if past_end > 0:
            last = episode.chunks[-1]
            pieces.extend([(last.rows, last.steps - 1, last.steps)] * past_end)
    return pieces


def sequence_pieces(ring, length: int, positions: np.ndarray) -> tuple[list, np.ndarray]:
    """The (chunk, first row, end row) pieces that hold the steps of the sequences at
    ``positions``, in order (None for the zeros after an ended episode's last step), and
    each sequence's ``mask`` (items, length): true at the episode's steps."""
    pieces = []
    append = pieces.append
    ends = np.empty(len(positions), np.int64)
    for i, (episode, t) in enumerate(
        zip(ring.episode[positions], ring.step[positions].tolist(), strict=True)
    ):
        end = min(t + length, episode.next_step)
        ends[i] = end - t
        chunks = episode.chunks
        for c in episode.chunk_range(t, end - 1):
            chunk = chunks[c]
            first = chunk.first_step
            append((chunk, max(t, first) - first, min(end, chunk.end) - first))
        if end < t + length:
            append((None, 0, t + length - end))
    return pieces, np.arange(length) < ends[:, None]


def sequence_padding(signature) -> dict[str, np.ndarray]:
    """A sequence table's zeros after an episode's end: a sequence's length of each raw field
    (not the coded one: its rows are the real steps'); none for other tables."""
    if signature.sequence is None:
        return {}
    length = signature.sequence.length
    return {
        f.name: np.zeros((length, *f.shape), f.dtype)
        for f in signature.fields
        if f.name != signature.coded
    }


def sequence_views(draw: "Draw", padding: dict[str, np.ndarray]) -> dict[str, list[memoryview]]:
    """A sequence table's drawn sequences: the bytes of each field of ``padding`` (the raw
    ones), (items, length, ...) once joined, as memoryviews into the chunks (``padding``'s
    zeros after an episode's end), in order. Nothing is copied here."""
    return {
        name: [
            (zeros[a:b] if chunk is None else chunk.values[name][a:b]).data
            for chunk, a, b in draw.pieces
        ]
        for name, zeros in padding.items()
    }


@dataclass
class Draw:
    """Drawn items: how many, the chunk pieces they read (a sequence table's: of its chunks,
    ``sequence_views``), their fields, and the forms of the chunks the table held then
    (a superset of the pieces')."""

    items: int
    pieces: list
    fields: dict[str, np.ndarray]
    forms: frozenset = frozenset()

    @staticmethod
    def joined(draws: list["Draw"]) -> "Draw":
        fields = {n: np.concatenate([d.fields[n] for d in draws]) for n in draws[0].fields}
        pieces = [p for d in draws for p in d.pieces]
        forms = frozenset().union(*(d.forms for d in draws))
        return Draw(sum(d.items for d in draws), pieces, fields, forms)
