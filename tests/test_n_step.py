"""n-step returns: the learner's target against a brute-force sum over hand-made episodes, read
through a real table (windows and fields at the episode's edges, FIFO eviction), and the
writer's items over a real server and the learner's sampler."""

import numpy as np
import pytest
import torch

from flappy_dist.learner import n_step_target
from flappy_dist.replay.chunk_codec import Field, encode_column
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.process_sampler import ProcessSampler
from flappy_dist.replay.server import readback
from flappy_dist.replay.server.table import InvalidInsert, Table
from flappy_dist.replay.spec import RateLimiterConfig, Signature, TableConfig
from flappy_dist.replay.writer import Writer
from tests.replay_helpers import ServerProcess, step_obs

STACK, GAMMA = 4, 0.9
FIELDS = (
    Field("obs", np.float32, (180,)),
    Field("action", np.int64),
    Field("reward", np.float32),
    Field("terminal", bool),
)


def make_table(horizon: int, max_size: int = 1000) -> Table:
    signature = Signature(FIELDS, stack=STACK, horizon=horizon)
    limiter = RateLimiterConfig.min_size(1)
    return Table(TableConfig("experience", max_size, limiter, signature), seed=0)


class Episode:
    """Hand-made: ``length`` transitions, rewards drawn, the last one terminal unless cut.
    Observation k holds 1000 * id + k, action k holds k."""

    def __init__(self, id: int, length: int, terminated: bool, rng):
        self.id, self.length, self.terminated = id, length, terminated
        self.rewards = rng.choice([-1.0, -0.5, 0.1, 1.0], length).astype(np.float32)
        self.terminals = np.zeros(length, bool)
        self.terminals[-1] = terminated

    def steps(self, first: int, n: int) -> dict:
        k = np.arange(first, first + n)
        inside = k < self.length  # the last step (the final observation) has no transition
        return {
            "obs": np.repeat((self.id * 1000 + k).astype(np.float32)[:, None], 180, axis=1),
            "action": k.astype(np.int64),
            "reward": np.where(inside, self.rewards[np.minimum(k, self.length - 1)], 0.0).astype(
                np.float32
            ),
            "terminal": np.where(inside, self.terminals[np.minimum(k, self.length - 1)], False),
        }

    def items(self, horizon: int) -> list[int]:
        """The transitions the writer creates: all of a terminated episode, a cut one's but
        its last horizon - 1."""
        return list(range(self.length if self.terminated else self.length + 1 - horizon))

    def brute_force(self, t: int, horizon: int, value) -> float:
        """sum_k gamma^k r_{t+k} up to the first terminal step, else + gamma^n V(s_{t+n})."""
        total, discount = 0.0, 1.0
        for k in range(horizon):
            total += discount * float(self.rewards[t + k])
            discount *= GAMMA
            if self.terminals[t + k]:
                return total
        return total + discount * value(t + horizon)


def insert(table: Table, episode: Episode, horizon: int, chunk: int) -> None:
    """As the writer does: chunks of ``chunk`` steps, each item once its window is stored."""
    items, done = episode.items(horizon), 0
    for first in range(0, episode.length + 1, chunk):
        n = min(chunk, episode.length + 1 - first)
        end = first + n == episode.length + 1
        ready = [t for t in items[done:] if t + (1 if end else horizon) <= first + n - 1]
        values = episode.steps(first, n)
        columns = {f.name: encode_column(f, values[f.name]) for f in FIELDS}
        table.insert(episode.id, first, n, columns, ready, end_of_episode=end, timeout=1)
        done += len(ready)


def value(episode_id: int, step: int) -> float:
    """V of a state, read back from its newest observation: a number per step."""
    return 0.01 * step + 0.1 * episode_id


