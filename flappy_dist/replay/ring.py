"""A table's items, in the slots of a ring in insertion order.

Each slot holds one item's episode, step t, key (rising along the ring: a dead slot keeps
its key, so a key is found by binary search), times sampled, its other fields (those a batch
gathers in one go) and its priority (``Priorities``). An item deleted out of insertion order
(by a remover other than fifo, for max_times_sampled, by key) leaves a dead slot; the ring is
compacted when it fills.
"""

import numpy as np

from flappy_dist.replay.selectors import Priorities
from flappy_dist.replay.spec import Signature


class Ring:
    def __init__(self, capacity: int, signature: Signature, priorities: Priorities, count_samples):
        self.episode = np.empty(capacity, dtype=object)
        self.step = np.zeros(capacity, dtype=np.int32)
        self.key = np.zeros(capacity, dtype=np.int64)
        self.times_sampled = np.zeros(capacity, dtype=np.int32)
        self.count_samples = count_samples  # else times_sampled is never touched: no pages
        horizon = signature.horizon
        self._zero_fields = horizon > 1  # steps past an episode's end stay zero
        self.fields = {  # each item's other fields at its steps t .. t + horizon - 1
            f.name: np.zeros((capacity, *([horizon] if horizon > 1 else []), *f.shape), f.dtype)
            for f in signature.fields
            if f.name != signature.stacked
        }
        self.alive = np.zeros(capacity, dtype=bool)
        self.priorities = priorities
        self.head = 0  # position of the oldest slot
        self.slots = 0  # slots in use, dead ones included
        self.size = 0  # live items
        self.next_key = 0

    @property
    def capacity(self) -> int:
        return len(self.alive)

    def append(self, episode, steps: np.ndarray, priorities) -> np.ndarray:
        """Slots for items ``steps`` (rising) of ``episode`` (their fields to fill), with
        ``priorities`` (one each, or one for all); returns their positions."""
        count = len(steps)
        if self.slots + count > self.capacity:
            self.compact()
        positions = (self.head + self.slots + np.arange(count)) % self.capacity
        if self._zero_fields:
            for column in self.fields.values():
                column[positions] = 0
        self.episode[positions] = episode
        self.step[positions] = steps
        self.key[positions] = np.arange(self.next_key, self.next_key + count)
        self.next_key += count
        self.priorities.set(positions, np.broadcast_to(priorities, count))
        if self.count_samples:
            self.times_sampled[positions] = 0
        self.alive[positions] = True
        self.slots += count
        self.size += count
        return positions

    def remove(self, position: int) -> tuple[object, int]:
        """Empty a live slot; returns the (episode, t) it held."""
        episode, t = self.episode[position], int(self.step[position])
        self.episode[position] = None
        self.alive[position] = False
        self.size -= 1
        self.priorities.clear(position)
        return episode, t

    def drop_head(self) -> None:
        """The oldest slot, emptied already (``remove``), leaves the ring."""
        self.head = (self.head + 1) % self.capacity
        self.slots -= 1

    def oldest(self) -> int:
        """The position of the oldest live item (the dead slots before it leave the ring)."""
        while not self.alive[self.head]:
            self.drop_head()
        return self.head

    def newest(self) -> int:
        """The position of the newest live item (the dead slots after it leave the ring)."""
        while not self.alive[(self.head + self.slots - 1) % self.capacity]:
            self.slots -= 1
        return (self.head + self.slots - 1) % self.capacity

    def live(self) -> np.ndarray:
        """Positions of the live items, oldest first."""
        positions = (self.head + np.arange(self.slots)) % self.capacity
        return positions if self.size == self.slots else positions[self.alive[positions]]

    def uniform(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """Positions of ``count`` live items drawn uniformly, with replacement."""
        draws = rng.integers(0, self.size, count)
        if self.size == self.slots:  # no dead slots: no need to list the live ones
            return (self.head + draws) % self.capacity
        return self.live()[draws]

    def positions_of(self, keys: np.ndarray) -> np.ndarray:
        """The position of each key's live item, -1 where none; each of the ring's two runs is
        searched in O(log n)."""
        found = np.full(len(keys), -1, dtype=np.int64)
        first = min(self.slots, self.capacity - self.head)
        for start, count in ((self.head, first), (0, self.slots - first)):
            if count == 0 or not len(keys):
                continue
            held = self.key[start : start + count]
            at = np.minimum(np.searchsorted(held, keys), count - 1)
            hit = held[at] == keys
            found[hit] = start + at[hit]
        hit = found >= 0
        found[hit] = np.where(self.alive[found[hit]], found[hit], -1)
        return found

    def compact(self) -> None:
        """Move the live items to the front of the ring, in order."""
        live = self.live()
        self.priorities.compact(live)
        arrays = (self.episode, self.step, self.key, self.times_sampled, self.alive)
        for array in (*arrays, *self.fields.values()):
            array[: len(live)] = array[live]
        self.episode[len(live) :] = None
        self.alive[len(live) :] = False
        self.head, self.slots = 0, len(live)

    def reset(self) -> None:
        """Every slot empty (keys go on rising: none is used twice)."""
        self.episode[:] = None
        self.alive[:] = False
        self.head = self.slots = self.size = 0
        self.priorities.reset()
