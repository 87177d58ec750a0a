"""The table: windows of steps, padding, FIFO eviction, chunk lifetimes, checks, the limiter."""

import dataclasses
import pathlib

import numpy as np
import pytest

from flappy_dist.replay.chunk_codec import ChunkError, Field, encode_column
from flappy_dist.replay.server import checkpoint, readback
from flappy_dist.replay.server.rate_limiter import Cancelled, DeadlineExceeded
from flappy_dist.replay.server.table import EpisodeLost, InvalidInsert, Table
from flappy_dist.replay.spec import RateLimiterConfig, Signature, TableConfig
from flappy_dist.replay.storage.codebook import Codebook

STACK = 4
SIGNATURE = Signature(
    (
        Field("obs", np.float32, (180,)),
        Field("action", np.int64),
        Field("reward", np.float32),
        Field("terminal", bool),
    ),
    stacked="obs",
    stack=STACK,
)


def make_table(max_size=1000, limiter=None, seed=0, max_times_sampled=0, codec="auto"):
    limiter = limiter or RateLimiterConfig.min_size(1)
    obs = dataclasses.replace(SIGNATURE.fields[0], codec=codec)
    signature = dataclasses.replace(SIGNATURE, fields=(obs, *SIGNATURE.fields[1:]))
    config = TableConfig(
        "experience", max_size, limiter, signature, max_times_sampled=max_times_sampled
    )
    return Table(config, seed=seed)


def steps_of(episode, first, n, length):
    """Steps whose contents say which episode and step they are."""
    k = np.arange(first, first + n)
    return {
        "obs": np.repeat((episode * 1000 + k).astype(np.float32)[:, None], 180, axis=1),
        "action": k.astype(np.int64),
        "reward": (k * 0.5).astype(np.float32),
        "terminal": k == length - 1,
    }


def columns(values):
    return {f.name: encode_column(f, values[f.name]) for f in SIGNATURE.fields}


def insert_episode(table, episode, length, chunk, end=True):
    """An episode of ``length`` transitions (length + 1 observations) in chunks of ``chunk``."""
    for first in range(0, length + 1, chunk):
        n = min(chunk, length + 1 - first)
        items = [t for t in range(first - 1, first + n - 1) if t >= 0]
        table.insert(
            episode,
            first,
            n,
            columns(steps_of(episode, first, n, length)),
            items,
            end_of_episode=end and first + n == length + 1,
            timeout=1,
        )


def check_batch(batch, lengths):
    """Every sampled item is the transition its action names, with windows padded by step 0."""
    for i in range(len(batch["action"])):
        episode = int(batch["obs"][i, -1, 0]) // 1000
        t = int(batch["action"][i])
        window = np.maximum(np.arange(t - STACK + 1, t + 2), 0)
        np.testing.assert_array_equal(batch["obs"][i, :, 0], episode * 1000 + window[:-1])
        np.testing.assert_array_equal(batch["next_obs"][i, :, 0], episode * 1000 + window[1:])
        assert batch["reward"][i] == t * 0.5
        assert batch["terminal"][i] == (t == lengths[episode] - 1)


