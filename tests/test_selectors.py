"""Reverb's selectors on our tables: prioritized draws at p^a / sum p^a (a chi-square test),
heaps give the extreme item, removers evict in their order, priorities follow their items
through compaction, mutation and a checkpoint; over gRPC, batches carry what importance
weights need and MutatePriorities refuses what it must."""

import math

import numpy as np
import pytest
from replay_helpers import ServerProcess, hold, step_obs
from test_table import SIGNATURE, columns, steps_of

from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.priority_stream import PriorityStream
from flappy_dist.replay.protocol import ReplayError
from flappy_dist.replay.sampler import Sampler
from flappy_dist.replay.server.process import ReplayServer
from flappy_dist.replay.server.selectors import Priorities
from flappy_dist.replay.server.table import InvalidInsert, Table
from flappy_dist.replay.server.trees import COMPILED, ExtremeTree, SumTree
from flappy_dist.replay.spec import RateLimiterConfig, TableConfig
from flappy_dist.replay.writer import Writer


def make_table(sampler="uniform", remover="fifo", max_size=1000, exponent=1.0, **config):
    limiter = RateLimiterConfig.min_size(1)
    return Table(
        TableConfig(
            "experience",
            max_size,
            limiter,
            SIGNATURE,
            sampler=sampler,
            remover=remover,
            priority_exponent=exponent,
            **config,
        ),
        seed=0,
    )


def insert(table, episode, priorities, length=None):
    """An episode whose item t has priorities[t] (None: the table's default); its action is
    t and its reward t * 0.5 (test_table's steps), so a sampled item says which it is."""
    length = length or len(priorities)
    given = None if priorities[0] is None else list(priorities)
    table.insert(
        episode, 0, length + 1, columns(steps_of(episode, 0, length + 1, length)),
        list(range(length)), end_of_episode=True, timeout=1, priorities=given,
    )  # fmt: skip


def live_keys(table) -> list[int]:
    return table.snapshot()["item_selection"]["key"].tolist()


def drawn(table, count):
    draw = table.try_draw(count)
    return draw.fields  # action (the item's step t), key, probability, priority, table_size


def chi_square_bound(df: int, z: float = 3.72) -> float:
    """The chi-square value that df degrees of freedom pass with probability 1 - 1e-4
    (Wilson-Hilferty)."""
    return df * (1 - 2 / (9 * df) + z * math.sqrt(2 / (9 * df))) ** 3


@pytest.mark.parametrize("exponent", [0.5, 1.0, 2.0])
def test_prioritized_draws_follow_p_to_the_a(exponent):
    table = make_table("prioritized", exponent=exponent)
    priorities = np.linspace(0.2, 3.0, 40)
    insert(table, 1, priorities)
    expected = priorities**exponent / np.sum(priorities**exponent)
    counts = np.zeros(len(priorities))
    for _ in range(200):  # 200,000 draws
        fields = drawn(table, 1000)
        np.add.at(counts, fields["action"], 1)
        np.testing.assert_allclose(fields["probability"], expected[fields["action"]], rtol=1e-12)
        np.testing.assert_array_equal(fields["priority"], priorities[fields["action"]])
    statistic = np.sum((counts - 200_000 * expected) ** 2 / (200_000 * expected))
    assert statistic < chi_square_bound(len(priorities) - 1), statistic


def test_the_chi_square_test_sees_a_wrong_exponent():
    """The test above can fail: draws at p^1 judged against p^2 are far out."""
    table = make_table("prioritized", exponent=1.0)
    priorities = np.linspace(0.2, 3.0, 40)
    insert(table, 1, priorities)
    counts = np.zeros(len(priorities))
    for _ in range(50):
        np.add.at(counts, drawn(table, 1000)["action"], 1)
    wrong = priorities**2 / np.sum(priorities**2)
    assert np.sum((counts - 50_000 * wrong) ** 2 / (50_000 * wrong)) > chi_square_bound(39)


