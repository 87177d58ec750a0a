"""The contracts of replay: what one transition holds, a table's signature and config, and a
server's limits. config.py builds these from YAML; the writer (what it sends), the table (what it
stores) and the sampler (what a batch holds) derive from them. Nothing here imports the rest of
flappy_dist.
"""

import functools
import math
from dataclasses import dataclass

import numpy as np

from flappy_dist.replay.chunk_codec import Field

# The selectors a table's sampler and remover may be (server/selectors.py)
KINDS = ("uniform", "fifo", "lifo", "prioritized", "max_heap", "min_heap")
DETERMINISTIC = ("fifo", "lifo", "max_heap", "min_heap")  # the same item until it changes
# A signature field's `codec`: how a table stores it (storage/forms.py)
CODECS = ("auto", "codebook", "lz4", "raw")  # a signature field's `codec`
RAW_CODECS = ("auto", "raw")  # what a field that is not coded may say (a sequence table's: raw)


@dataclass(frozen=True)
class RateLimiterConfig:
    samples_per_insert: float
    min_size_to_sample: int
    min_diff: float
    max_diff: float

    def __post_init__(self):
        if not self.samples_per_insert > 0:
            raise ValueError(f"samples_per_insert must be > 0, got {self.samples_per_insert}")
        if isinstance(self.min_size_to_sample, bool) or not isinstance(
            self.min_size_to_sample, int
        ):
            raise ValueError(f"min_size_to_sample must be an int, got {self.min_size_to_sample!r}")
        if self.min_size_to_sample < 1:
            raise ValueError(f"min_size_to_sample must be >= 1, got {self.min_size_to_sample}")
        if not self.min_diff <= self.max_diff:
            raise ValueError(
                f"min_diff ({self.min_diff}) must not exceed max_diff ({self.max_diff})"
            )

    @classmethod
    def sample_to_insert_ratio(
        cls, samples_per_insert: float, min_size_to_sample: int, error_buffer: float
    ) -> "RateLimiterConfig":
        """Keep samples / inserts near ``samples_per_insert``, within ``error_buffer`` samples.

        The paper's "32 with 10% tolerance" is (32, 1000, 3200): inserts block once the table
        holds 1,100 items that nobody samples.
        """
        min_diff = samples_per_insert * min_size_to_sample - error_buffer
        max_diff = samples_per_insert * min_size_to_sample + error_buffer
        smallest = 2 * max(1.0, samples_per_insert)
        if max_diff - min_diff < smallest:
            raise ValueError(
                f"error_buffer={error_buffer} is too small for samples_per_insert="
                f"{samples_per_insert}: use at least max(1, samples_per_insert) = "
                f"{smallest / 2:g}, or inserts and samples could block each other for ever"
            )
        return cls(float(samples_per_insert), min_size_to_sample, min_diff, max_diff)

    @classmethod
    def min_size(cls, min_size_to_sample: int) -> "RateLimiterConfig":
        """Block sampling until the table holds ``min_size_to_sample`` items; nothing else."""
        return cls(1.0, min_size_to_sample, -math.inf, math.inf)


# One step k of an episode as an actor writes it: the observation at k, then the action taken,
# the reward it brought and whether it ended the episode. Items stack STACKED over several
# steps; a sampled batch holds it as STACKED (ending at step t) and NEXT_STACKED (ending at
# t + horizon), and the other fields at steps t .. t + horizon - 1.
TRANSITION = {
    "obs": np.dtype(np.float32),
    "action": np.dtype(np.int64),
    "reward": np.dtype(np.float32),
    "terminal": np.dtype(bool),
}
STACKED = "obs"
NEXT_STACKED = f"next_{STACKED}"
MAX_HORIZON = 64  # the most steps an item may look ahead (n-step returns), past its stack too
MAX_SEQUENCE_LENGTH = 4096  # the most steps a sequence table's item may hold
MASK = "mask"  # a sequence table's batch: which of each item's steps are the episode's
# What a sampled batch carries of each item besides its fields (Reverb's SampleInfo): its key
# (for MutatePriorities), the probability it had of being drawn, its priority, and the table's
# size then (with the probability: importance weights).
SAMPLE_INFO = {
    "key": np.dtype(np.int64),
    "probability": np.dtype(np.float64),
    "priority": np.dtype(np.float64),
    "table_size": np.dtype(np.int64),
}


def transition_problem(signature: "Signature") -> str | None:
    """Why a table's signature cannot hold the transitions actors write, or None."""
    found = {f.name: f.dtype for f in signature.fields}
    if found != TRANSITION or signature.stacked != STACKED:
        wanted = ", ".join(f"{name}: {dtype}" for name, dtype in TRANSITION.items())
        return (
            f"its signature must hold the fields actors write ({wanted}), stacking "
            f"{STACKED!r}; it has {signature.described()}, stacking {signature.stacked!r}"
        )
    return None


