"""What a table holds of an episode: its chunks of steps, in order, and how far its steps and
items have come (table.py stores and frees them)."""

import bisect
from dataclasses import dataclass, field

import numpy as np

from flappy_dist.replay.storage.forms import Rows


@dataclass(eq=False, slots=True)
class Chunk:
    """Steps first_step.. of one episode: the stacked field's rows in their form, the small per-step
    fields as they are (a few bytes a step) until every item of its steps was created (items
    keep their own copy): then None."""

    first_step: int
    steps: int
    rows: Rows
    values: dict[str, np.ndarray] | None
    refs: int = 0  # items that read this chunk

    @property
    def end(self) -> int:  # one past the last step
        return self.first_step + self.steps

    @property
    def nbytes(self) -> int:
        return self.rows.nbytes + sum(v.nbytes for v in (self.values or {}).values())


@dataclass(eq=False)
class StoredEpisode:
    id: int
    chunks: list[Chunk] = field(default_factory=list)
    firsts: list[int] = field(default_factory=list)  # first step of each chunk, for bisect
    next_step: int = 0  # steps stored so far
    next_item: int = 0  # items (transitions) must come in step order, from here on
    ended: bool = False
    abandoned: bool = False  # ended by the server: its writer went away and did not come back

    def chunk_range(self, lo: int, hi: int) -> range:
        """Indices of the chunks that hold steps lo..hi (inclusive)."""
        return range(bisect.bisect_right(self.firsts, lo) - 1, bisect.bisect_right(self.firsts, hi))