def test_a_priority_of_zero_is_never_drawn_unless_all_are():
    table = make_table("prioritized", exponent=0.0)  # p^0 is 1, but 0 stays 0 (Reverb's rule)
    insert(table, 1, [0.0, 2.0, 0.0, 5.0])
    assert set(drawn(table, 2000)["action"].tolist()) == {1, 3}
    all_zero = make_table("prioritized")
    insert(all_zero, 1, [0.0, 0.0])
    fields = drawn(all_zero, 4000)
    assert set(fields["action"].tolist()) == {0, 1}  # uniformly, then
    np.testing.assert_array_equal(fields["probability"], 0.5)


def test_uniform_batches_carry_probability_and_table_size():
    table = make_table()
    insert(table, 1, [None] * 10)
    fields = drawn(table, 50)
    np.testing.assert_array_equal(fields["probability"], 0.1)
    np.testing.assert_array_equal(fields["table_size"], 10)
    np.testing.assert_array_equal(fields["priority"], 1.0)  # the default before any other
    np.testing.assert_array_equal(fields["key"], fields["action"])  # keys in insert order


def test_a_uniform_table_keeps_the_priorities_it_is_given():
    """A uniform table holds no priorities while all are the default 1.0 (8 bytes an item);
    the first other one, inserted or mutated, is kept, and so are the defaults before it."""
    table = make_table()
    insert(table, 1, [None] * 10)  # keys 0..9, priority 1.0
    assert table.priorities.values is None
    assert table.mutate_priorities([3], [1.0]) == (1, 0, 0)  # the default: still nothing held
    assert table.priorities.values is None
    insert(table, 2, [2.5] * 5)  # keys 10..14
    assert table.mutate_priorities([4], [0.5]) == (1, 0, 0)
    fields = drawn(table, 2000)
    expected = {**{k: 1.0 for k in range(10)}, 4: 0.5, **{k: 2.5 for k in range(10, 15)}}
    assert dict(zip(fields["key"].tolist(), fields["priority"].tolist(), strict=True)) == {
        k: expected[k] for k in fields["key"].tolist()
    }
    restored = make_table()
    restored.restore(table.snapshot())
    assert restored.stats()["priority_min"] == 0.5 and restored.stats()["priority_max"] == 2.5


@pytest.mark.parametrize("remover", ["fifo", "lifo"])
def test_keys_name_their_items_through_wraps_deletes_compactions_and_a_restore(remover):
    """A fifo table keeps its keys implicit (they follow each other along the ring) until
    deletes by key and a compaction give them gaps; lifo drops its newest slots. Through
    each, every key samples its own item and finds it for MutatePriorities, and no key is
    used twice, also after a checkpoint's restore."""
    table = make_table(remover=remover, max_size=50)
    inserted = 0  # keys go to items in insert order: key k is item k % 20 of its episode

    def add(episode):
        nonlocal inserted
        insert(table, episode, [None] * 20)
        inserted += 20

    def check(table, deleted):
        fields = drawn(table, 4000)
        np.testing.assert_array_equal(fields["action"], fields["key"] % 20)
        keys = set(fields["key"].tolist())
        assert len(keys) == table.size and not keys & deleted
        live = sorted(keys)
        assert table.mutate_priorities(live, [1.0] * len(live)) == (len(live), 0, 0)
        assert table.mutate_priorities(sorted(deleted), [1.0] * len(deleted)) == (
            0, 0, len(deleted),
        )  # fmt: skip
        return live

    for episode in range(1, 4):  # 60 items into 50: the ring wraps
        add(episode)
    live = check(table, set())
    deleted = set(live[10:14])
    assert table.mutate_priorities([], [], deletes=sorted(deleted)) == (0, 4, 0)
    check(table, deleted)
    add(4)  # a full ring with dead slots: compacted
    live = check(table, deleted)
    restored = make_table(remover=remover, max_size=50)
    restored.restore(table.snapshot())
    assert check(restored, deleted) == live
    insert(restored, 5, [None] * 20)
    new_keys = set(drawn(restored, 4000)["key"].tolist()) - set(live)
    assert new_keys and min(new_keys) >= inserted  # none used twice


