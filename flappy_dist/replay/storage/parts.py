"""What every storage form shares: its number on the wire and the byte pieces a batch is
assembled from. A leaf of storage/: the forms import it, it imports none of them."""

from dataclasses import dataclass, field

CODEBOOK, LZ4, RAW = 0, 1, 2  # a row's form, one byte per row in SampleResponse.forms
NAMES = {CODEBOOK: "codebook", LZ4: "lz4", RAW: "raw"}


@dataclass(eq=False, slots=True)
class BatchParts:
    """The rows of a batch as the stored bytes they are read from, in row order (memoryviews:
    nothing is copied until the message is joined). ``forms`` one byte a row; codebook rows in
    ``mask``, ``codes``, ``escapes``; lz4 and raw rows in ``data``, with a little-endian uint32
    size in ``sizes`` for each lz4 row (a raw row's size is the field's row size)."""

    forms: list = field(default_factory=list)
    mask: list = field(default_factory=list)
    codes: list = field(default_factory=list)
    escapes: list = field(default_factory=list)
    data: list = field(default_factory=list)
    sizes: list = field(default_factory=list)

    def add_forms(self, pieces: list, forms_held, rows: int) -> None:
        """The forms of ``pieces`` ((rows, first, end) in batch order, ``rows`` in all) of a
        table whose chunks are in ``forms_held``: one run when they are all in one form (the
        common case: no pass over the pieces)."""
        if len(forms_held) == 1:
            (form,) = forms_held
            self.forms.append(bytes([form]) * rows)
        else:
            self.forms.extend(bytes([rows.form]) * (b - a) for rows, a, b in pieces)


@dataclass(eq=False)
class CodedBatch:
    """A batch as sent: each item's ``window`` rows (its stack + horizon steps t - stack + 1 ..
    t + horizon, step 0 repeated before the episode's start and an ended episode's last step
    after its end), in item order, each in its chunk's form (the bytes of ``BatchParts``,
    joined), and ``fields``, the other fields at each item's steps t .. t + horizon - 1."""

    forms: bytes
    mask: bytes
    codes: bytes
    escapes: bytes
    data: bytes
    sizes: bytes
    items: int
    window: int
    fields: dict
    horizon: int = 1

    @staticmethod
    def joined(parts: BatchParts, items: int, window: int, fields: dict, horizon: int = 1):
        join = b"".join
        return CodedBatch(
            join(parts.forms),
            join(parts.mask),
            join(parts.codes),
            join(parts.escapes),
            join(parts.data),
            join(parts.sizes),
            items,
            window,
            fields,
            horizon,
        )
