"""A table's items, in the slots of a ring in insertion order.

Each slot holds one item's episode, step t, key (rising along the ring: a dead slot keeps
its key, so a key is found by binary search), times sampled, its other fields (those a batch
gathers in one go) and its priority (``Priorities``). An item deleted out of insertion order
(by a remover other than fifo, for max_times_sampled, by key) leaves a dead slot; the ring is
compacted when it fills.

While the keys follow each other along the ring (a fifo table's always do) they are not
stored: the slot i places after the head holds key ``first_key + i``. Once they are about to
get gaps (a compaction, the newest slots leaving) they are written into ``key``; so a fifo
table's items cost no 8 bytes each for them.
"""

import numpy as np

from flappy_dist.replay.server.selectors import Priorities
from flappy_dist.replay.spec import Signature


class Ring:
    def __init__(self, capacity: int, signature: Signature, priorities: Priorities, count_samples):
        self.episode = np.empty(capacity, dtype=object)
        self.step = np.zeros(capacity, dtype=np.int32)
        self.key = np.zeros(capacity, dtype=np.int64)  # written once first_key is None
        self.first_key: int | None = 0  # the head slot's key while keys follow each other
        self.times_sampled = np.zeros(capacity, dtype=np.int32)
        self.count_samples = count_samples  # else times_sampled is never touched: no pages
        horizon = signature.horizon
        self._zero_fields = horizon > 1  # steps past an episode's end stay zero
        self.fields = {  # each item's other fields at its steps t .. t + horizon - 1
            f.name: np.zeros((capacity, *([horizon] if horizon > 1 else []), *f.shape), f.dtype)
            for f in signature.fields
            if f.name != signature.stacked and signature.sequence is None  # read from chunks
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
        if self.first_key is None:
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
        if self.first_key is not None:
            self.first_key += 1

    def oldest(self) -> int:
        """The position of the oldest live item (the dead slots before it leave the ring)."""
        while not self.alive[self.head]:
            self.drop_head()
        return self.head

    def newest(self) -> int:
        """The position of the newest live item (the dead slots after it leave the ring)."""
        while not self.alive[(self.head + self.slots - 1) % self.capacity]:
            self._write_keys()  # the keys of later slots will not follow this one's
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

    def keys_at(self, positions: np.ndarray) -> np.ndarray:
        """The keys of the slots at ``positions`` (a new array)."""
        if self.first_key is None:
            return self.key[positions]
        return self.first_key + (np.asarray(positions, dtype=np.int64) - self.head) % self.capacity

    def positions_of(self, keys: np.ndarray) -> np.ndarray:
        """The position of each key's live item, -1 where none; each of the ring's two runs is
        searched in O(log n)."""
        if self.first_key is not None:
            offsets = np.asarray(keys, dtype=np.int64) - self.first_key
            held = (offsets >= 0) & (offsets < self.slots)
            found = np.where(held, (self.head + offsets) % self.capacity, -1)
            found[held] = np.where(self.alive[found[held]], found[held], -1)
            return found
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
        self._write_keys()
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
        self.first_key = self.next_key
        self.priorities.reset()

    def restore_keys(self, keys: np.ndarray, next_key: int) -> None:
        """The keys (rising) of the slots filled from the head on (a restored table's), and
        the key the next item gets."""
        count, self.next_key = len(keys), next_key
        if count == 0 or (keys[0] == next_key - count and keys[-1] == next_key - 1):
            self.first_key = next_key - count  # they follow each other up to next_key
        else:
            self.key[(self.head + np.arange(count)) % self.capacity] = keys
            self.first_key = None

    def _write_keys(self) -> None:
        """The keys into ``key``: they are about to get gaps."""
        if self.first_key is not None:
            positions = (self.head + np.arange(self.slots)) % self.capacity
            self.key[positions] = self.first_key + np.arange(self.slots)
            self.first_key = None