@pytest.mark.parametrize("kind", ["max_heap", "min_heap"])
def test_heaps_give_the_extreme_item_ties_to_the_earliest(kind):
    table = make_table(kind)
    insert(table, 1, [3.0, 7.0, 1.0, 7.0, 1.0])
    first = 1 if kind == "max_heap" else 2  # of two equal, the one set first
    np.testing.assert_array_equal(drawn(table, 3)["action"], first)
    np.testing.assert_array_equal(drawn(table, 1)["probability"], 1.0)
    extreme = 100.0 if kind == "max_heap" else 0.0
    table.mutate_priorities([4], [extreme])  # key 4 is item 4
    assert drawn(table, 1)["action"][0] == 4


@pytest.mark.parametrize(
    "kind, evicted",
    [
        ("fifo", [0, 1, 2]),  # the oldest first
        ("lifo", [3, 4, 5]),  # the newest: each new item pushes out the one before it
        ("min_heap", [2, 0, 5]),  # the smallest priority first
        ("max_heap", [1, 4, 3]),
    ],
)
def test_removers_evict_in_their_order(kind, evicted):
    priorities = [2.0, 6.0, 1.0, 5.0, 9.0, 0.5, 0.7]
    table = make_table(remover=kind, max_size=4)
    gone = []
    for t, priority in enumerate(priorities):  # one item per episode: item t has key t
        insert(table, 10 + t, [priority], length=1)
        gone.extend(sorted(set(range(t + 1)) - set(live_keys(table)) - set(gone)))
    assert gone == evicted


def test_a_prioritized_remover_evicts_by_weight():
    table = make_table(remover="prioritized", max_size=3)
    insert(table, 1, [0.0, 1.0, 0.0])
    insert(table, 2, [0.0], length=1)  # the only item of weight > 0 goes
    assert live_keys(table) == [0, 2, 3]


def test_fifo_and_lifo_samplers_with_max_times_sampled_give_each_item_once():
    for kind, order in (("fifo", [0, 1, 2, 3]), ("lifo", [3, 2, 1, 0])):
        table = make_table(kind, max_times_sampled=1)
        insert(table, 1, [None] * 4)
        assert drawn(table, 4)["action"].tolist() == order
        assert table.size == 0


def test_priorities_follow_their_items_through_compaction():
    """A lifo remover keeps a ring of twice max_size, compacted as it fills: every item keeps
    its own priority (its step t * 10 here) and key."""
    table = make_table("prioritized", remover="lifo", max_size=50)
    for episode in range(1, 40):
        insert(table, episode, list(np.arange(20) * 10.0 + 1))
    fields = drawn(table, 5000)
    np.testing.assert_array_equal(fields["priority"], fields["action"] * 10.0 + 1)
    assert len(set(live_keys(table))) == table.size == 50


def test_mutations_count_unknown_keys_and_refuse_bad_priorities_before_any_change():
    table = make_table("prioritized", max_size=5)
    insert(table, 1, [1.0] * 8)  # keys 0..7; 0..2 pushed out
    assert table.mutate_priorities([3, 4, 0], [9.0, 0.0, 5.0], deletes=[7, 1]) == (2, 1, 2)
    stats = table.stats()
    assert (stats["priority_updates"], stats["deleted_by_key"], stats["unknown_keys"]) == (2, 1, 2)
    assert (stats["size"], stats["priority_max"], stats["priority_min"]) == (4, 9.0, 0.0)
    for bad in (float("nan"), -1.0, float("inf")):
        with pytest.raises(ValueError, match="finite numbers >= 0"):
            table.mutate_priorities([5, 6], [2.0, bad])
        with pytest.raises(InvalidInsert, match="finite numbers >= 0"):
            insert(table, 2, [1.0, bad])
    assert table.stats()["priority_updates"] == 2
    assert set(drawn(table, 1000)["key"].tolist()) == {3, 5, 6}  # 4 has 0, 7 was deleted


