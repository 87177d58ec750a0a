"""Which item a table samples or removes next: Reverb's selectors over the table's item slots.

``uniform``, ``fifo`` and ``lifo`` need nothing but the table's ring of slots in insertion
order; ``prioritized`` (probability p^a / sum p^a, ``priority_exponent`` a; a priority of 0 is
never drawn, unless every priority is 0: then uniformly) keeps a sum tree of the weights, and
``max_heap`` / ``min_heap`` (the item of the largest / smallest priority; of equal ones, the
one whose priority was set first) an extreme tree (trees.py).
"""

import numpy as np


def check_priorities(priorities) -> None:
    """ValueError unless every priority is a finite number >= 0."""
    values = np.asarray(priorities, dtype=np.float64)
    bad = values[~(np.isfinite(values) & (values >= 0))]
    if len(bad):
        raise ValueError(f"priorities must be finite numbers >= 0, got {bad[0]}")


class Priorities:
    """Each slot's priority, and the trees that a table's sampler and remover need: a SumTree
    of p^a for ``prioritized``, an ExtremeTree for each heap. ``max_seen`` is the largest
    priority set so far: the default of an item inserted without one (prioritized DQN's).

    ``values`` is None in a table without trees until a priority other than 1.0 is set:
    until then every item's is 1.0, and a uniform table holds no 8 bytes per item for them.

    ``set`` and ``clear`` take effect at once in ``values``; the trees catch up in one batch
    when next read (``flush``), or once FLUSH_AT slots wait: a chunk's items, and the items
    they push out, cost one pass. (The slots that wait go in one preallocated array: a dict
    of them cost half of a MutatePriorities request's time, and a dict or a list of arrays,
    one per inserted item, ~50-180 bytes per item of a table filled without sampling.) A pass
    takes at most FLUSH_AT slots: its temporaries then stay small enough for the allocator to
    reuse (at 65,536 the server kept ~4 MB of them: 39 bytes per item of a 115k-item table).
    """

    FLUSH_AT = 1 << 12

    def __init__(self, capacity: int, kinds: set[str], exponent: float):
        self.capacity = capacity
        self.exponent = exponent
        self.max_seen = 1.0
        heaps = [kind for kind in ("max_heap", "min_heap") if kind in kinds]
        self.sum, self.heaps = None, {}
        if "prioritized" in kinds or heaps:  # only tables with a tree hold one
            from flappy_dist.replay.server.trees import ExtremeTree, SumTree

            self.sum = SumTree(capacity) if "prioritized" in kinds else None
            self.heaps = {kind: ExtremeTree(capacity) for kind in heaps}
        # when each slot's priority was set: a heap's ties go to the earliest
        self.ticks = np.zeros(capacity if self.heaps else 0, dtype=np.int64)
        self._tick = 0
        trees = self.sum is not None or bool(self.heaps)
        self.values = np.zeros(capacity) if trees else None
        # which slots hold an item, for the heaps (an empty slot's priority is 0, as a live
        # one's may be; the sum tree weighs both 0)
        self._live = np.zeros(capacity if self.heaps else 0, dtype=bool)
        # slots set or cleared since the trees' last flush: _dirty[:_dirty_count]
        self._dirty = np.zeros(self.FLUSH_AT if trees else 0, dtype=np.int64)
        self._dirty_count = 0

    def set(self, slots, priorities) -> None:
        """Give ``slots`` their priorities: an insert or an update."""
        slots = np.asarray(slots, dtype=np.int64).reshape(-1)
        priorities = np.asarray(priorities, dtype=np.float64).reshape(-1)
        if self.values is None:
            if (priorities == 1.0).all():
                return  # what they hold already
            self.values = np.ones(self.capacity)
        self.values[slots] = priorities
        if self.heaps:
            self.ticks[slots] = np.arange(self._tick, self._tick + len(slots))
            self._tick += len(slots)
        if len(priorities):
            self.max_seen = max(self.max_seen, float(priorities.max()))
        self._changed(slots, True)

    def clear(self, slots) -> None:
        """Empty ``slots``: their items were deleted."""
        slots = np.asarray(slots, dtype=np.int64).reshape(-1)
        if self.values is not None:
            self.values[slots] = 0
        self._changed(slots, False)

    def _changed(self, slots: np.ndarray, live: bool) -> None:
        if self.sum is None and not self.heaps:
            return
        if self.heaps:
            self._live[slots] = live
        if self._dirty_count + len(slots) > len(self._dirty):
            self.flush()
        if len(slots) > len(self._dirty):  # more than the array holds: to the trees at once
            slots = np.unique(slots)
            for start in range(0, len(slots), self.FLUSH_AT):
                self._update_trees(slots[start : start + self.FLUSH_AT])
        else:
            self._dirty[self._dirty_count : self._dirty_count + len(slots)] = slots
            self._dirty_count += len(slots)

    def flush(self) -> None:
        """Bring the trees up to date with ``values``."""
        if self._dirty_count:
            slots = np.unique(self._dirty[: self._dirty_count])
            self._dirty_count = 0
            self._update_trees(slots)

    def _update_trees(self, slots: np.ndarray) -> None:
        priorities = self.values[slots]
        if self.sum is not None:
            self.sum.set(slots, np.where(priorities == 0, 0.0, np.power(priorities, self.exponent)))
        live = self._live[slots] if self.heaps else None
        for kind, tree in self.heaps.items():
            keys = np.where(live, -priorities if kind == "max_heap" else priorities, np.inf)
            tree.set(slots, keys, self.ticks[slots])

    def draw(self, count: int, rng: np.random.Generator):
        """(slots, probabilities) of ``count`` prioritized draws; None if every weight is 0.
        p^a counts 0 for a priority of 0 whatever a (Reverb's rule: 0 is never drawn)."""
        self.flush()
        total = self.sum.total
        if total <= 0:
            return None
        slots = self.sum.draw(rng.random(count))
        return slots, self.sum.weights(slots) / total

    def top(self, kind: str) -> int | None:
        """The slot a heap gives: the largest priority (max_heap) or smallest (min_heap)."""
        self.flush()
        return self.heaps[kind].top()

    def summary(self, slots: np.ndarray) -> tuple[float, float, float]:
        """(min, mean, max) priority of ``slots``; zeros for none."""
        if not len(slots):
            return 0.0, 0.0, 0.0
        values = self.of(slots)
        return float(values.min()), float(values.mean()), float(values.max())

    def of(self, slots: np.ndarray) -> np.ndarray:
        """The priorities of ``slots`` (a new array)."""
        return np.ones(len(slots)) if self.values is None else self.values[slots]

    def compact(self, live: np.ndarray) -> None:
        """The items of slots ``live`` move to slots 0 .. len(live) - 1, in order."""
        priorities, ticks = self.of(live), self.saved_ticks(live)
        self.clear(live)
        self.restore(np.arange(len(live)), priorities, ticks)

    def restore(self, slots: np.ndarray, priorities: np.ndarray, ticks: np.ndarray) -> None:
        """Set ``slots`` as saved: their priorities and when they were set (heap ties)."""
        tick = self._tick
        self.set(slots, priorities)
        if self.heaps:
            self.ticks[slots] = ticks
            self._tick = max(tick, int(ticks.max()) + 1 if len(ticks) else 0)

    def saved_ticks(self, slots: np.ndarray) -> np.ndarray:
        """What ``restore`` needs besides the priorities (zeros without a heap)."""
        return self.ticks[slots].copy() if self.heaps else np.zeros(len(slots), np.int64)

    def reset(self) -> None:
        self.clear(np.arange(self.capacity))
        self.flush()
        self.max_seen, self._tick = 1.0, 0