@pytest.mark.parametrize("chunk", [1, 3, 5, 64])
def test_items_are_the_transitions_with_padded_windows(chunk):
    table = make_table()
    lengths = {1: 9, 2: 30, 3: 2}
    for episode, length in lengths.items():
        insert_episode(table, episode, length, chunk)
    assert table.size == sum(lengths.values())  # every transition, the first ones included
    batch = readback.sample(table, 500, timeout=1)
    assert batch["obs"].shape == (500, STACK, 180) and batch["obs"].dtype == np.float32
    assert batch["next_obs"].shape == (500, STACK, 180)
    assert batch["action"].shape == (500,) and batch["terminal"].dtype == bool
    check_batch(batch, lengths)
    seen = {
        (int(o[-1, 0]) // 1000, int(a)) for o, a in zip(batch["obs"], batch["action"], strict=True)
    }
    assert len(seen) == sum(lengths.values())  # uniform over all 41 items: 500 draws see each


def test_fifo_eviction_keeps_the_newest_items_and_frees_their_chunks():
    table = make_table(max_size=10)
    insert_episode(table, 1, 40, chunk=4)
    stats = table.stats()
    assert (stats["size"], stats["inserts"], stats["deletes"]) == (10, 40, 30)
    batch = readback.sample(table, 200, timeout=1)
    assert set(batch["action"].tolist()) == set(range(30, 40))
    check_batch(batch, {1: 40})
    # Items 30..39 read steps 27..40: chunks [24..27] to [40]; the older ones are freed.
    assert stats["chunks"] == 5 and stats["episodes"] == 1


def test_an_episode_is_freed_when_its_last_item_goes():
    table = make_table(max_size=5)
    insert_episode(table, 1, 12, chunk=4)
    insert_episode(table, 2, 20, chunk=4)
    stats = table.stats()
    assert stats["episodes"] == 1 and stats["episodes_started"] == 2
    assert stats["stored_bytes"] > 0 and stats["raw_bytes"] > stats["stored_bytes"]


def test_chunks_of_an_open_episode_wait_for_its_future_items():
    table = make_table(max_size=2)
    table.insert(1, 0, 6, columns(steps_of(1, 0, 6, 100)), items=[0, 1, 2, 3, 4], timeout=1)
    table.insert(1, 6, 1, columns(steps_of(1, 6, 1, 100)), items=[5], timeout=1)
    check_batch(
        readback.sample(table, 50, timeout=1), {1: 100}
    )  # item 5 reads steps 2..6 of chunk 1


def stats_without_time(table):
    stats = table.stats()
    return {k: v for k, v in stats.items() if not k.endswith("seconds")}


@pytest.mark.parametrize(
    "change, error, message",
    [
        (lambda c: c.pop("reward"), InvalidInsert, "fields .'action', 'obs', 'terminal'."),
        (lambda c: c.update(extra=c["reward"]), InvalidInsert, "the signature has"),
        (lambda c: c.update(obs=c["obs"][:-8]), ChunkError, "'obs'"),
        (
            lambda c: c.update(
                action=encode_column(Field("action", np.int64), np.zeros(2, np.int64))
            ),
            ChunkError,
            "'action': the frame declares 16 bytes",
        ),
    ],
)
def test_a_bad_chunk_leaves_the_table_untouched(change, error, message):
    table = make_table()
    insert_episode(table, 1, 5, chunk=3, end=False)
    before = stats_without_time(table)
    cols = columns(steps_of(1, 6, 3, 20))
    change(cols)
    with pytest.raises(error, match=message):
        table.insert(1, 6, 3, cols, items=[5, 6, 7], timeout=1)
    assert stats_without_time(table) == before


@pytest.mark.parametrize(
    "first, items, message",
    [
        (6, [3], "item 3 comes after item 4"),
        (6, [5, 5], "item 5 comes after item 5"),
        (
            6,
            [8],
            r"item 8 needs steps 8 to 9 \(the table.s horizon is 1\), only steps 0..8 are stored",
        ),
    ],
)
def test_items_and_steps_must_follow_the_episode(first, items, message):
    table = make_table()
    insert_episode(table, 1, 5, chunk=3, end=False)
    before = stats_without_time(table)
    with pytest.raises(InvalidInsert, match=message):
        table.insert(1, first, 3, columns(steps_of(1, first, 3, 20)), items=items, timeout=1)
    assert stats_without_time(table) == before


def test_an_ended_episode_takes_nothing_more():
    table = make_table()
    insert_episode(table, 1, 5, chunk=3)
    with pytest.raises(InvalidInsert, match="episode 1 has ended") as caught:
        table.insert(1, 6, 1, columns(steps_of(1, 6, 1, 20)), items=[5], timeout=1)
    assert not isinstance(caught.value, EpisodeLost)


def test_a_resent_chunk_is_stored_once_and_creates_only_its_missing_items():
    table = make_table()
    insert_episode(table, 1, 8, chunk=3, end=False)  # steps 0..8, items 0..7
    before = stats_without_time(table)
    # steps 3..5 again, as a writer resends after a reconnect: nothing new
    assert table.insert(1, 3, 3, columns(steps_of(1, 3, 3, 20)), [2, 3, 4], timeout=1) == 0
    after = stats_without_time(table)
    assert (after["duplicate_chunks"], after["duplicate_items"]) == (1, 3)
    for key in ("size", "inserts", "chunks", "stored_bytes"):
        assert after[key] == before[key]
    # a chunk stored whose items were cut short: only the missing one is created
    table.insert(1, 9, 3, columns(steps_of(1, 9, 3, 20)), [], timeout=1)
    assert table.insert(1, 9, 3, columns(steps_of(1, 9, 3, 20)), [8, 9, 10], timeout=1) == 3
    assert table.size == 11 and table.stats()["duplicate_items"] == 3
    with pytest.raises(InvalidInsert, match="overlaps the stored steps 0..11"):
        table.insert(1, 10, 3, columns(steps_of(1, 10, 3, 20)), [], timeout=1)
    check_batch(readback.sample(table, 200, timeout=1), {1: 8})


def test_an_insert_resent_while_the_first_still_waits_creates_its_items_once():
    """A writer whose link broke reconnects and resends a chunk while the server still holds
    the first stream's insert of it, waiting for the rate limiter (the old stream lingers
    until keepalive gives up on it): whichever creates the items first, they exist once."""
    for first_wins in (False, True):
        table = make_table()
        insert_episode(table, 1, 5, chunk=3, end=False)  # steps 0..5, items 0..4
        chunk = (1, 6, 3, columns(steps_of(1, 6, 3, 20)), [5, 6, 7])
        lingering = table.begin_insert(*chunk)  # its items await the limiter
        resent = table.begin_insert(*chunk)
        before = table.stats()["inserts"]
        for pending in (lingering, resent) if first_wins else (resent, lingering):
            assert table.advance(pending)
            table.finish(pending)
        stats = table.stats()
        assert stats["inserts"] - before == 3 and table.size == 8
        assert (stats["duplicate_chunks"], stats["duplicate_items"]) == (1, 3)
        keys = [(e, t) for e, t, _ in readback.digests(table)]
        assert keys == [(1, t) for t in range(8)]


def test_a_chunk_past_a_gap_or_of_an_abandoned_episode_is_lost():
    """What a writer meets after the server restarted from an older checkpoint, or stayed
    away past the server's grace: EpisodeLost, the table untouched but for the count."""
    table = make_table()
    insert_episode(table, 1, 5, chunk=3, end=False)  # steps 0..5 stored
    before = stats_without_time(table)
    with pytest.raises(EpisodeLost, match="starts at step 9, but this table holds steps 0..5"):
        table.insert(1, 9, 3, columns(steps_of(1, 9, 3, 20)), [8, 9, 10], timeout=1)
    with pytest.raises(EpisodeLost, match="starts at step 3, but this table holds steps 0..-1"):
        table.insert(2, 3, 3, columns(steps_of(2, 3, 3, 20)), [3, 4], timeout=1)  # unknown
    assert table.open_episodes() == [1]
    table.end_episode(1)  # its writer went away for good
    with pytest.raises(EpisodeLost, match="ended when its writer went away"):
        table.insert(1, 6, 3, columns(steps_of(1, 6, 3, 20)), [5, 6, 7], timeout=1)
    after = stats_without_time(table)
    assert after.pop("episodes_lost") == 3 and before.pop("episodes_lost") == 0
    assert after == before and table.open_episodes() == []


def test_the_paper_limiter_stops_an_unsampled_table_at_1100_items():
    table = make_table(
        max_size=5000, limiter=RateLimiterConfig.sample_to_insert_ratio(32, 1000, 3200)
    )
    cols = columns(steps_of(1, 0, 1201, 5000))
    with pytest.raises(DeadlineExceeded) as caught:
        table.insert(1, 0, 1201, cols, items=list(range(1200)), timeout=0.2)
    assert caught.value.inserted == 1100 and table.size == 1100
    assert table.stats()["blocked_insert_seconds"] > 0.15  # most of the 0.2 s timeout
    readback.sample(table, 6400, timeout=1)  # the most the error buffer allows now
    with pytest.raises(DeadlineExceeded, match="sample waited 0.1 s"):
        readback.sample(table, 1, timeout=0.1)


def test_sampling_waits_for_min_size_and_close_cancels():
    table = make_table(limiter=RateLimiterConfig.min_size(10))
    insert_episode(table, 1, 9, chunk=5)
    with pytest.raises(DeadlineExceeded):
        readback.sample(table, 1, timeout=0.05)
    table.close()
    with pytest.raises(Cancelled):
        readback.sample(table, 1, timeout=1)


def test_items_sampled_max_times_sampled_times_are_deleted():
    table = make_table(max_times_sampled=1)
    insert_episode(table, 1, 10, chunk=4)
    seen = [int(readback.sample(table, 1, timeout=1)["action"][0]) for _ in range(10)]
    assert sorted(seen) == list(range(10))  # each item once, then gone
    stats = table.stats()
    assert (stats["size"], stats["deletes"], stats["samples"]) == (0, 10, 10)
    assert stats["chunks"] == 0 and stats["episodes"] == 0  # everything freed
    with pytest.raises(DeadlineExceeded):
        readback.sample(table, 1, timeout=0.05)


def test_a_fifo_batch_larger_than_the_samples_its_items_have_left_waits_for_more():
    """fifo with max_times_sampled 2 draws one item at a time, each deleted when spent: 3
    items allow 6 samples; a batch of 7 waits (it used to spin on an empty ring for ever,
    holding the server's event loop), one of 6 takes each item twice, oldest first."""
    config = TableConfig(
        "experience", 100, RateLimiterConfig.min_size(1), SIGNATURE, sampler="fifo",
        max_times_sampled=2,
    )  # fmt: skip
    table = Table(config, seed=0)
    insert_episode(table, 1, 3, chunk=4)
    with pytest.raises(DeadlineExceeded):
        readback.sample(table, 7, timeout=0.2)
    assert table.stats()["samples"] == 0
    batch = readback.sample(table, 6, timeout=1)
    assert batch["action"].tolist() == [0, 0, 1, 1, 2, 2]
    assert table.stats()["size"] == 0


def test_fifo_and_max_times_sampled_together_keep_max_size_live_items():
    table = make_table(max_size=6, max_times_sampled=3, seed=1)
    rng = np.random.default_rng(0)
    first, sampled_away = 0, False
    for _ in range(40):  # enough to wrap and compact the ring many times
        n = int(rng.integers(1, 5))
        items = list(range(max(0, first - 1), first + n - 1))
        table.insert(1, first, n, columns(steps_of(1, first, n, 10**6)), items, timeout=1)
        first += n
        if table.size:
            check_batch(readback.sample(table, int(rng.integers(1, 4)), timeout=1), {1: 10**6})
        stats = table.stats()
        assert stats["size"] <= 6 and stats["size"] == stats["inserts"] - stats["deletes"]
        sampled_away |= stats["inserts"] >= 6 and stats["size"] < 6  # not by FIFO
    assert sampled_away


@pytest.mark.parametrize("codec", ["codebook", "lz4", "raw", "auto"])
def test_rows_in_every_form_survive_a_checkpoint(tmp_path, codec):
    """Windows across chunk edges, in every form: rows coded against a codebook that filled (a
    small one: the later chunks escape, so they are stored raw), lz4 rows, raw rows: the same
    items before and after a checkpoint file is written, read and restored."""
    lengths = {e: 150 + e for e in range(1, 11)}
    table = make_table(max_size=5000, codec=codec)
    if codec == "codebook":
        table.row_store.codebook = Codebook(np.float32, 180, capacity=400)
    for episode, length in lengths.items():
        insert_episode(table, episode, length, chunk=20)
    stats = table.stats()
    forms = table.row_store.chunks
    if codec == "codebook":
        assert stats["codebook_values"] == 400 and stats["escaped_values"] > 0
        assert forms["codebook"] > 0 and forms["raw"] > 0
    else:
        assert forms[{"auto": "lz4"}.get(codec, codec)] == stats["chunks"]
    assert stats["storage"]["obs"]["stored_bytes"] <= stats["storage"]["obs"]["raw_bytes"]
    check_batch(readback.sample(table, 3000, timeout=1), lengths)
    path = checkpoint.write(tmp_path, [table.snapshot()], (0, b"", {}))
    (snap,), _ = checkpoint.read(path)
    restored = make_table(max_size=5000, codec=codec)
    restored.restore(snap)
    assert stats_without_time(restored) == stats_without_time(table)
    check_batch(readback.sample(restored, 3000, timeout=1), lengths)


@pytest.mark.parametrize("codec", ["auto", "lz4", "raw"])
def test_a_format_3_checkpoint_restores_into_a_table_of_any_codec(codec):
    """tests/data/format3-table.fdckpt, written by 9fe6a99 (every chunk coded against the
    codebook, the arrays unprefixed): its items come back exactly in a table of any codec,
    and new episodes stored in that codec's form are sampled beside them."""
    path = pathlib.Path(__file__).with_name("data") / "format3-table.fdckpt"
    (snap,), _ = checkpoint.read(path)
    table = make_table(codec=codec)
    table.restore(snap)
    assert table.size == 60 and table.row_store.chunks["codebook"] == 8
    check_batch(readback.sample(table, 500, timeout=1), {1: 30, 2: 30})
    insert_episode(table, 3, 40, chunk=8)
    new_form = {"auto": "lz4"}.get(codec, codec)  # these steps' values repeat: lz4 wins
    assert table.row_store.chunks[new_form] == 6
    check_batch(readback.sample(table, 2000, timeout=1), {1: 30, 2: 30, 3: 40})