def test_a_restored_table_samples_from_the_same_distribution(tmp_path):
    from flappy_dist.replay.server import checkpoint

    for kind in ("prioritized", "max_heap"):
        table = make_table(kind, max_size=30)
        insert(table, 1, [1.0, 4.0, 4.0, 2.0] * 10)  # 10 pushed out
        table.mutate_priorities([12, 13], [8.0, 8.0])
        path = checkpoint.write(tmp_path / kind, [table.snapshot()], (0, b"", {}))
        restored = make_table(kind, max_size=30)
        restored.restore(checkpoint.read(path)[0][0])
        before, after = drawn(table, 4000), drawn(restored, 4000)
        np.testing.assert_array_equal(np.unique(before["key"]), np.unique(after["key"]))
        by_key = dict(zip(before["key"].tolist(), before["probability"].tolist(), strict=True))
        assert (
            dict(zip(after["key"].tolist(), after["probability"].tolist(), strict=True)) == by_key
        )
        assert restored.priorities.max_seen == 8.0
        insert(restored, 2, [None], length=1)  # new keys go on past the old ones
        assert live_keys(restored)[-1] == 40


# the trees' numpy passes, and their compiled loops where numba is installed
# (the compiled ones need numba: run on the full install, `make test`'s first part)
NO_NUMBA = pytest.mark.skipif(not COMPILED, reason="no numba")
BUILDS = [False, pytest.param(True, marks=[pytest.mark.full, NO_NUMBA])]


@pytest.mark.parametrize("compiled", BUILDS)
def test_the_trees_agree_with_a_brute_force_reading(compiled):
    rng = np.random.default_rng(5)
    tree, extreme = SumTree(100, compiled), ExtremeTree(100, compiled)
    weights, keys = np.zeros(100), np.full(100, np.inf)
    for step in range(300):
        slots = rng.choice(100, 7, replace=False)
        values = rng.random(7) * (rng.random(7) > 0.3)
        tree.set(slots, values)
        weights[slots] = values
        extreme.set(slots, values, np.full(7, step))
        keys[slots] = values
        assert tree.total == pytest.approx(weights.sum(), rel=1e-12)
        assert extreme.keys[extreme.top()] == keys.min()
    picked = tree.draw(rng.random(20_000))
    assert set(np.unique(picked)) <= set(np.flatnonzero(weights))


@pytest.mark.parametrize("compiled", BUILDS)
def test_a_sum_tree_of_several_levels_draws_each_slot_in_proportion_to_its_weight(compiled):
    """1,000 slots (three levels of 16, the last groups partial), a third of them weightless,
    weights set twice over: 200,000 draws against w / sum w."""
    rng = np.random.default_rng(11)
    tree = SumTree(1000, compiled)
    weights = rng.random(1000) * 5 * (rng.random(1000) > 0.33)
    tree.set(np.arange(1000), rng.random(1000))
    tree.set(rng.permutation(1000), 0.0)
    order = rng.permutation(1000)
    tree.set(order, weights[order])
    assert tree.total == pytest.approx(weights.sum(), rel=1e-12)
    np.testing.assert_array_equal(tree.weights(np.arange(1000)), weights)
    counts = np.bincount(tree.draw(rng.random(200_000)), minlength=1000)
    live = weights > 0
    assert counts[~live].sum() == 0
    expected = 200_000 * weights[live] / weights.sum()
    statistic = np.sum((counts[live] - expected) ** 2 / expected)
    assert statistic < chi_square_bound(int(live.sum()) - 1), statistic


def assert_the_stream_sets_what_unary_calls_do(address: str) -> None:
    """On a table of items 0-8 (keys 0-8): MutatePrioritiesStream's answers come one per
    request, in order, with the counts MutatePriorities gives; a refused request ends the
    stream with its message."""
    with ReplayClient(address) as client:
        with PriorityStream(client, "experience", window=2) as stream:
            for key in range(9):  # more requests than the window: sends wait for answers
                stream.send({key: float(key)})
            stream.send({99: 1.0}, deletes=[8, 98])
            stream.flush()
            assert (stream.updated, stream.deleted, stream.unknown) == (9, 1, 2)
            assert stream.unanswered_keys == 0
        sampler = Sampler(client, "experience", batch_size=2000)
        batch = sampler.next()
        sampler.close()
        assert set(batch["key"]) <= set(range(1, 8))  # item 0: priority 0, item 8: deleted
        np.testing.assert_array_equal(batch["priority"], batch["key"])
        np.testing.assert_allclose(batch["probability"], batch["key"] / 28.0)
        stream = PriorityStream(client, "experience")
        stream.send({1: float("inf")})
        with pytest.raises(ReplayError, match="finite numbers >= 0"):
            stream.flush()
        stream.close()


