"""The stacked field's rows, exact and small: a table-wide codebook of the values they hold.

LIDAR frames repeat their values a great deal: 9,186 distinct float32 values in 128,064 frames
of scripted play, and rays that hit nothing read exactly 1.0 (37 % of all readings). A table
keeps each distinct value once, by bit pattern (so 0.0 and -0.0, or two NaNs, stay apart), in a
codebook of up to 65,535 entries, and stores a row as a bit mask of the positions whose value is
not the codebook's first entry (the most frequent value of the first rows it saw) and one 16-bit
code for each of those. A 180-ray frame of 720 B becomes ~250 B, and nothing is decompressed
when an item is sampled: a batch is slices of the stored bytes, and the learner turns it into
values on its own device (``storage/decode.py``). Once the codebook is
full, new values are kept as they are behind the code ESCAPE: any data round-trip exactly; they
only take more room, and the table stores such chunks in another form (``storage/forms.py``).

Size bound of a row of w values: w / 8 bytes of mask, then 2 bytes of code and the value itself
for each escaped one (``worst_row_bytes``).
"""

import threading
from dataclasses import dataclass

import numpy as np

from flappy_dist.replay.storage.parts import CODEBOOK, BatchParts

ESCAPE = 0xFFFF  # the value is not in the codebook: it is the next of the escaped values
CAPACITY = ESCAPE  # codes 0 .. 65534


@dataclass(frozen=True, eq=False, slots=True)
class CodedRows:
    """Rows as a table stores them: ``mask`` holds ``mask_bytes`` per row; ``codes`` (uint16)
    and ``escapes`` (raw values) follow the rows in order; ``code_ends[k]`` is how many codes
    rows 0..k-1 hold (``escape_ends`` the same for escapes, None when there are none)."""

    mask: memoryview
    codes: memoryview
    code_ends: memoryview  # of int32: indexing gives Python ints, fast
    escapes: memoryview
    escape_ends: memoryview | None
    mask_bytes: int
    value_bytes: int
    form = CODEBOOK

    @property
    def steps(self) -> int:
        return len(self.code_ends) - 1

    @property
    def nbytes(self) -> int:
        ends = self.escape_ends.nbytes if self.escape_ends is not None else 0
        return len(self.mask) + len(self.codes) + len(self.escapes) + self.code_ends.nbytes + ends

    def add_to(self, parts: BatchParts, a: int, b: int) -> None:
        """Rows a..b-1 into a batch's parts, but their forms (``BatchParts.add_forms``): the
        hot loop of sampling, no call in it."""
        size = self.mask_bytes
        parts.mask.append(self.mask[a * size : b * size])
        ends = self.code_ends
        parts.codes.append(self.codes[2 * ends[a] : 2 * ends[b]])
        if self.escape_ends is not None:
            ends, size = self.escape_ends, self.value_bytes
            parts.escapes.append(self.escapes[size * ends[a] : size * ends[b]])

    @property
    def layout(self) -> dict[str, int]:
        """What ``from_arrays`` needs beside the arrays."""
        return {"mask_bytes": self.mask_bytes, "value_bytes": self.value_bytes}

    def arrays(self) -> dict[str, np.ndarray]:
        """What a checkpoint keeps of it (``from_arrays`` builds it again)."""
        arrays = {
            "mask": np.frombuffer(self.mask, np.uint8),
            "codes": np.frombuffer(self.codes, np.uint8),
            "code_ends": np.asarray(self.code_ends),
            "escapes": np.frombuffer(self.escapes, np.uint8),
        }
        if self.escape_ends is not None:
            arrays["escape_ends"] = np.asarray(self.escape_ends)
        return arrays

    @staticmethod
    def from_arrays(arrays: dict[str, np.ndarray], mask_bytes: int, value_bytes: int):
        ends = arrays.get("escape_ends")
        return CodedRows(
            memoryview(arrays["mask"].tobytes()),
            memoryview(arrays["codes"].tobytes()),
            memoryview(arrays["code_ends"].astype(np.int32)),
            memoryview(arrays["escapes"].tobytes()),
            None if ends is None else memoryview(ends.astype(np.int32)),
            mask_bytes,
            value_bytes,
        )


def worst_row_bytes(width: int, value_bytes: int) -> int:
    """The most a coded row of ``width`` values can take: every value escaped."""
    return (width + 7) // 8 + width * (2 + value_bytes)


_EMPTY = memoryview(b"")
NO_ROWS = CodedRows(_EMPTY, _EMPTY, memoryview(np.zeros(1, np.int32)), _EMPTY, None, 0, 0)


def _unsigned(dtype: np.dtype) -> np.dtype:
    """The unsigned integer type whose bit patterns stand for ``dtype``'s values."""
    return np.dtype(f"<u{dtype.itemsize}")


