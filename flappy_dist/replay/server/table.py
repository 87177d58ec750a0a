"""A replay table: items over compressed, reference-counted chunks of episode steps, held in
the slots of a ring (ring.py), sampled and removed by the table's selectors (uniform,
fifo, lifo, prioritized, heaps: selectors.py).

Steps arrive in chunks: consecutive steps of one episode, one lz4 column per field of the signature
(``Signature``). The stacked field's rows are kept in the form that suits them, chunk by chunk
(``storage/forms.py``: coded against the table's codebook, lz4 row by row, or raw; exact, and never
more than raw), and sent in it; the small fields as they are. Step k holds the observation at k and
the action, reward and terminal flag that followed it. An item is transition t of an episode seen
over the signature's ``horizon`` h of steps (n-step returns; 1: a plain transition): the ``stack``
observations ending at step t, the ``stack`` ending at t + h, and the other fields of steps
t .. t + h - 1 (shape (h, ...) per item when h > 1). Windows that reach before the episode's first
step repeat step 0, as the actor's frame memory does, so no transition is skipped; an item of an
episode's last h - 1 steps (created once the episode has ended) repeats its last step after it, and
its fields past the last transition are zeros: the episode's terminal flag comes first, so a
learner bootstraps nothing past the end. Each step's observation is stored once, however many items
see it. A sequence table's item (``Signature.sequence``) is instead ``length``
consecutive steps of every field, read from its chunks, which keep every field while an item
reads them: each step is stored once there too (``reads.py``), one field (``Signature.coded``)
in the form its codec asks for, the others raw.

A chunk counts the items that reference it and is freed once none do and no later item of its
episode can (items of an episode are created in step order).

Inserts are idempotent, so that a writer may resend whatever the server has not confirmed: a
chunk whose steps are stored already is not stored again, and of its items only those not yet
created are (``duplicate_chunks``, ``duplicate_items`` count the rest). An episode that cannot go
on where the writer is (the server restarted from a checkpoint without its latest steps, or
ended it when its writer stayed away) raises ``EpisodeLost``: the writer begins a new episode.

The table uses one ``threading.Condition``: the rate limiter waits on it, and every insert,
sample and delete notifies it.
"""

import threading
from dataclasses import dataclass

import numpy as np

from flappy_dist.replay.chunk_codec import decode_column
from flappy_dist.replay.server import reads
from flappy_dist.replay.server.rate_limiter import RateLimiter
from flappy_dist.replay.server.reads import Draw, row_pieces
from flappy_dist.replay.server.ring import Ring
from flappy_dist.replay.server.selectors import Priorities, check_priorities
from flappy_dist.replay.server.stored import Chunk, StoredEpisode
from flappy_dist.replay.spec import DETERMINISTIC, MASK, TableConfig
from flappy_dist.replay.storage.codebook import NO_ROWS
from flappy_dist.replay.storage.forms import RowStore, field_storage
from flappy_dist.replay.storage.parts import BatchParts, CodedBatch


class InvalidInsert(ValueError):
    """An insert that does not fit the table: wrong fields, steps out of order, unknown items."""


class EpisodeLost(InvalidInsert):
    """The table lacks the steps before this chunk, or ended the episode for a writer that went
    away: nothing was stored; the writer should begin a new episode."""