def test_sends_that_queue_go_as_one_request_and_the_later_priority_wins():
    """While the server does not read (its loop held), the stream's sends queue and go out
    merged; every key is applied, in the order sent."""
    config = make_table("prioritized").config
    server = ReplayServer([config], port=0, control_port=None, log=lambda line: None)
    server.start()
    try:
        insert(server.tables["experience"], 1, [1.0] * 1000)
        with ReplayClient(server.address) as client, PriorityStream(client, "experience") as stream:
            hold(server._replay.loop, 2.0)
            for priority in range(1, 33):
                stream.send(dict.fromkeys(range(1000), float(priority)))
            stream.flush()
            assert (stream.updated, stream.unknown, stream.unanswered_keys) == (32_000, 0, 0)
            assert stream.requests < 32, stream.requests
        stats = server.tables["experience"].stats()
        assert stats["priority_min"] == stats["priority_max"] == 32.0
    finally:
        server.stop(grace=0)


def test_the_trees_catch_up_with_every_set_and_clear_across_their_flushes(monkeypatch):
    """Slots wait for the trees in an array of FLUSH_AT (5 here): sets and clears that fill
    it, pass it, or come in batches larger than it all reach the trees, the newest winning."""
    monkeypatch.setattr(Priorities, "FLUSH_AT", 5)
    rng = np.random.default_rng(7)
    priorities = Priorities(40, {"prioritized", "max_heap"}, exponent=0.5)
    expected = np.zeros(40)
    for _ in range(400):
        slots = rng.choice(40, rng.integers(1, 13), replace=False)
        if rng.random() < 0.3:
            priorities.clear(slots)
            expected[slots] = 0
        else:
            values = rng.random(len(slots)) * 4
            priorities.set(slots, values)
            expected[slots] = values
        if rng.random() < 0.5:  # as a draw does: between them, several sets and clears wait
            priorities.flush()
            assert priorities.sum.total == pytest.approx(np.sum(expected**0.5), rel=1e-12)
            np.testing.assert_allclose(priorities.sum.weights(np.arange(40)), expected**0.5)
            if expected.max() > 0:
                assert expected[priorities.top("max_heap")] == expected.max()


def test_batches_over_grpc_carry_keys_that_mutate_priorities(tmp_path):
    server = ServerProcess(
        tmp_path, 1000, selection="\n      sampler: prioritized\n      priority_exponent: 1"
    )
    try:
        with ReplayClient(server.address) as client:
            writer = Writer(client, "experience", chunk_length=4)
            writer.begin_episode(step_obs(0))
            for k in range(10):
                writer.step(0, float(k), k == 9, step_obs(k + 1), priority=1.0 + k)
            writer.close()
            sampler = Sampler(client, "experience", batch_size=500)
            batch = sampler.next()
            np.testing.assert_array_equal(batch["priority"], batch["reward"] + 1.0)
            np.testing.assert_allclose(batch["probability"], (batch["reward"] + 1.0) / 55.0)
            np.testing.assert_array_equal(batch["table_size"], 10)
            updates = {int(k): 0.0 for k in batch["key"] if k != 9}  # only item 9 stays drawn
            assert client.mutate_priorities("experience", updates) == (len(updates), 0, 0)
            assert client.mutate_priorities("experience", {}, deletes=[123, 9]) == (0, 1, 1)
            info = next(t for t in client.server_info().tables if t.name == "experience")
            assert (info.sampler, info.size, info.unknown_keys, info.deleted_by_key) == (
                "prioritized",
                9,
                1,
                1,
            )
            for updates, message in (
                ({1: float("nan")}, "finite numbers >= 0"),
                (dict.fromkeys(range(70_000), 1.0), "at most 65,536 keys"),
            ):
                with pytest.raises(ReplayError, match=message) as caught:
                    client.mutate_priorities("experience", updates)
                assert caught.value.code.name == "INVALID_ARGUMENT"
            with pytest.raises(ReplayError, match="no table 'nope'"):
                client.mutate_priorities("nope", {1: 1.0})
            sampler.close()
        assert_the_stream_sets_what_unary_calls_do(server.address)
        with pytest.raises(ValueError, match="every step of an episode a priority, or none"):
            with ReplayClient(server.address) as client:
                writer = Writer(client, "experience")
                writer.begin_episode(step_obs(0))
                writer.step(0, 0.0, False, step_obs(1), priority=2.0)
                writer.step(0, 0.0, False, step_obs(2))
    finally:
        assert server.stop() == 0


