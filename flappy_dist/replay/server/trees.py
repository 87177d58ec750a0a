"""The trees behind the prioritized and heap selectors. Setting a slot recomputes each of its
ancestors from its children, so no rounding error builds up; a batch of B slots is set, or
drawn, in O(log n) vectorized numpy passes over the batch, or, where numba is installed (the
extras fast and train), by the compiled loops of ``trees_compiled.py``: 13x faster, the same
results.

The heaps' ExtremeTree is binary, in one array (node 1 the root, node n's children 2n and
2n + 1, slot s the leaf leaves + s). The SumTree has FANOUT children per node, its levels one
after another in one array (the slots' weights first, the total last): 1 + 1/15 weights'
worth of memory per slot, where a binary tree over a power of two of leaves takes 2 to 4.
"""

import numpy as np

try:
    from flappy_dist.replay.server import trees_compiled
except ModuleNotFoundError:  # no numba: the numpy passes
    trees_compiled = None
COMPILED = trees_compiled is not None


def _leaves(capacity: int) -> int:
    return 1 << max(0, (capacity - 1).bit_length())


FANOUT = 16  # a SumTree node's children: 16 weights are two cache lines
CHILDREN = np.arange(FANOUT)


def _children(tree: np.ndarray, first: np.ndarray, end: int) -> np.ndarray:
    """The (nodes, FANOUT) weights of the children that begin at ``first`` (those past the
    level's ``end`` weigh 0)."""
    at = first[:, None] + CHILDREN
    return np.where(at < end, tree[np.minimum(at, end - 1)], 0.0)


def _set_sums(tree, starts, slots, weights) -> None:
    """Weights of ``slots``, then each ancestor recomputed from its children, level by level."""
    tree[slots] = weights
    nodes = np.unique(slots)
    for level in range(1, len(starts) - 1):
        nodes = np.unique(nodes // FANOUT)
        below = starts[level - 1]
        children = _children(tree, below + nodes * FANOUT, starts[level])
        total = children[:, 0].copy()
        for column in range(1, FANOUT):  # in order, as the compiled loop adds: the same bits
            total += children[:, column]
        tree[starts[level] + nodes] = total


def _draw(tree, starts, uniforms) -> np.ndarray:
    """The slot each uniform picks: down from the root, the child whose share of its parent's
    total holds what is left of the target (rounding that runs past the end keeps the last
    child that weighs anything)."""
    top = len(starts) - 2  # the root's level: one node, the total
    target = uniforms * tree[starts[top]]
    node = np.zeros(len(uniforms), np.int64)
    for level in range(top - 1, -1, -1):
        weights = _children(tree, starts[level] + node * FANOUT, starts[level + 1])
        before = np.cumsum(weights, axis=1)
        picked = (before <= target[:, None]).sum(1)
        last = FANOUT - 1 - np.argmax(weights[:, ::-1] > 0, axis=1)
        picked = np.minimum(picked, last)
        target = target - np.take_along_axis(before - weights, picked[:, None], 1)[:, 0]
        node = node * FANOUT + picked
    return node


def _set_extremes(best, keys, ticks, leaves, slots) -> None:
    """Each ancestor of ``slots`` picks the better of its children's slots, level by level."""
    nodes = np.unique((leaves + slots) >> 1)
    while len(nodes) and nodes[-1] >= 1:
        nodes = nodes[nodes >= 1]
        left, right = best[2 * nodes], best[2 * nodes + 1]
        right_wins = (keys[right] < keys[left]) | (
            (keys[right] == keys[left]) & (ticks[right] < ticks[left])
        )
        best[nodes] = np.where(right_wins, right, left)
        nodes = np.unique(nodes >> 1)


class SumTree:
    """Non-negative weights of slots 0 .. capacity - 1; draws slots in proportion to them."""

    def __init__(self, capacity: int, compiled: bool = COMPILED):
        sizes = [max(1, capacity)]
        while sizes[-1] > 1:
            sizes.append(-(-sizes[-1] // FANOUT))
        # where each level begins in the array (the slots' weights at 0), and its end
        self.starts = np.cumsum([0, *sizes]).astype(np.int64)
        self.tree = np.zeros(int(self.starts[-1]))
        self.compiled = compiled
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
        weights = np.ascontiguousarray(weights)
        (trees_compiled._set_sums if self.compiled else _set_sums)(
            self.tree, self.starts, slots, weights
        )

    def draw(self, uniforms: np.ndarray) -> np.ndarray:
        """The slots that ``uniforms`` (each in [0, 1)) pick, a slot of weight w with
        probability w / total; the total must be > 0."""
        uniforms = np.ascontiguousarray(uniforms, dtype=np.float64)
        if not self.compiled:
            return _draw(self.tree, self.starts, uniforms)
        out = np.empty(len(uniforms), dtype=np.int64)
        trees_compiled._draw(self.tree, self.starts, uniforms, out)
        return out


class ExtremeTree:
    """The slot of the smallest key (ties: the smallest tick); an empty slot's key is +inf."""

    def __init__(self, capacity: int, compiled: bool = COMPILED):
        self.leaves = _leaves(capacity)
        self.compiled = compiled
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
        (trees_compiled._set_extremes if self.compiled else _set_extremes)(
            self.best, self.keys, self.ticks, self.leaves, slots
        )
