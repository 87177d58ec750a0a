"""The trees behind the prioritized and heap selectors. Setting a slot recomputes each of its
ancestors from its children, so no rounding error builds up; a batch of B slots is set, or
drawn, in O(B log n) steps of compiled code that let go of the GIL.

The heaps' ExtremeTree is binary, in one array (node 1 the root, node n's children 2n and
2n + 1, slot s the leaf leaves + s). The SumTree has FANOUT children per node, its levels one
after another in one array (the slots' weights first, the total last): 1 + 1/15 weights'
worth of memory per slot, where a binary tree over a power of two of leaves takes 2 to 4.
"""

import numba
import numpy as np


def _leaves(capacity: int) -> int:
    return 1 << max(0, (capacity - 1).bit_length())


FANOUT = 16  # a SumTree node's children: 16 weights are two cache lines


@numba.njit(nogil=True, cache=True)
def _set_sums(tree, starts, slots, weights) -> None:  # pragma: no cover (compiled)
    for i in range(len(slots)):
        node = slots[i]
        tree[node] = weights[i]
        for level in range(1, len(starts) - 1):
            below, end = starts[level - 1], starts[level]
            first = below + (node // FANOUT) * FANOUT  # the first sibling, in the array
            total = 0.0
            for child in range(first, min(first + FANOUT, end)):
                total += tree[child]
            node //= FANOUT
            tree[starts[level] + node] = total


@numba.njit(nogil=True, cache=True)
def _draw(tree, starts, uniforms, out) -> None:  # pragma: no cover (compiled)
    top = len(starts) - 2  # the root's level: one node, the total
    for i in range(len(uniforms)):
        target = uniforms[i] * tree[starts[top]]
        node = 0
        for level in range(top - 1, -1, -1):
            first = starts[level] + node * FANOUT
            last = min(first + FANOUT, starts[level + 1])
            picked = -1
            for child in range(first, last):
                weight = tree[child]
                if weight > 0:
                    picked = child  # rounding that runs past the end keeps the last weighed
                    if target < weight:
                        break
                    target -= weight
            node = picked - starts[level]
        out[i] = node


@numba.njit(nogil=True, cache=True)
def _set_extremes(best, keys, ticks, leaves, slots) -> None:  # pragma: no cover (compiled)
    for i in range(len(slots)):
        node = (leaves + slots[i]) >> 1
        while node >= 1:
            left, right = best[2 * node], best[2 * node + 1]
            if keys[right] < keys[left] or (
                keys[right] == keys[left] and ticks[right] < ticks[left]
            ):
                best[node] = right
            else:
                best[node] = left
            node >>= 1


class SumTree:
    """Non-negative weights of slots 0 .. capacity - 1; draws slots in proportion to them."""

    def __init__(self, capacity: int):
        sizes = [max(1, capacity)]
        while sizes[-1] > 1:
            sizes.append(-(-sizes[-1] // FANOUT))
        # where each level begins in the array (the slots' weights at 0), and its end
        self.starts = np.cumsum([0, *sizes]).astype(np.int64)
        self.tree = np.zeros(int(self.starts[-1]))
        self.set([], [])  # compiled (or loaded from numba's cache) now, not at the first call
        self.draw(np.zeros(0))

    @property
    def total(self) -> float:
        return float(self.tree[self.starts[-2]])

    def weights(self, slots: np.ndarray) -> np.ndarray:
        return self.tree[slots]

    def set(self, slots, weights) -> None:
        slots = np.ascontiguousarray(slots, dtype=np.int64)
        weights = np.broadcast_to(np.asarray(weights, dtype=np.float64), slots.shape)
        _set_sums(self.tree, self.starts, slots, np.ascontiguousarray(weights))

    def draw(self, uniforms: np.ndarray) -> np.ndarray:
        """The slots that ``uniforms`` (each in [0, 1)) pick, a slot of weight w with
        probability w / total; the total must be > 0."""
        out = np.empty(len(uniforms), dtype=np.int64)
        _draw(self.tree, self.starts, np.ascontiguousarray(uniforms, dtype=np.float64), out)
        return out


class ExtremeTree:
    """The slot of the smallest key (ties: the smallest tick); an empty slot's key is +inf."""

    def __init__(self, capacity: int):
        self.leaves = _leaves(capacity)
        self.keys = np.full(self.leaves, np.inf)
        self.ticks = np.zeros(self.leaves, dtype=np.int64)
        self.best = np.zeros(2 * self.leaves, dtype=np.int64)  # node -> its subtree's slot
        self.best[self.leaves :] = np.arange(self.leaves)
        for node in range(self.leaves - 1, 0, -1):  # all +inf: the leftmost slot
            self.best[node] = self.best[2 * node]
        self.set([], [], [])  # compiled (or loaded from numba's cache) now

    def top(self) -> int | None:
        slot = int(self.best[1])
        return None if self.keys[slot] == np.inf else slot

    def set(self, slots, keys, ticks) -> None:
        slots = np.ascontiguousarray(slots, dtype=np.int64)
        self.keys[slots], self.ticks[slots] = keys, ticks
        _set_extremes(self.best, self.keys, self.ticks, self.leaves, slots)