@dataclass(frozen=True)
class Sequence:
    """A sequence table's items: ``length`` consecutive steps of an episode, one beginning at
    each ``period``-th step (0, period, 2 x period, ...)."""

    length: int
    period: int

    def __post_init__(self):
        if not 1 <= self.length <= MAX_SEQUENCE_LENGTH:
            raise ValueError(
                f"sequence length must be >= 1 and at most {MAX_SEQUENCE_LENGTH}, got {self.length}"
            )
        if self.period < 1:
            raise ValueError(f"sequence period must be >= 1, got {self.period}")


@dataclass(frozen=True)
class Signature:
    """Per-step fields; ``stacked`` names the field that items stack ``stack`` steps of (None:
    no stacked field, every field is read at the item's own steps); ``horizon``: the steps an
    item looks ahead; ``sequence``: items of consecutive steps (``Sequence``; no stacked field).

    With a stacked field, step k holds the observation at k and what followed it (the action,
    reward, ...); item t reads the stacked field at steps t - stack + 1 .. t + horizon (the
    window ending at t, and the one ending at t + horizon) and the other fields at t .. t +
    horizon - 1, so an episode's last step (its last observation) is no item's own. Without one,
    item t reads every field at steps t .. t + horizon - 1, and every step is an item's own.

    A sequence table's item t (t = 0, period, 2 x period, ...) reads every field at steps t ..
    t + length - 1, as stored once in the table's chunks; at the end of an episode (terminated or
    cut short) the items that begin before it and were not made yet are made, their steps past
    the end padded with zeros and marked false in the batch's ``mask``."""

    fields: tuple[Field, ...]
    stacked: str | None = STACKED
    stack: int = 16
    horizon: int = 1
    sequence: Sequence | None = None

    def __post_init__(self):
        names = [f.name for f in self.fields]
        if not names:
            raise ValueError("a signature needs at least one field")
        if len(set(names)) != len(names):
            raise ValueError(f"signature fields must have distinct names, got {names}")
        reserved = sorted(set(names) & set(SAMPLE_INFO))
        if reserved:
            raise ValueError(f"signature fields may not be named {reserved}: batches carry them")
        for f in self.fields:
            if f.codec not in CODECS:
                raise ValueError(f"field {f.name!r}: codec {f.codec!r} is not one of {CODECS}")
            if self.sequence is None and f.name != self.stacked and f.codec not in RAW_CODECS:
                raise ValueError(
                    f"field {f.name!r}: codec {f.codec!r} is for the stacked field "
                    f"({self.stacked!r}); the other fields are kept raw with each item (set "
                    "auto or raw, or make it the stacked field with stack 1)"
                )
        coded = [f.name for f in self.fields if f.codec not in RAW_CODECS]
        if self.sequence is not None and len(coded) > 1:
            raise ValueError(
                f"fields {coded}: a sequence table stores one field in a codec's form (its "
                "observation, say codec: lz4); give the others codec raw, or none"
            )
        if self.stacked is not None:
            if self.stacked not in names:
                raise ValueError(f"the stacked field {self.stacked!r} is not one of {names}")
            clash = f"next_{self.stacked}"
            if clash in names:
                raise ValueError(f"a field may not be named {clash!r}: batches carry it")
        if self.stack < 1:
            raise ValueError(f"stack must be >= 1, got {self.stack}")
        if self.stacked is None and self.stack != 1:
            raise ValueError(f"stack {self.stack} needs a stacked field (stacked: null)")
        if not 1 <= self.horizon <= MAX_HORIZON:
            raise ValueError(f"horizon must be >= 1 and at most {MAX_HORIZON}, got {self.horizon}")
        if self.sequence is not None:
            if self.stacked is not None or self.horizon != 1:
                raise ValueError(
                    "a sequence table has no stacked field and no horizon (each item holds "
                    "every field of its steps): set stacked: null and leave out horizon"
                )
            if MASK in names:
                raise ValueError(
                    f"a sequence table's field may not be named {MASK!r}: batches carry it"
                )

    @property
    def coded(self) -> str | None:
        """The field whose steps the table keeps in a codec's form (storage/forms.py): the
        stacked one, or a sequence table's field with codec codebook or lz4 (None: none)."""
        if self.sequence is None:
            return self.stacked
        return next((f.name for f in self.fields if f.codec not in RAW_CODECS), None)

    @property
    def window(self) -> int:
        """Rows of the stacked field each item reads: its stack, then horizon more (0: none)."""
        return self.stack + self.horizon if self.stacked else 0

    def steps_of(self, t):
        """The first and last step that item t reads (the episode's start clipped); of each,
        for an array of items."""
        if self.sequence is not None:
            return t, t + self.sequence.length - 1
        if self.stacked is None:
            return t, t + self.horizon - 1
        return np.maximum(0, t - self.stack + 1), t + self.horizon

    def ahead(self, end_of_episode: bool) -> int:
        """How many steps past t must be stored for item t: its whole window, or, at the end of
        an episode (its later steps then repeat the last one), the step after t where the
        window needs the next observation. A sequence's item needs its steps, or at the end of
        an episode only its first."""
        if self.sequence is not None:
            return 0 if end_of_episode else self.sequence.length - 1
        if self.stacked is None:
            return 0 if end_of_episode else self.horizon - 1
        return 1 if end_of_episode else self.horizon

    def items_in(self, first: int, end: int) -> list[int]:
        """The steps of ``first`` .. ``end`` - 1 that begin an item: every one, or a sequence
        table's every period-th."""
        if self.sequence is None:
            return list(range(first, end))
        period = self.sequence.period
        return list(range(-(-first // period) * period, end, period))

    @property
    def lookahead(self) -> int:
        """The most items an episode's end adds beyond one per step sent."""
        return self.sequence.length if self.sequence else self.horizon

    def field(self, name: str) -> Field:
        return next(f for f in self.fields if f.name == name)

    def layout(self) -> dict:
        """What a table's stored chunks and items depend on (as JSON values): a checkpoint
        restores into a table of the same layout only. A codec may change, but for which field
        of a sequence table is coded (chunks keep each in its form)."""
        length, period = (self.sequence.length, self.sequence.period) if self.sequence else (0, 0)
        coded = self.coded if self.sequence else None
        layout = {"fields": self.described(), "stacked": self.stacked, "stack": self.stack}
        return layout | {"horizon": self.horizon, "sequence": [length, period], "coded": coded}

    def described(self) -> dict[str, str]:
        """Each field as 'dtype[shape]', e.g. {'obs': 'float32[180]', 'action': 'int64[]'}."""
        return dict(self._described)

    @functools.cached_property
    def _described(self) -> dict[str, str]:  # ServerInfo asks for it at every call
        return {f.name: f"{f.dtype.name}{list(f.shape)}" for f in self.fields}

    @staticmethod
    def from_described(
        fields: dict[str, str], stacked: str, stack: int, horizon: int, length=0, period=0
    ):
        """The signature that ``described()`` (a server's TableInfo) tells of; ``stacked``
        "" for none; ``length`` and ``period`` 0: not a sequence table."""
        parsed = []
        for name, text in fields.items():
            dtype, _, shape = text.partition("[")
            sizes = shape.rstrip("]").replace(",", " ").split()
            parsed.append(Field(name, np.dtype(dtype), tuple(int(d) for d in sizes)))
        sequence = Sequence(length, period) if length else None
        return Signature(tuple(parsed), stacked or None, max(1, stack), max(1, horizon), sequence)


@dataclass(frozen=True)
class TableConfig:
    name: str
    max_size: int
    rate_limiter: RateLimiterConfig
    signature: Signature
    sampler: str = "uniform"
    remover: str = "fifo"
    max_times_sampled: int = 0  # an item sampled this often is deleted; 0: never
    priority_exponent: float = 1.0  # a of the prioritized selector: p^a / sum p^a

    def __post_init__(self):
        if self.max_times_sampled < 0:
            raise ValueError(
                f"table {self.name!r}: max_times_sampled must be >= 0 (0: no limit), "
                f"got {self.max_times_sampled}"
            )
        if self.max_size < 1:
            raise ValueError(f"table {self.name!r}: max_size must be >= 1, got {self.max_size}")
        for role in ("sampler", "remover"):
            kind = getattr(self, role)
            if kind not in KINDS:
                raise ValueError(
                    f"table {self.name!r}: {role} {kind!r} unknown: use one of {', '.join(KINDS)}"
                )
        if not (math.isfinite(self.priority_exponent) and self.priority_exponent >= 0):
            raise ValueError(
                f"table {self.name!r}: priority_exponent must be a number >= 0, got "
                f"{self.priority_exponent}"
            )


@dataclass(frozen=True)
class ServerLimits:
    """What one replay server holds at once (past a limit a client gets RESOURCE_EXHAUSTED),
    how long it keeps a gone writer's episodes, and how often it checkpoints."""

    max_streams: int = 4096  # insert and sample streams open at once (each costs a few KB)
    max_pending_insert_bytes: int = 256 << 20  # insert requests received, not yet in a table
    max_batch_size: int = 4096  # items one sample request may ask for in a batch
    # A writer whose stream broke may come back and go on with its open episodes this long
    # (seconds); then they end. An actor's writer tries to reconnect for 600 s.
    writer_grace_s: float = 600.0
    # With --checkpoint-dir: write a checkpoint this often (seconds); null: only at a stop and
    # on request. `server --checkpoint-every-seconds` overrides it.
    checkpoint_every_s: float | None = None

    def __post_init__(self):
        if not self.writer_grace_s > 0:
            raise ValueError(f"writer_grace_s must be > 0, got {self.writer_grace_s}")
        if self.checkpoint_every_s is not None and not self.checkpoint_every_s > 0:
            raise ValueError(
                f"checkpoint_every_s must be > 0 or null, got {self.checkpoint_every_s}"
            )