@pytest.mark.parametrize("horizon", [1, 2, 3, 4, 5, 8, 12])
def test_the_n_step_target_of_every_item_is_the_brute_force_sum(horizon):
    rng = np.random.default_rng(horizon)
    # lengths around the horizon and the chunk, terminated and cut short, one of one step
    episodes = [
        Episode(i + 1, length, terminated, rng)
        for i, (length, terminated) in enumerate(
            [(1, True), (2, True), (3, False), (5, True), (7, False), (9, True), (13, True)]
        )
    ]
    table = make_table(horizon)
    for episode in episodes:
        insert(table, episode, horizon, chunk=3)
    expected = {(e.id, t) for e in episodes for t in e.items(horizon)}
    assert table.size == len(expected)
    batch = readback.sample(table, 4000)
    seen = set()
    for i in range(4000):
        episode = episodes[int(batch["obs"][i, -1, 0]) // 1000 - 1]
        t = int(batch["obs"][i, -1, 0]) % 1000
        seen.add((episode.id, t))
        last = episode.length  # the final observation's step
        window = np.maximum(np.arange(t - STACK + 1, t + 1), 0)
        after = np.minimum(np.maximum(np.arange(t + horizon - STACK + 1, t + horizon + 1), 0), last)
        np.testing.assert_array_equal(batch["obs"][i, :, 0], episode.id * 1000 + window)
        np.testing.assert_array_equal(batch["next_obs"][i, :, 0], episode.id * 1000 + after)
        rewards = np.atleast_1d(batch["reward"][i])
        k = np.arange(t, t + horizon)
        np.testing.assert_array_equal(
            rewards, np.where(k < episode.length, episode.rewards[np.minimum(k, last - 1)], 0)
        )
        assert int(np.atleast_1d(batch["action"][i])[0]) == t
    assert seen == expected  # every item, and nothing else (4,000 draws of <= 40 items)

    reward = torch.from_numpy(batch["reward"]).float()
    terminal = torch.from_numpy(batch["terminal"]).float()
    newest = torch.from_numpy(batch["next_obs"][:, -1, 0].astype(np.int64))
    next_q = torch.tensor([value(int(s) // 1000, int(s) % 1000) for s in newest])
    targets = n_step_target(reward, terminal, next_q, GAMMA)
    for i in range(4000):
        episode = episodes[int(batch["obs"][i, -1, 0]) // 1000 - 1]
        t = int(batch["obs"][i, -1, 0]) % 1000
        expected_target = episode.brute_force(t, horizon, lambda s, e=episode: value(e.id, s))
        assert targets[i].item() == pytest.approx(expected_target, rel=1e-5, abs=1e-6)


def test_fifo_eviction_keeps_the_newest_items_whole_windows_and_fields():
    horizon, rng = 3, np.random.default_rng(0)
    episodes = [Episode(i + 1, 11, i % 2 == 0, rng) for i in range(6)]
    table = make_table(horizon, max_size=25)
    for episode in episodes:
        insert(table, episode, horizon, chunk=4)
    every = [(e.id, t) for e in episodes for t in e.items(horizon)]
    assert table.size == 25
    batch = readback.sample(table, 3000)
    seen = {(int(s) // 1000, int(s) % 1000) for s in batch["obs"][:, -1, 0]}
    assert seen == set(every[-25:])  # the oldest went first
    for i in range(3000):  # windows still read from the chunks kept for them
        episode_id, t = int(batch["obs"][i, -1, 0]) // 1000, int(batch["obs"][i, -1, 0]) % 1000
        last = episodes[episode_id - 1].length
        after = np.minimum(np.maximum(np.arange(t + horizon - STACK + 1, t + horizon + 1), 0), last)
        np.testing.assert_array_equal(batch["next_obs"][i, :, 0], episode_id * 1000 + after)


def test_an_item_needs_its_horizon_stored_unless_the_episode_ends():
    table = make_table(horizon=3)
    episode = Episode(1, 6, True, np.random.default_rng(0))
    values = episode.steps(0, 4)
    columns = {f.name: encode_column(f, values[f.name]) for f in FIELDS}
    with pytest.raises(InvalidInsert, match=r"item 1 needs steps 1 to 4 \(the table's horizon"):
        table.insert(1, 0, 4, columns, [0, 1], timeout=1)
    assert table.size == 0
    table.insert(1, 0, 4, columns, [0], timeout=1)  # steps 0..3: item 0 reads up to 3
    assert table.size == 1


@pytest.mark.parametrize("h", [3, 6])
def test_the_writer_and_the_learners_sampler_carry_n_step_items(tmp_path, h):
    """Over a real server with horizon 3: a terminated episode gives all its items, one cut
    short (a stop) all but its last two; the learner's sampler process yields (B, 3) fields
    and next_obs three steps on."""
    server = ServerProcess(tmp_path, horizon=h)
    try:
        with ReplayClient(server.address, timeout=10) as client:
            writer = Writer(client, "experience", chunk_length=4)
            writer.begin_episode(step_obs(0), env=0)
            writer.begin_episode(step_obs(100), env=1)
            for k in range(10):
                writer.step(1, float(k), k == 9, step_obs(k + 1), env=0)
                if k < 7:
                    writer.step(0, float(100 + k), False, step_obs(101 + k), env=1)
            writer.end_episode(env=0)
            writer.close()  # ends env 1's episode: cut short
            table = client.server_info().tables[0]
            assert (table.size, table.horizon) == (10 + 8 - h, h)
            sampler = ProcessSampler(client, "experience", 256, 2, 30.0)  # its start: torch
            try:
                batch = sampler.next()
            finally:
                sampler.close()
        assert batch["reward"].shape == (256, h) and batch["terminal"].shape == (256, h)
        assert batch["obs"].shape == batch["next_obs"].shape == (256, STACK, 180)
        newest = batch["obs"][:, -1, 0].long()
        for i in range(256):
            s = int(newest[i])
            cut, t = s >= 100, s % 100
            last = 7 if cut else 10
            assert t <= (7 - h if cut else 9)
            assert int(batch["next_obs"][i, -1, 0]) % 100 == min(t + h, last)
            rewards = [float(r) for r in batch["reward"][i]]
            assert rewards == [float(s + k) if t + k < last else 0.0 for k in range(h)]
            assert [bool(d) for d in batch["terminal"][i]] == [
                (not cut) and t + k == 9 for k in range(h)
            ]
    finally:
        server.stop()