def test_priorities_that_a_lost_server_did_not_answer_count_as_failed(tmp_path):
    """PriorityUpdates (the learner's): what a stream carried to a server that went away counts
    in ``failed``, not ``sent``; the next update opens a new stream, to a server back there."""
    from replay_helpers import wait_until, write_episode

    from flappy_dist.replay.sampler import PriorityUpdates

    server = ServerProcess(tmp_path, 1000, selection="\n      sampler: prioritized")
    with ReplayClient(server.address, timeout=2) as client:
        updates = PriorityUpdates(client, "experience")
        updates.put([1, 2, 3], [1.0, 1.0, 1.0])  # no such items yet: answered as unknown
        assert wait_until(lambda: updates.sent == 3)
        assert server.stop() == 0
        updates.put([4, 5], [1.0, 1.0])
        assert wait_until(lambda: updates.failed == 2, timeout=10)
        server = ServerProcess(
            tmp_path, 1000, port=server.port, selection="\n      sampler: prioritized"
        )
        writer = Writer(client, "experience", chunk_length=4)
        write_episode(writer, 10)
        writer.close()
        updates.put([6], [7.0])
        info = lambda: client.server_info().tables[0]  # noqa: E731
        assert wait_until(lambda: info().priority_updates == 1, timeout=10)
        updates.close()
        assert (updates.sent, updates.failed, info().priority_max) == (4, 2, 7.0)
    assert server.stop() == 0


@pytest.mark.full
def test_the_learners_sampler_process_sends_priorities_back(tmp_path):
    """ProcessSampler.update_priorities returns at once; its child sends them: soon every
    item but one has priority 0, and batches hold only that one."""
    from replay_helpers import wait_until, write_episode

    from flappy_dist.replay.process_sampler import ProcessSampler

    server = ServerProcess(tmp_path, 1000, selection="\n      sampler: prioritized")
    try:
        with ReplayClient(server.address) as client:
            writer = Writer(client, "experience", chunk_length=4)
            write_episode(writer, 20)
            writer.close()
            sampler = ProcessSampler(client, "experience", 64, prefetch=2, timeout=30)
            try:
                sampler.next()
                keys = np.arange(20)
                sampler.update_priorities(keys, np.where(keys == 7, 3.0, 0.0))
                info = lambda: next(t for t in client.server_info().tables)  # noqa: E731
                assert wait_until(lambda: info().priority_updates == 20)
                assert (info().priority_max, info().priority_min) == (3.0, 0.0)
                stale = 0  # the batches drawn before still come
                while set(sampler.next()["key"].tolist()) != {7}:
                    stale += 1
                    assert stale < 1000
                for _ in range(5):
                    assert set(sampler.next()["key"].tolist()) == {7}
            finally:
                sampler.close()
    finally:
        assert server.stop() == 0


@pytest.mark.full
@NO_NUMBA
def test_the_numpy_trees_give_what_the_compiled_ones_give():
    """The same sets and draws on 200,000 slots: the same totals, slots and extremes."""
    rng = np.random.default_rng(12)
    sums = [SumTree(200_000, compiled) for compiled in (False, True)]
    heaps = [ExtremeTree(200_000, compiled) for compiled in (False, True)]
    for step in range(40):
        slots = rng.integers(0, 200_000, 5_000)
        weights = rng.random(5_000) * (rng.random(5_000) > 0.2)
        for tree in sums:
            tree.set(slots, weights)
        for heap in heaps:
            heap.set(slots[:300], weights[:300], np.full(300, step))
        uniforms = rng.random(1_000)
        assert sums[0].total == sums[1].total
        np.testing.assert_array_equal(sums[0].draw(uniforms), sums[1].draw(uniforms))
        assert heaps[0].top() == heaps[1].top()