class Table:
    """One table of the replay server. Every public method is thread-safe."""

    def __init__(self, config: TableConfig, seed: int | None = None):
        self.config = config
        self.signature = config.signature
        self._cond = _Condition()
        self.limiter = RateLimiter(config.rate_limiter, self._cond)
        self._rng = np.random.default_rng(seed)
        # Where the config deletes items out of insertion order, the ring has room for twice
        # max_size (it is compacted when it fills), else once.
        out_of_order = config.remover != "fifo" or config.max_times_sampled
        capacity = config.max_size * (2 if out_of_order else 1)
        kinds = {config.sampler, config.remover}
        self.priorities = Priorities(capacity, kinds, config.priority_exponent)
        self._ring = Ring(capacity, self.signature, self.priorities, config.max_times_sampled)
        self.priority_updates = 0  # priorities set by MutatePriorities
        self.deleted_by_key = 0
        self.unknown_keys = 0  # keys asked for that the table no longer (or never) held
        self._episodes: dict[int, StoredEpisode] = {}
        sig = self.signature
        self._padding = reads.sequence_padding(sig)
        self.row_store = None  # a table without a coded field stores no rows
        if sig.coded is not None:
            self.row_store = RowStore(sig.field(sig.coded), sig.field(sig.coded).codec)
        self.episodes_started = 0
        self.duplicate_chunks = 0  # resent chunks whose steps were stored already
        self.duplicate_items = 0  # resent items that existed already
        self.episodes_lost = 0  # chunks refused with EpisodeLost
        self.chunks_stored = 0
        self.stored_bytes = 0  # compressed bytes of the chunks held now
        self.raw_bytes = 0  # what those chunks hold once decompressed

    # --- inserting ---------------------------------------------------------------------------

    def insert(
        self,
        episode_id: int,
        first_step: int,
        steps: int,
        columns: dict[str, bytes],
        items: list[int],
        end_of_episode: bool = False,
        timeout: float = 10.0,
        priorities: list[float] | None = None,
    ) -> int:
        """Store ``steps`` steps of an episode, then create ``items`` (transition steps).

        Raises ChunkError or InvalidInsert (EpisodeLost: begin a new episode), leaving the table
        untouched, if the data do not fit the signature or the episode. A chunk sent again
        stores nothing and creates only its items not created yet. Items wait for the rate
        limiter up to ``timeout`` s in total; on DeadlineExceeded or Cancelled,
        ``error.inserted`` tells how many were created. Returns the number of items created
        (all of them). ``priorities``: one per item, or None for the largest priority the
        table has seen (1 at first).
        """
        pending = self.begin_insert(
            episode_id, first_step, steps, columns, items, end_of_episode, priorities
        )
        try:
            if not pending.done:
                with self._cond:
                    self.limiter.wait(lambda: self.advance(pending), timeout, True)
        except (TimeoutError, RuntimeError) as error:
            error.inserted = pending.created
            raise
        finally:
            self.finish(pending)
        return pending.created

    def begin_insert(
        self,
        episode_id: int,
        first_step: int,
        steps: int,
        columns: dict[str, bytes],
        items: list[int],
        end_of_episode: bool = False,
        priorities: list[float] | None = None,
    ) -> "PendingInsert":
        """The first half of ``insert``, which never waits: check and store the chunk. Then
        ``advance`` creates the items as the rate limiter admits them, and ``finish`` closes
        the insert, whatever happened in between."""
        checked = self._check_chunk(columns, steps) if steps else None
        if priorities is not None and len(priorities) != len(items):
            raise InvalidInsert(
                f"{len(priorities)} priorities for {len(items)} items: give one per item, or none"
            )
        if priorities is not None:
            try:
                check_priorities(priorities)
            except ValueError as error:
                raise InvalidInsert(str(error)) from None
        with self._cond:
            episode = self._episodes.get(episode_id)
            stored = episode.next_step if episode else 0
            resent = steps > 0 and first_step < stored
            if resent and first_step + steps > stored:
                raise InvalidInsert(
                    f"episode {episode_id}: chunk of steps {first_step}..{first_step + steps - 1}"
                    f" overlaps the stored steps 0..{stored - 1}: resend chunks as they were"
                )
            if resent:
                self.duplicate_chunks += 1
                kept = [i for i, t in enumerate(items) if t >= episode.next_item]
                self.duplicate_items += len(items) - len(kept)
                items = [items[i] for i in kept]
                priorities = None if priorities is None else [priorities[i] for i in kept]
            elif first_step > stored:  # steps missing before it (an end with no steps too)
                self.episodes_lost += 1
                raise EpisodeLost(
                    f"episode {episode_id}: chunk starts at step {first_step}, but this table "
                    f"holds steps 0..{stored - 1} of it: begin a new episode"
                )
            if episode is not None and episode.ended and (items or not resent):
                if episode.abandoned:
                    self.episodes_lost += 1
                    raise EpisodeLost(
                        f"episode {episode_id} was ended when its writer went away: "
                        "begin a new episode"
                    )
                raise InvalidInsert(f"episode {episode_id} has ended: start a new episode id")
            self._check_items(
                episode_id, episode, items, stored if resent else stored + steps, end_of_episode
            )
            if episode is None:
                episode = self._open_episode(episode_id)
            if checked is not None and not resent:  # coded last: a refused chunk adds no codes
                coded, values = checked
                rows = NO_ROWS if self.row_store is None else self.row_store.encode(coded)
                self._store(episode, Chunk(first_step, steps, rows, values))
            return PendingInsert(episode, items, end_of_episode, priorities)

    def advance(self, pending: "PendingInsert") -> bool:
        """Create as many of the pending items as the rate limiter admits now, without waiting;
        True once all of them are created."""
        with self._cond:
            # items that a resend of this insert (a reconnected writer's) made meanwhile: once
            while not pending.done and pending.items[pending.created] < pending.episode.next_item:
                pending.created += 1
                self.duplicate_items += 1
            remaining = len(pending.items) - pending.created
            allowed = min(self.limiter.insertable(), remaining)
            if allowed:
                part = slice(pending.created, pending.created + allowed)
                given = pending.priorities[part] if pending.priorities else None
                deleted = self._add_items(pending.episode, pending.items[part], given)
                pending.created += allowed
                self.limiter.record(inserts=allowed, deletes=deleted)
            return pending.done

    def finish(self, pending: "PendingInsert") -> None:
        """Close an insert begun with ``begin_insert``, done or not (timed out, cancelled).
        The episode ends with the last of its items: one cut short stays open for a resend."""
        with self._cond:
            if pending.end_of_episode and pending.done:
                pending.episode.ended = True
            self._release(pending.episode)

    def end_episode(self, episode_id: int) -> None:
        """No more steps or items for this episode: its writer went away for good."""
        with self._cond:
            episode = self._episodes.get(episode_id)
            if episode is not None and not episode.ended:
                episode.ended = episode.abandoned = True
                self._release(episode)

    def open_episodes(self) -> list[int]:
        """Ids of the episodes that may still grow (a restored table's await their writers)."""
        with self._cond:
            return [e.id for e in self._episodes.values() if not e.ended]

    def _check_chunk(self, columns: dict[str, bytes], steps: int) -> tuple[np.ndarray, dict]:
        names = {f.name for f in self.signature.fields}
        if set(columns) != names:
            raise InvalidInsert(
                f"table {self.config.name!r}: chunk has fields {sorted(columns)}, "
                f"the signature has {sorted(names)}"
            )
        # Decoding checks every column (ChunkError names the field), the coded one included.
        values = {f.name: decode_column(f, columns[f.name], steps) for f in self.signature.fields}
        return values.pop(self.signature.coded, None), values

    def _check_items(self, episode_id, episode, items, stored, end_of_episode) -> None:
        """Items in step order, each with its window stored (``Signature.ahead``; at the end
        of the episode the last items' windows repeat the last step)."""
        next_item = episode.next_item if episode else 0
        ahead = self.signature.ahead(end_of_episode)
        sequence = self.signature.sequence
        reach = (
            f"the table's sequences are {sequence.length} steps"
            if sequence
            else f"the table's horizon is {self.signature.horizon}"
        )
        for t in items:
            if t < next_item:
                raise InvalidInsert(
                    f"episode {episode_id}: item {t} comes after item {next_item - 1}: "
                    "create items in step order, each once"
                )
            if sequence is not None and t % sequence.period:
                raise InvalidInsert(
                    f"episode {episode_id}: item {t} does not begin a sequence: this table's "
                    f"items begin every {sequence.period} steps (0, {sequence.period}, ...)"
                )
            if t + ahead >= stored:
                raise InvalidInsert(
                    f"episode {episode_id}: item {t} needs steps {t} to {t + ahead} ({reach}), "
                    f"only steps 0..{stored - 1} are stored"
                )
            next_item = t + 1

    def _open_episode(self, episode_id: int) -> StoredEpisode:
        episode = StoredEpisode(episode_id)
        self._episodes[episode_id] = episode
        self.episodes_started += 1
        return episode

    @property
    def codebook(self):
        """The coded field's codebook, whatever its codec (None: no coded field)."""
        return self.row_store.codebook if self.row_store is not None else None

    def _store(self, episode: StoredEpisode, chunk: Chunk) -> None:
        if self.row_store is not None:
            self.row_store.count(chunk.rows, 1)
        episode.chunks.append(chunk)
        episode.firsts.append(chunk.first_step)
        episode.next_step = chunk.end
        self.chunks_stored += 1
        self.stored_bytes += chunk.nbytes
        self.raw_bytes += self._raw_bytes(chunk)

    def _raw_bytes(self, chunk: Chunk) -> int:
        """What a chunk holds once decompressed."""
        sig = self.signature
        held = [f for f in sig.fields if f.name == sig.coded or chunk.values is not None]
        return sum(f.nbytes(chunk.steps) for f in held)

    def _add_items(self, episode: StoredEpisode, items: list[int], priorities=None) -> int:
        """Append ``items`` (rising steps) of ``episode`` with ``priorities`` (None: each the
        largest seen); a full table first deletes, for each item it has no room for, the item
        its remover picks (fifo: the oldest, all at once). Returns deletes."""
        steps = np.asarray(items, dtype=np.int64)
        given = None if priorities is None else np.asarray(priorities, dtype=np.float64)
        deleted = done = 0
        while done < len(steps):
            if self._ring.size == self.config.max_size:
                room = len(steps) - done if self.config.remover == "fifo" else 1
                for _ in range(min(room, self._ring.size)):
                    self._evict()
                    deleted += 1
            take = min(len(steps) - done, self.config.max_size - self._ring.size)
            part = slice(done, done + take)
            self._place(episode, steps[part], None if given is None else given[part])
            done += take
        return deleted

    def _place(self, episode: StoredEpisode, steps: np.ndarray, priorities) -> None:
        """Items ``steps`` of ``episode`` into the ring: the chunks they read gain a reference
        each, their fields are copied out of the chunks, and a chunk whose last step's item is
        among them lets its fields go (no later item reads them)."""
        default = self.priorities.max_seen
        positions = self._ring.append(episode, steps, default if priorities is None else priorities)
        sig = self.signature
        first, last = sig.steps_of(steps)
        for i in episode.chunk_range(int(first[0]), int(last[-1])):
            chunk = episode.chunks[i]
            # items whose steps first..last meet the chunk's
            chunk.refs += max(
                0, np.searchsorted(first, chunk.end) - np.searchsorted(last, chunk.first_step)
            )
            if chunk.values is None or sig.sequence:  # a sequence's steps stay in the chunk
                continue
            for j in range(sig.horizon):  # the items whose step t + j the chunk holds
                a, b = np.searchsorted(steps, (chunk.first_step - j, chunk.end - j))
                if a == b:
                    continue
                rows = steps[a:b] + j - chunk.first_step
                for name, column in self._ring.fields.items():
                    into = column if sig.horizon == 1 else column[:, j]
                    into[positions[a:b]] = chunk.values[name][rows]
            at = np.searchsorted(steps, chunk.end - 1)
            if at < len(steps) and steps[at] == chunk.end - 1:  # its last step's item
                self.stored_bytes -= chunk.nbytes
                self.raw_bytes -= self._raw_bytes(chunk)
                chunk.values = None
                self.stored_bytes += chunk.nbytes
                self.raw_bytes += self._raw_bytes(chunk)
        episode.next_item = int(steps[-1]) + 1

    def _evict(self) -> None:
        """Delete the item that the table's remover picks."""
        if self.config.remover == "fifo":
            self._delete_oldest()
        else:
            self._delete(int(self._select(self.config.remover, 1)[0][0]))

    def _delete_oldest(self) -> None:
        self._delete(self._ring.oldest())
        self._ring.drop_head()

    def _delete(self, position: int) -> None:
        episode, t = self._ring.remove(position)
        for i in episode.chunk_range(*self.signature.steps_of(t)):
            episode.chunks[i].refs -= 1
        self._release(episode)

    def _release(self, episode: StoredEpisode) -> None:
        """Free the leading chunks that no item references and no future item can."""
        # A future item t' >= next_item reads steps from max(0, t' - stack + 1) on.
        still_needed = self.signature.steps_of(episode.next_item)[0]
        while episode.chunks:
            chunk = episode.chunks[0]
            if chunk.refs or (not episode.ended and chunk.end > still_needed):
                break
            episode.chunks.pop(0)
            episode.firsts.pop(0)
            if self.row_store is not None:
                self.row_store.count(chunk.rows, -1)
            self.stored_bytes -= chunk.nbytes
            self.raw_bytes -= self._raw_bytes(chunk)
            self.chunks_stored -= 1
        if episode.ended and not episode.chunks:
            del self._episodes[episode.id]

    # --- sampling ----------------------------------------------------------------------------

    def draw(self, batch_size: int, timeout: float = 10.0) -> "Draw":
        """``try_draw``, waiting for the rate limiter up to ``timeout`` s."""
        drawn = None

        def ready() -> bool:
            nonlocal drawn
            drawn = self.try_draw(batch_size)
            return drawn is not None

        with self._cond:
            self.limiter.wait(ready, timeout, False)
        return drawn

    def try_draw(self, batch_size: int) -> "Draw | None":
        """Draw ``batch_size`` items by the table's sampler if the rate limiter admits them now
        (None if not), for ``assemble``; never waits. A batch draws with replacement, and items
        spent (max_times_sampled) go after it; a deterministic sampler (fifo, lifo, a heap)
        with max_times_sampled draws one item at a time, so that a spent one goes at once, and
        only a batch that the items' samples left can fill (None until then)."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        with self._cond:
            if not self.limiter.can_sample(batch_size):
                return None
            kind = self.config.sampler
            draws, deleted = [], 0
            one_by_one = kind in DETERMINISTIC and self.config.max_times_sampled
            if one_by_one and self._samples_left(batch_size) < batch_size:
                return None  # the batch would spend every item first: wait for more
            for _ in range(batch_size if one_by_one else 1):
                positions, probabilities = self._select(kind, 1 if one_by_one else batch_size)
                draws.append(self._read_plan(positions, probabilities))
                deleted += self._count_samples(positions)
            self.limiter.record(samples=batch_size, deletes=deleted)
            return draws[0] if len(draws) == 1 else Draw.joined(draws)

    def _samples_left(self, wanted: int) -> int:
        """The samples the items allow before max_times_sampled deletes them (or ``wanted``+)."""
        ring = self._ring
        if ring.size >= wanted:  # each allows one more at least
            return ring.size
        return int((self.config.max_times_sampled - ring.times_sampled[ring.live()]).sum())

    def _select(self, kind: str, count: int) -> tuple[np.ndarray, np.ndarray]:
        """(positions, probabilities) of ``count`` items picked by selector ``kind``."""
        if kind == "prioritized":
            drawn = self.priorities.draw(count, self._rng)
            if drawn is not None:
                return drawn
        if kind in ("uniform", "prioritized"):  # prioritized with every priority 0: uniform
            return self._ring.uniform(count, self._rng), np.full(count, 1.0 / self._ring.size)
        if kind == "fifo":
            position = self._ring.oldest()
        elif kind == "lifo":
            position = self._ring.newest()
        else:
            position = self.priorities.top(kind)
        return np.full(count, position), np.ones(count)

    def _count_samples(self, positions: np.ndarray) -> int:
        """Count the samples of each item; delete those sampled max_times_sampled times."""
        limit = self.config.max_times_sampled
        if not limit:
            return 0
        np.add.at(self._ring.times_sampled, positions, 1)
        spent = np.unique(positions[self._ring.times_sampled[positions] >= limit])
        for position in spent.tolist():
            self._delete(position)
        return len(spent)

    def _read_plan(self, positions: np.ndarray, probabilities=None) -> "Draw":
        """What the items at ``positions`` read: the pieces of chunks that hold their windows'
        rows or a sequence's steps (``reads.py``) and their fields; drawn with
        ``probabilities``, also what a batch carries of each (spec.SAMPLE_INFO)."""
        pieces = []
        if self.row_store is not None:
            pieces = row_pieces(self._ring, self.signature, positions)
        fields = {name: column[positions] for name, column in self._ring.fields.items()}
        if self.signature.sequence is not None:
            length = self.signature.sequence.length
            pieces, fields[MASK] = reads.sequence_pieces(self._ring, length, positions)
        if probabilities is not None:
            fields["key"] = self._ring.keys_at(positions)
            fields["probability"] = probabilities
            fields["priority"] = self.priorities.of(positions)
            fields["table_size"] = np.full(len(positions), self._ring.size, np.int64)
        forms = self.row_store.held() if self.row_store is not None else frozenset()
        return Draw(len(positions), pieces, fields, forms)

    def parts(self, draw: "Draw") -> BatchParts:
        """The stored bytes that drawn items read, as memoryviews into the chunks in item order
        (no lock: chunks are immutable): joined, each item's stack + horizon rows, each in its
        chunk's form. Nothing is copied here."""
        parts, pieces, rows = BatchParts(), draw.pieces, draw.items * self.signature.window
        if self.signature.sequence is not None:  # the coded field's rows of the real steps
            if self.row_store is None:
                return parts
            pieces = [(chunk.rows, a, b) for chunk, a, b in pieces if chunk is not None]
            rows = int(np.count_nonzero(draw.fields[MASK]))
        for coded, a, b in pieces:
            coded.add_to(parts, a, b)
        parts.add_forms(pieces, draw.forms, rows)
        return parts

    def sequence_views(self, draw: "Draw") -> dict[str, list[memoryview]]:
        """A sequence table's drawn fields as memoryviews (``reads.sequence_views``); empty for
        other tables."""
        return reads.sequence_views(draw, self._padding) if self.signature.sequence else {}

    def assemble(self, draw: "Draw") -> CodedBatch:
        """The drawn items as one CodedBatch (``parts`` joined; a sequence table's raw fields
        as arrays)."""
        sig = self.signature
        fields = dict(draw.fields)
        for name, views in self.sequence_views(draw).items():
            f, length = sig.field(name), sig.sequence.length
            joined = np.frombuffer(bytearray().join(views), f.dtype)
            fields[name] = joined.reshape(draw.items, length, *f.shape)
        return CodedBatch.joined(self.parts(draw), draw.items, sig.window, fields, sig.horizon)

    def live_items(self, batch: int = 4096) -> list[tuple[list[tuple[int, int]], "Draw"]]:
        """Every live item, oldest first, ``batch`` at a time: (episode id, step t) of each, and
        what they read (for ``assemble``), taken at one instant."""
        with self._cond:
            positions = self._ring.live()
            found = []
            for start in range(0, len(positions), batch):
                part = positions[start : start + batch]
                keys = [(self._ring.episode[p].id, int(self._ring.step[p])) for p in part]
                found.append((keys, self._read_plan(part)))
            return found

    # --- priorities -------------------------------------------------------------------------

    def mutate_priorities(self, keys, priorities, deletes=()) -> tuple[int, int, int]:
        """Set the priorities of the items of ``keys``, then delete the items of ``deletes``;
        keys the table does not hold (deleted already) are skipped and counted. ValueError for
        a priority that is not a finite number >= 0, before any change. Returns (updated,
        deleted, unknown)."""
        keys = np.asarray(keys, dtype=np.int64).reshape(-1)
        priorities = np.asarray(priorities, dtype=np.float64).reshape(-1)
        if len(keys) != len(priorities):
            raise ValueError(f"{len(priorities)} priorities for {len(keys)} keys: give one each")
        check_priorities(priorities)
        deletes = np.asarray(deletes, dtype=np.int64).reshape(-1)
        with self._cond:
            positions = self._ring.positions_of(keys)
            found = positions >= 0
            self.priorities.set(positions[found], priorities[found])
            updated, doomed = int(found.sum()), []
            if len(deletes):
                doomed = self._ring.positions_of(deletes)
                doomed = np.unique(doomed[doomed >= 0]).tolist()
                for position in doomed:
                    self._delete(position)
                self.limiter.record(deletes=len(doomed))
            unknown = len(keys) - updated + len(deletes) - len(doomed)
            self.priority_updates += updated
            self.deleted_by_key += len(doomed)
            self.unknown_keys += unknown
            return updated, len(doomed), unknown

    # --- the rest ----------------------------------------------------------------------------

    @property
    def size(self) -> int:
        return self._ring.size

    @property
    def max_item_bytes(self) -> int:
        """The most one sampled item adds to a response: its stack + horizon rows in their
        forms at worst (``RowStore.worst_row_bytes``) and its other fields; a sequence's
        fields (its coded one's rows at worst) and mask."""
        sig = self.signature
        length = sig.sequence.length if sig.sequence else 0  # and the mask's bytes
        rows = (length or sig.window) * self.row_store.worst_row_bytes() if self.row_store else 0
        others = sum(f.nbytes(length or sig.horizon) for f in sig.fields if f.name != sig.coded)
        return rows + length + others

    def stats(self) -> dict:
        """Counters that explain the table's behaviour, as plain numbers."""
        with self._cond:
            rl, c = self.limiter, self.limiter.config
            return {
                "name": self.config.name,
                "size": self._ring.size,
                "max_size": self.config.max_size,
                "inserts": rl.inserts,
                "samples": rl.samples,
                "deletes": rl.deletes,
                "samples_per_insert": c.samples_per_insert,
                "min_size_to_sample": c.min_size_to_sample,
                "min_diff": c.min_diff,
                "max_diff": c.max_diff,
                "blocked_insert_seconds": rl.blocked_insert_seconds,
                "blocked_sample_seconds": rl.blocked_sample_seconds,
                "waiting_inserts": rl.waiting_inserts,
                "waiting_samples": rl.waiting_samples,
                "stored_bytes": self.stored_bytes,
                "raw_bytes": self.raw_bytes,
                "chunks": self.chunks_stored,
                "episodes": len(self._episodes),
                "episodes_started": self.episodes_started,
                "duplicate_chunks": self.duplicate_chunks,
                "duplicate_items": self.duplicate_items,
                "episodes_lost": self.episodes_lost,
                "storage": field_storage(self.signature, self.row_store, self.size, self.raw_bytes),
                "codebook_values": self.codebook.size if self.codebook else 0,
                "escaped_values": self.codebook.escaped if self.codebook else 0,
                "insertable_now": rl.insertable(),
                "sampleable_now": rl.sampleable(),
                "stack": self.signature.stack,
                "horizon": self.signature.horizon,
                "sequence_length": self.signature.sequence.length if self.signature.sequence else 0,
                "sequence_period": self.signature.sequence.period if self.signature.sequence else 0,
                "stacked": self.signature.stacked or "",
                "fields": self.signature.described(),
                "sampler": self.config.sampler,
                "remover": self.config.remover,
                "priority_exponent": self.config.priority_exponent,
                **dict(
                    zip(
                        ("priority_min", "priority_mean", "priority_max"),
                        self.priorities.summary(self._ring.live()),
                        strict=True,
                    )
                ),
                "priority_updates": self.priority_updates,
                "deleted_by_key": self.deleted_by_key,
                "unknown_keys": self.unknown_keys,
            }

    def reset(self) -> None:
        """Drop every item, chunk and episode and zero the limiter's counters."""
        with self._cond:
            self._ring.reset()
            self._episodes.clear()  # the codebook stays: it only grows
            if self.row_store is not None:
                self.row_store.clear_counts()
            self.stored_bytes = self.raw_bytes = self.chunks_stored = 0
            rl = self.limiter
            rl.inserts = rl.samples = rl.deletes = 0
            self._cond.notify_all()

    def snapshot(self) -> dict:
        """Everything a checkpoint needs, taken at one instant (chunks are immutable)."""
        with self._cond:
            rl = self.limiter
            positions = self._ring.live()
            item_episodes = np.array([self._ring.episode[p].id for p in positions], np.int64)
            return {
                "name": self.config.name,
                "layout": self.signature.layout(),
                "inserts": rl.inserts,
                "samples": rl.samples,
                "deletes": rl.deletes,
                "episodes_started": self.episodes_started,
                "codebook": self.codebook.values() if self.codebook else np.zeros(0, np.uint8),
                "escaped_values": self.codebook.escaped if self.codebook else 0,
                "row_form": self.row_store.chosen if self.row_store else None,
                "episodes": [
                    {
                        "id": e.id,
                        "next_step": e.next_step,
                        "next_item": e.next_item,
                        "ended": e.ended,
                        "abandoned": e.abandoned,
                        "chunks": [(c.first_step, c.steps, c.rows, c.values) for c in e.chunks],
                    }
                    for e in self._episodes.values()
                ],
                "items": (
                    item_episodes,
                    self._ring.step[positions].copy(),
                    self._ring.times_sampled[positions].copy(),
                ),
                "item_fields": {n: c[positions].copy() for n, c in self._ring.fields.items()},
                "item_selection": {
                    "key": self._ring.keys_at(positions),
                    "priority": self.priorities.of(positions),
                    "tick": self.priorities.saved_ticks(positions),
                },
                "next_key": self._ring.next_key,
                "max_priority": self.priorities.max_seen,
            }

    def restore(self, snap: dict) -> None:
        """Replace the contents with a snapshot's: items in their FIFO order, counters as saved."""
        with self._cond:
            self.reset()
            if self.row_store is not None:
                self.row_store.restore(
                    snap["codebook"], snap["escaped_values"], snap.get("row_form")
                )
            for saved in snap["episodes"]:
                episode = self._open_episode(saved["id"])
                for first_step, steps, rows, values in saved["chunks"]:
                    self._store(episode, Chunk(first_step, steps, rows, values))
            episodes, steps, times = snap["items"]
            runs = np.flatnonzero(np.diff(episodes)) + 1  # where another episode's items begin
            for ids, run in zip(np.split(episodes, runs), np.split(steps, runs), strict=True):
                if len(run):
                    self._add_items(self._episodes[int(ids[0])], run)
            held = np.arange(self._ring.slots)  # the items, in order from slot 0
            if self.config.max_times_sampled:
                self._ring.times_sampled[held] = times
            for name, column in self._ring.fields.items():  # chunks may have let theirs go
                column[held] = snap["item_fields"][name]
            saved = snap.get("item_selection")  # older checkpoints: keys in order, priority 1
            keys = self._ring.keys_at(held) if saved is None else saved["key"]
            self._ring.restore_keys(keys, snap.get("next_key", self._ring.next_key))
            if saved is not None:
                self.priorities.restore(held, saved["priority"], saved["tick"])
            self.priorities.max_seen = snap.get("max_priority", 1.0)
            for saved in snap["episodes"]:
                episode = self._episodes[saved["id"]]
                episode.next_step, episode.next_item = saved["next_step"], saved["next_item"]
                episode.ended = saved["ended"]
                episode.abandoned = saved.get("abandoned", False)  # older checkpoints lack it
            rl = self.limiter
            rl.inserts, rl.samples, rl.deletes = snap["inserts"], snap["samples"], snap["deletes"]
            self.episodes_started = snap["episodes_started"]
            self._cond.notify_all()

    def on_change(self, listener) -> None:
        """Call ``listener()`` (from whichever thread) whenever waiting calls should look at the
        rate limiter again: the async server's waiters are woken this way."""
        self._cond.listeners.append(listener)

    def close(self) -> None:
        """Cancel every waiting insert and sample; later calls raise Cancelled."""
        with self._cond:
            self.limiter.close()


class _Condition(threading.Condition):
    """A condition that also calls listeners when it notifies all."""

    def __init__(self):
        super().__init__()
        self.listeners: list = []

    def notify_all(self) -> None:
        super().notify_all()
        for listener in self.listeners:
            listener()


@dataclass(eq=False)
class PendingInsert:
    """An insert whose chunk is stored and whose items wait for the rate limiter."""

    episode: StoredEpisode
    items: list[int]
    end_of_episode: bool
    priorities: list[float] | None = None  # one per item; None: the table's default
    created: int = 0

    @property
    def done(self) -> bool:
        return self.created == len(self.items)
