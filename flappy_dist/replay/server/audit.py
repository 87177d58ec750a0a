"""What survived a fault: two checkpoints of one server's tables, compared item by item.

An item is known by (episode id, step t) and a digest of what a sample of it holds (its stack
of rows and its fields). Between an earlier checkpoint and a later one of the same tables:

- every item of the earlier one is in the later one with the same digest, but for the oldest
  ones that FIFO deleted meanwhile (no more than the table counts as deleted);
- no item is there twice;
- each table's counters add up: inserts - deletes = size;
- each episode's chunks follow each other step by step, no gap, no overlap (a resent chunk
  stored twice, or one lost, would give a window that joins steps that are no neighbours).

Deletions are taken to be FIFO's: a table with ``max_times_sampled`` deletes sampled items out
of order, and its missing items would count as lost.
"""

import collections
import dataclasses

from flappy_dist.replay.server import checkpoint, readback
from flappy_dist.replay.server.table import Table
from flappy_dist.replay.spec import TableConfig


@dataclasses.dataclass
class TableItems:
    name: str
    items: list[tuple[int, int, bytes]]  # oldest first
    inserts: int
    deletes: int
    broken_episodes: int = 0  # episodes whose chunks leave a gap or overlap


@dataclasses.dataclass
class Finding:
    """What one table's comparison found: all zero but ``kept``/``evicted`` is a pass."""

    table: str
    kept: int  # items of the earlier checkpoint found unchanged
    evicted: int  # oldest items of the earlier checkpoint deleted by FIFO since
    lost: int  # items of the earlier checkpoint missing, though FIFO cannot explain it
    changed: int  # items whose content differs
    duplicated: int  # extra copies of an item in the later checkpoint
    counters_off: int  # |inserts - deletes - size| of the later checkpoint
    broken_episodes: int  # of the later checkpoint: chunks with a gap or an overlap

    @property
    def ok(self) -> bool:
        return not (
            self.lost
            or self.changed
            or self.duplicated
            or self.counters_off
            or self.broken_episodes
        )


def read_items(path, tables: list[TableConfig]) -> dict[str, TableItems]:
    """The items of each table in a checkpoint file, by table name."""
    snapshots, _ = checkpoint.read(path)
    configs = {t.name: t for t in tables}
    found = {}
    for snap in snapshots:
        table = Table(configs[snap["name"]])
        table.restore(snap)
        found[snap["name"]] = TableItems(
            snap["name"],
            readback.digests(table),
            snap["inserts"],
            snap["deletes"],
            sum(not contiguous(e["chunks"]) for e in snap["episodes"]),
        )
    return found


def contiguous(chunks) -> bool:
    """Whether an episode's chunks (first step, steps, ...) follow each other step by step."""
    return all(a[0] + a[1] == b[0] for a, b in zip(chunks[:-1], chunks[1:], strict=True))


def compare(before: TableItems, after: TableItems) -> Finding:
    later = collections.Counter((e, t) for e, t, _ in after.items)
    digest_after = {(e, t): d for e, t, d in after.items}
    missing = [i for i, (e, t, _) in enumerate(before.items) if (e, t) not in digest_after]
    # FIFO deletes the oldest first: the missing items may be the earliest ones, no more of them
    # than were deleted meanwhile
    evictable = min(after.deletes - before.deletes, len(before.items))
    evicted = 0
    while evicted < len(missing) and missing[evicted] == evicted < evictable:
        evicted += 1
    changed = sum(
        1 for e, t, d in before.items if (e, t) in digest_after and digest_after[e, t] != d
    )
    return Finding(
        table=before.name,
        kept=len(before.items) - len(missing) - changed,
        evicted=evicted,
        lost=len(missing) - evicted,
        changed=changed,
        duplicated=sum(n - 1 for n in later.values()),
        counters_off=abs(after.inserts - after.deletes - len(after.items)),
        broken_episodes=after.broken_episodes,
    )
