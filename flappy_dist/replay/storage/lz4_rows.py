"""Rows compressed one by one with lz4 (block format, no header): what suits images.

An 84x84 Atari frame of 7,056 B takes 175 B (Pong) to 279 B (Breakout) this way; a sampled item
reads just its own rows, each decompressed at ~160,000 rows a second on one core, where a chunk
compressed whole (73-144 B a frame) would have to be decompressed whole for every item that
reads one of its rows. XOR with the row before, then lz4, takes 82 / 63 B, but a row then
decodes only after every row back to the chunk's first.

Size bound: lz4's worst case for n bytes is n + n / 255 + 16 (``worst_row_bytes``); the
decoder gives lz4 the row's exact size, so a row never decompresses into more.
"""

from dataclasses import dataclass

import lz4.block
import numpy as np

from flappy_dist.replay.storage.parts import LZ4, BatchParts


def worst_row_bytes(row_bytes: int) -> int:
    """The most one compressed row of ``row_bytes`` can take (lz4's bound)."""
    return row_bytes + row_bytes // 255 + 16


@dataclass(frozen=True, eq=False, slots=True)
class Lz4Rows:
    """Rows as lz4 blocks, one after the other in ``data``; ``sizes`` each one's size (uint32,
    little-endian bytes) and ``ends[k]`` where rows 0..k-1 end in ``data`` (int32)."""

    data: memoryview
    sizes: memoryview
    ends: memoryview
    form = LZ4

    @staticmethod
    def encode(rows: np.ndarray) -> "Lz4Rows":
        """(steps, ...) values, each step's bytes compressed as one block."""
        flat = np.ascontiguousarray(rows).reshape(len(rows), -1).view(np.uint8)
        blocks = [lz4.block.compress(row, store_size=False) for row in flat]
        sizes = np.fromiter(map(len, blocks), np.uint32, len(blocks))
        ends = np.zeros(len(blocks) + 1, np.int32)
        np.cumsum(sizes, out=ends[1:])
        return Lz4Rows(
            memoryview(b"".join(blocks)),
            memoryview(sizes.astype("<u4").tobytes()),
            memoryview(ends),
        )

    @property
    def steps(self) -> int:
        return len(self.ends) - 1

    @property
    def nbytes(self) -> int:
        return len(self.data) + len(self.sizes) + self.ends.nbytes

    def add_to(self, parts: BatchParts, a: int, b: int) -> None:
        """Rows a..b-1 into a batch's parts."""
        parts.data.append(self.data[self.ends[a] : self.ends[b]])
        parts.sizes.append(self.sizes[4 * a : 4 * b])

    @property
    def layout(self) -> dict[str, int]:
        return {}  # from_arrays needs nothing beside the arrays

    def arrays(self) -> dict[str, np.ndarray]:
        """What a checkpoint keeps of it (``from_arrays`` builds it again)."""
        return {
            "data": np.frombuffer(self.data, np.uint8),
            "sizes": np.frombuffer(self.sizes, "<u4"),
        }

    @staticmethod
    def from_arrays(arrays: dict[str, np.ndarray]) -> "Lz4Rows":
        sizes = arrays["sizes"].astype("<u4")
        ends = np.zeros(len(sizes) + 1, np.int32)
        np.cumsum(sizes, out=ends[1:])
        if ends[-1] != len(arrays["data"]):
            raise ValueError(
                f"lz4 rows: sizes add up to {ends[-1]}, data holds {len(arrays['data'])}"
            )
        return Lz4Rows(
            memoryview(arrays["data"].tobytes()), memoryview(sizes.tobytes()), memoryview(ends)
        )