SLOTS = 1 << 17  # of the hash table: under half full with every code in use
GOLDEN = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: the top bits of bits * GOLDEN


class Codebook:
    """Values (by bit pattern) to codes, for one table; grows only, thread-safe.

    Codes are found in an open-addressing hash table, probed for all of a chunk's values at
    once: ~20x faster than a binary search of the sorted values."""

    def __init__(self, dtype, width: int, capacity: int = CAPACITY):
        self.dtype, self.width = np.dtype(dtype), width  # width: values per row
        self.mask_bytes = (width + 7) // 8
        self._bits = _unsigned(self.dtype)
        self._values = np.zeros(capacity, self._bits)  # code -> bit pattern
        self.size = 0  # codes in use; values[:size] never change
        self._slot_bits = np.zeros(SLOTS, self._bits)
        self._slot_codes = np.full(SLOTS, -1, np.int32)  # -1: an empty slot
        self._lock = threading.Lock()
        self.escaped = 0  # values stored behind ESCAPE: the codebook was full

    def values(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Codes start..stop-1 (default: to the current size) as values of the field's dtype."""
        return self._values[start : self.size if stop is None else stop].view(self.dtype).copy()

    def encode(self, rows: np.ndarray) -> CodedRows:
        """(steps, *shape) values of the field's dtype as CodedRows."""
        bits = np.ascontiguousarray(rows).reshape(len(rows), self.width).view(self._bits)
        with self._lock:
            if self.size == 0:  # the fill value: the most frequent one of the first rows
                found, counts = np.unique(bits, return_counts=True)
                self._add(found[np.argmax(counts)][None])
            differs = bits != self._values[0]
            values = bits[differs]
            codes = self._codes(values)
        counts = differs.sum(axis=1)
        code_ends = np.zeros(len(rows) + 1, np.int32)
        np.cumsum(counts, out=code_ends[1:])
        escaped = codes == ESCAPE
        escape_ends = None
        if escaped.any():
            so_far = np.concatenate([[0], np.cumsum(escaped)]).astype(np.int32)
            escape_ends = memoryview(so_far[code_ends])
            with self._lock:
                self.escaped += int(so_far[-1])
        return CodedRows(
            memoryview(np.packbits(differs, axis=1).tobytes()),
            memoryview(codes.astype("<u2").tobytes()),
            memoryview(code_ends),
            memoryview(values[escaped].tobytes()),
            escape_ends,
            self.mask_bytes,
            self.dtype.itemsize,
        )

    @property
    def full(self) -> bool:
        return self.size == len(self._values)

    def _codes(self, values: np.ndarray) -> np.ndarray:
        """The code of each value, adding the new ones while there is room (else ESCAPE)."""
        codes = np.empty(len(values), np.uint16)
        known = self._look_up(values, codes)
        if not known.all():
            unknown = values[~known]
            self._add(np.unique(unknown)[: len(self._values) - self.size])
            found = np.empty(len(unknown), np.uint16)
            codes[~known] = np.where(self._look_up(unknown, found), found, ESCAPE)
        return codes

    def _look_up(self, values: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """Write the codes of the known values into ``codes``; True where a value is known."""
        known = np.zeros(len(values), bool)
        slot = _slots_of(values)
        todo = np.arange(len(values))
        while len(todo):  # linear probing, all values at once
            code = self._slot_codes[slot]
            hit = (code >= 0) & (self._slot_bits[slot] == values[todo])
            known[todo[hit]] = True
            codes[todo[hit]] = code[hit]
            going_on = (code >= 0) & ~hit
            todo, slot = todo[going_on], (slot[going_on] + 1) % SLOTS
        return known

    def _add(self, values: np.ndarray) -> np.ndarray:
        """Give ``values`` (distinct, none of them known) the next codes; returns those codes."""
        codes = np.arange(self.size, self.size + len(values), dtype=np.uint16)
        self._values[self.size : self.size + len(values)] = values
        for value, slot, code in zip(
            values, _slots_of(values).tolist(), codes.tolist(), strict=True
        ):
            while self._slot_codes[slot] >= 0:
                slot = (slot + 1) % SLOTS
            self._slot_bits[slot], self._slot_codes[slot] = value, code
        self.size += len(values)
        return codes

    def restore(self, values: np.ndarray, escaped: int) -> None:
        """Start over from ``values`` (a checkpoint's codebook, in code order)."""
        with self._lock:
            self.size = 0
            self._slot_codes[:] = -1
            self._add(np.asarray(values, self.dtype).view(self._bits))
            self.escaped = escaped


def _slots_of(bits: np.ndarray) -> np.ndarray:
    """Each bit pattern's first slot in the hash table."""
    return ((bits.astype(np.uint64) * GOLDEN) >> np.uint64(64 - SLOTS.bit_length() + 1)).astype(
        np.int64
    )
