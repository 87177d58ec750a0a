"""The trees behind the prioritized and heap selectors: complete binary trees in one array
(node 1 the root, node n's children 2n and 2n + 1, slot s the leaf leaves + s). Setting a slot
recomputes each of its ancestors from its two children, so no rounding error builds up; a
batch of B slots is set, or drawn, in O(B log n) steps of compiled code that let go of the GIL.
"""

import numba
import numpy as np


def _leaves(capacity: int) -> int:
    return 1 << max(0, (capacity - 1).bit_length())


@numba.njit(nogil=True, cache=True)
def _set_sums(tree, leaves, slots, weights) -> None:  # pragma: no cover (compiled)
    for i in range(len(slots)):
        node = leaves + slots[i]
        tree[node] = weights[i]
        node >>= 1
        while node >= 1:
            tree[node] = tree[2 * node] + tree[2 * node + 1]
            node >>= 1


@numba.njit(nogil=True, cache=True)
def _draw(tree, leaves, uniforms, out) -> None:  # pragma: no cover (compiled)
    for i in range(len(uniforms)):
        target = uniforms[i] * tree[1]
        node = 1
        while node < leaves:
            left = 2 * node
            # right when the target lies past the left sum and the right holds any weight
            # (rounding then cannot end on a slot of weight 0)
            if target >= tree[left] and tree[left + 1] > 0:
                target -= tree[left]
                node = left + 1
            else:
                node = left
        out[i] = node - leaves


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
        self.leaves = _leaves(capacity)
        self.tree = np.zeros(2 * self.leaves)  # tree[1]: the total; tree[leaves + s]: slot s
        self.set([], [])  # compiled (or loaded from numba's cache) now, not at the first call
        self.draw(np.zeros(0))

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def weights(self, slots: np.ndarray) -> np.ndarray:
        return self.tree[self.leaves + slots]

    def set(self, slots, weights) -> None:
        slots = np.ascontiguousarray(slots, dtype=np.int64)
        weights = np.broadcast_to(np.asarray(weights, dtype=np.float64), slots.shape)
        _set_sums(self.tree, self.leaves, slots, np.ascontiguousarray(weights))

    def draw(self, uniforms: np.ndarray) -> np.ndarray:
        """The slots that ``uniforms`` (each in [0, 1)) pick, a slot of weight w with
        probability w / total; the total must be > 0."""
        out = np.empty(len(uniforms), dtype=np.int64)
        _draw(self.tree, self.leaves, np.ascontiguousarray(uniforms, dtype=np.float64), out)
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
