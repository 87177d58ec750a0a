"""Which form a table stores the coded field's rows in (``Signature.coded``: the stacked
field, or a sequence table's field with codec lz4 or codebook), chunk by chunk.

A field's ``codec`` (its signature's) says which: ``codebook`` (``storage/codebook.py``: LIDAR
frames, whose values repeat), ``lz4`` (``storage/lz4_rows.py``: images), ``raw``
(``storage/raw_rows.py``: values nothing compresses), or ``auto`` (the default): the table codes
the first chunk and every TRIAL_EVERY-th in each form and keeps the smallest for the chunks after
it (a codebook's counting the values it had to add, but at the first trial); a chunk that the kept
form would store in more than its raw bytes is tried in every form at once, and the choice follows
it. Whatever the codec, a chunk is never stored in more than its raw bytes, its forms' indices
included: a form that would take more stores the chunk raw."""

import threading

import numpy as np

from flappy_dist.replay.chunk_codec import Field
from flappy_dist.replay.storage import codebook as codebook_form
from flappy_dist.replay.storage import lz4_rows
from flappy_dist.replay.storage.codebook import Codebook, CodedRows
from flappy_dist.replay.storage.lz4_rows import Lz4Rows
from flappy_dist.replay.storage.parts import CODEBOOK, LZ4, NAMES, RAW
from flappy_dist.replay.storage.raw_rows import RawRows

TRIAL_EVERY = 64  # chunks between two trials of every form (auto)
Rows = CodedRows | Lz4Rows | RawRows


class RowStore:
    """Codes one table's coded rows, chunk by chunk, in the form its codec asks for; counts
    the chunks and bytes each form holds. Thread-safe."""

    def __init__(self, field: Field, codec: str = "auto"):
        self.field, self.codec = field, codec
        self.width = int(np.prod(field.shape, dtype=np.int64))
        self.row_bytes = field.step_bytes
        # whatever the codec: a checkpoint may bring chunks coded against it (format 3's all)
        self.codebook = Codebook(field.dtype, self.width)
        self.chosen = {"auto": CODEBOOK, "codebook": CODEBOOK, "lz4": LZ4, "raw": RAW}[codec]
        self._lock = threading.Lock()
        self._coded = 0  # chunks coded so far
        self.chunks = dict.fromkeys(NAMES.values(), 0)  # chunks held now, by form
        self.stored_bytes = dict.fromkeys(NAMES.values(), 0)
        self.raw_bytes = dict.fromkeys(NAMES.values(), 0)

    def _encode_as(self, form: int, rows: np.ndarray) -> Rows:
        if form == CODEBOOK:
            return self.codebook.encode(rows)
        return Lz4Rows.encode(rows) if form == LZ4 else RawRows.encode(rows)

    def _trial(self, form: int, rows: np.ndarray, first: bool) -> tuple[int, Rows]:
        """``rows`` coded in ``form``, and what that costs: its bytes, and for the codebook past
        the ``first`` trial the values it had to add (values that never repeat cost a code and
        an entry each; the first chunk fills an empty codebook, whatever the data)."""
        counted = form == CODEBOOK and not first
        before = self.codebook.size if counted else 0
        coded = self._encode_as(form, rows)
        added = self.codebook.size - before if counted else 0
        return coded.nbytes + added * self.field.dtype.itemsize, coded

    def encode(self, rows: np.ndarray) -> Rows:
        """(steps, *shape) values of the field, in the form chosen for them."""
        with self._lock:
            trial = self.codec == "auto" and self._coded % TRIAL_EVERY == 0
            first = self._coded == 0
            self._coded += 1
            chosen = self.chosen
        if not trial:
            coded = self._encode_as(chosen, rows)
            if coded.nbytes <= len(rows) * self.row_bytes:
                return coded
            if self.codec != "auto":
                return RawRows.encode(rows)
        tried = (self._trial(form, rows, first) for form in NAMES)
        best = min(tried, key=lambda cost_and_rows: cost_and_rows[0])[1]
        with self._lock:
            self.chosen = best.form
        return best

    def count(self, rows: Rows, sign: int) -> None:
        """A chunk of ``rows`` stored (sign 1) or freed (-1)."""
        with self._lock:
            name = NAMES[rows.form]
            self.chunks[name] += sign
            self.stored_bytes[name] += sign * rows.nbytes
            self.raw_bytes[name] += sign * rows.steps * self.row_bytes

    def held(self) -> frozenset:
        """The forms of the chunks held now."""
        with self._lock:
            return frozenset(form for form, name in NAMES.items() if self.chunks[name])

    def clear_counts(self) -> None:
        """Every chunk freed at once (a reset table's)."""
        with self._lock:
            for counts in (self.chunks, self.stored_bytes, self.raw_bytes):
                counts.update(dict.fromkeys(counts, 0))

    def worst_row_bytes(self) -> int:
        """The most one row may add to a sampled batch, in any form, with its form byte and
        index."""
        coded = codebook_form.worst_row_bytes(self.width, self.field.dtype.itemsize)
        return 1 + 4 + max(coded, lz4_rows.worst_row_bytes(self.row_bytes), self.row_bytes)

    def described(self) -> str:
        """The codec, the form it codes in now and the forms of the chunks held, e.g.
        'auto: lz4 (chunks: codebook 12, lz4 312)'."""
        held = ", ".join(f"{n} {c:,}" for n, c in self.chunks.items() if c)
        return f"{self.codec}: {NAMES[self.chosen]}" + (f" (chunks: {held})" if held else "")

    def restore(self, codebook_values: np.ndarray, escaped: int, chosen: int | None) -> None:
        """A checkpoint's codebook, and the form auto had chosen (None: older checkpoints)."""
        self.codebook.restore(codebook_values, escaped)
        if self.codec == "auto" and chosen in NAMES:
            self.chosen = chosen


def field_storage(signature, store: RowStore | None, items: int, raw_bytes: int) -> dict:
    """Each field's form and its stored and raw bytes now: the coded field's by its chunks'
    forms, the others kept raw with each of the table's ``items`` (and in chunks until their
    items are made), or a sequence table's raw in its chunks (``raw_bytes`` in all)."""
    found = {}
    for f in signature.fields:
        if f.name == signature.coded:
            stored, raw = sum(store.stored_bytes.values()), sum(store.raw_bytes.values())
            found[f.name] = {"form": store.described(), "stored_bytes": stored, "raw_bytes": raw}
        elif signature.sequence is not None:  # every chunk keeps every field's steps
            steps = raw_bytes // sum(g.step_bytes for g in signature.fields)
            held = f.nbytes(steps)
            found[f.name] = {"form": "raw, in the chunks", "stored_bytes": held, "raw_bytes": held}
        else:
            held = items * f.nbytes(signature.horizon)
            found[f.name] = {"form": "raw, with each item", "stored_bytes": held, "raw_bytes": held}
    return found


def rows_from_arrays(form: str, arrays: dict[str, np.ndarray], layout: dict) -> Rows:
    """A checkpoint's rows (their ``arrays()`` and ``layout``) in their form again; ValueError
    if they do not fit it."""
    kinds = {"codebook": CodedRows, "lz4": Lz4Rows, "raw": RawRows}
    if form not in kinds:
        raise ValueError(f"unknown row form {form!r}")
    return kinds[form].from_arrays(arrays, **layout)
