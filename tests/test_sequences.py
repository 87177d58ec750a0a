"""Sequence tables over a real server: items of `length` consecutive steps, one every `period`,
every field (B, length, ...) with a mask; exact across chunk boundaries, episode ends (terminated,
cut short, shorter than a sequence), two envs on one writer, priorities per sequence, every
selector, and a server restarted from its checkpoint; the same with the observation stored lz4
or against a codebook. A sequence's steps are stored once."""

import numpy as np
import pytest
from replay_helpers import ServerProcess, flappy_dist

from flappy_dist.config import ConfigError, replay_config
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.sampler import Sampler
from flappy_dist.replay.writer import Writer

LENGTH, PERIOD = 10, 4
TABLE = """
    - name: {name}
      max_size: 1000
      sampler: {sampler}
      max_times_sampled: {max_times_sampled}
      rate_limiter: {{min_size_to_sample: 1}}
      signature:
        sequence: {{length: 10, period: 4}}
        fields:
          obs: {{dtype: float32, shape: [{width}], codec: {codec}}}
          action: {{dtype: int64}}
          reward: {{dtype: float32}}
          terminal: {{dtype: bool}}
"""


def table(name, sampler="fifo", max_times_sampled=1, codec="auto") -> str:
    """A table's config; a coded observation is 32 wide (3 otherwise), enough for lz4 and a
    codebook to store it in less than raw. Fifo + max_times_sampled 1: a batch is every item
    once, oldest first."""
    width = 3 if codec == "auto" else 32
    return TABLE.format(
        name=name, sampler=sampler, max_times_sampled=max_times_sampled, codec=codec, width=width
    )


CONFIG = "replay:\n  tables:" + "".join(
    [
        table("fifo"),
        table("uniform", "uniform", 0),
        table("prioritized", "prioritized", 0),
        table("lifo", "lifo", 0),
        table("max_heap", "max_heap", 0),
        table("lz4", codec="lz4"),
        table("codebook", codec="codebook"),
    ]
)
# (length, terminated): ends at a chunk's boundary (4), inside one, shorter than a sequence
EPISODES = [(23, True), (17, False), (3, True), (12, False), (10, True)]


def episode_steps(rng, length: int, terminated: bool, width: int = 3) -> dict[str, np.ndarray]:
    """Each step's obs is one value, ``width`` times (lz4 and a codebook shorten it)."""
    return {
        "obs": np.repeat(rng.standard_normal((length, 1)), width, axis=1).astype(np.float32),
        "action": rng.integers(0, 1 << 40, length),
        "reward": rng.standard_normal(length).astype(np.float32),
        "terminal": np.arange(length) == (length - 1 if terminated else -1),
    }


def expected(episodes) -> list[dict]:
    """Each sequence: its steps' fields, zeros after the episode's end, and its mask."""
    items = []
    for steps in episodes:
        length = len(steps["action"])
        for t in range(0, length, PERIOD):
            item = {"mask": np.arange(t, t + LENGTH) < length}
            for name, values in steps.items():
                padded = np.zeros((LENGTH, *values.shape[1:]), values.dtype)
                real = values[t : t + LENGTH]
                padded[: len(real)] = real
                item[name] = padded
            items.append(item)
    return items


def write_interleaved(writer, episodes, priority=None) -> None:
    """Two envs on one writer, their steps interleaved: env 0 the even episodes, env 1 the odd."""
    queues = [list(episodes[env::2]) for env in (0, 1)]
    at = [0, 0]
    while any(queues):
        for env in (0, 1):
            if not queues[env]:
                continue
            steps = queues[env][0]
            k = at[env]
            given = None if priority is None else priority(steps, k)
            writer.append({n: v[k] for n, v in steps.items()}, env=env, priority=given)
            at[env] += 1
            if at[env] == len(steps["action"]):
                writer.end_episode(env=env)
                queues[env].pop(0)
                at[env] = 0


def sample_all(client, table: str, count: int) -> dict[str, np.ndarray]:
    sampler = Sampler(client, table, batch_size=count, timeout=10)
    try:
        return sampler.next()
    finally:
        sampler.close()


def check_same(batch: dict, wanted: list[dict]) -> None:
    """The batch holds exactly the wanted items, in whatever order (matched by their obs)."""
    order = {item["obs"].tobytes(): i for i, item in enumerate(wanted)}
    assert len(order) == len(wanted) == len(batch["obs"])
    index = [order[obs.tobytes()] for obs in batch["obs"]]
    assert sorted(index) == list(range(len(wanted)))
    for name in wanted[0]:
        want = np.stack([wanted[i][name] for i in index])
        assert batch[name].dtype == want.dtype, name
        np.testing.assert_array_equal(batch[name], want, err_msg=name)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sequences")
    process = ServerProcess(folder, config_text=CONFIG)
    yield process
    process.stop()


@pytest.mark.parametrize(
    "name, width, form",
    [("fifo", 3, "raw, in the chunks"), ("lz4", 32, "lz4: lz4 ("), ("codebook", 32, "codebook: ")],
)
def test_sequences_come_back_exactly_across_chunks_episode_ends_and_two_envs(
    server, name, width, form
):
    rng = np.random.default_rng(3)
    episodes = [episode_steps(rng, n, done, width) for n, done in EPISODES]
    wanted = expected(episodes)
    with ReplayClient(server.address) as client:
        writer = Writer(client, name, chunk_length=4)  # a sequence spans three chunks
        write_interleaved(writer, episodes)
        writer.close()
        assert writer.items_confirmed == len(wanted) == 6 + 5 + 1 + 3 + 3
        info = next(t for t in client.server_info().tables if t.name == name)
        assert (info.sequence_length, info.sequence_period) == (LENGTH, PERIOD)
        assert info.size == len(wanted)
        steps = sum(n for n, _ in EPISODES)
        raw = steps * (width * 4 + 8 + 4 + 1)
        assert info.raw_bytes == raw  # every step once, though most are in two or three items
        if name != "fifo":  # the observation in its codec's form: under 3/4 of its raw bytes
            assert info.stored_bytes < raw - steps * width
        shown = flappy_dist("stats", "--server", server.address, timeout=60)
        batch = sample_all(client, name, len(wanted))
    assert shown.returncode == 0, shown.stderr
    assert f"table {name}: {len(wanted)} / 1,000 items" in shown.stdout
    assert "an item is a sequence of 10 steps, one every 4" in shown.stdout, shown.stdout
    assert f"field obs: {form}" in shown.stdout
    assert "field action: raw, in the chunks" in shown.stdout
    assert set(batch) == {*wanted[0], "key", "probability", "priority", "table_size"}
    assert batch["mask"].shape == (len(wanted), LENGTH) and batch["obs"].shape[1:] == (10, width)
    check_same(batch, wanted)


@pytest.mark.parametrize("table", ["uniform", "prioritized", "lifo", "max_heap"])
def test_every_selector_draws_whole_sequences_with_the_priority_of_their_first_step(server, table):
    rng = np.random.default_rng(5)
    episodes = [episode_steps(rng, n, done) for n, done in EPISODES[:2]]
    wanted = expected(episodes)
    with ReplayClient(server.address) as client:
        writer = Writer(client, table, chunk_length=5)
        write_interleaved(writer, episodes, priority=lambda steps, k: 1.0 + k)
        writer.close()
        batch = sample_all(client, table, 64)
        first = {item["obs"].tobytes(): item for item in wanted}
        for i, obs in enumerate(batch["obs"]):
            item = first[obs.tobytes()]  # a whole sequence, as written
            for name in item:
                np.testing.assert_array_equal(batch[name][i], item[name], err_msg=name)
        # each item's priority: the one its first step was given (1 + its start)
        starts = {item["obs"].tobytes(): t for t, item in _starts(episodes)}
        want = [1.0 + starts[obs.tobytes()] for obs in batch["obs"]]
        np.testing.assert_array_equal(batch["priority"], want)
        client.reset(table)


def _starts(episodes):
    wanted = iter(expected(episodes))
    for steps in episodes:
        for t in range(0, len(steps["action"]), PERIOD):
            yield t, next(wanted)


def write(client, episodes) -> None:
    writer = Writer(client, "fifo", chunk_length=6)
    write_interleaved(writer, episodes)
    writer.close()


def restarted(tmp_path, episodes, config: str, restart_config: str | None = None):
    """A server of ``config`` given ``episodes``, checkpointed and stopped, then started again
    from its checkpoint with ``restart_config`` (None: the same)."""
    args = ("--checkpoint-dir", str(tmp_path / "checkpoints"))
    server = ServerProcess(tmp_path, 1000, "", *args, config_text=config)
    try:
        with ReplayClient(server.address) as client:
            write(client, episodes)
            client.checkpoint()
    finally:
        assert server.stop() == 0
    return ServerProcess(tmp_path, 1000, "", *args, config_text=restart_config or config)


@pytest.mark.parametrize("codec", ["auto", "codebook"])
def test_sequences_come_back_from_a_restarted_servers_checkpoint(tmp_path, codec):
    rng = np.random.default_rng(11)
    episodes = [episode_steps(rng, n, done, 3 if codec == "auto" else 32) for n, done in EPISODES]
    server = restarted(tmp_path, episodes, "replay:\n  tables:" + table("fifo", codec=codec))
    try:
        with ReplayClient(server.address) as client:
            check_same(sample_all(client, "fifo", 18), expected(episodes))
    finally:
        server.stop()


def test_a_checkpoint_of_another_coded_field_is_dropped_and_the_server_goes_on(tmp_path):
    """The observation lz4 at the checkpoint, raw in the config at the restart: the chunks
    cannot be read as the table now stores them, so the table starts empty, saying why."""
    coded = "replay:\n  tables:" + table("fifo", codec="lz4")
    rng = np.random.default_rng(13)
    episodes = [episode_steps(rng, n, done, 32) for n, done in EPISODES]
    server = restarted(tmp_path, episodes, coded, coded.replace("codec: lz4", "codec: raw"))
    try:
        log = "".join(server.log)
        assert "table 'fifo' was stored with the signature" in log, log
        assert "'coded': 'obs'" in log and "its items are dropped" in log, log
        with ReplayClient(server.address) as client:
            assert client.server_info().tables[0].size == 0
            write(client, episodes)
            check_same(sample_all(client, "fifo", 18), expected(episodes))
    finally:
        server.stop()


@pytest.mark.parametrize(
    "signature, message",
    [
        ("sequence: {length: 8, period: 4}\n        stacked: obs", "no stacked field"),
        ("sequence: {length: 0, period: 4}", "sequence.length: expected a whole number >= 1"),
        ("sequence: {length: 5000, period: 4}", "at most 4096"),
        ("sequence: {length: 8}", "period"),
        ("sequence: {length: 8, period: 4}\n        horizon: 3", "leave out horizon"),
    ],
)
def test_a_bad_sequence_signature_is_refused_naming_what_to_change(tmp_path, signature, message):
    text = f"""
replay:
  tables:
    - name: s
      max_size: 10
      rate_limiter: {{min_size_to_sample: 1}}
      signature:
        {signature}
        fields:
          obs: {{dtype: float32, shape: [3]}}
"""
    (tmp_path / "replay.yaml").write_text(text)
    with pytest.raises(ConfigError, match=message):
        replay_config(tmp_path / "replay.yaml")


def test_a_sequence_table_with_two_coded_fields_is_refused_naming_them(tmp_path):
    text = """
replay:
  tables:
    - name: s
      max_size: 10
      rate_limiter: {min_size_to_sample: 1}
      signature:
        sequence: {length: 8, period: 4}
        fields:
          obs: {dtype: uint8, shape: [84, 84], codec: lz4}
          goal: {dtype: uint8, shape: [84, 84], codec: codebook}
          action: {dtype: int64, codec: raw}
"""
    (tmp_path / "replay.yaml").write_text(text)
    with pytest.raises(ConfigError, match=r"fields \['obs', 'goal'\]: a sequence table stores one"):
        replay_config(tmp_path / "replay.yaml")


def test_a_writer_whose_server_restarted_empty_goes_on_with_whole_sequences(tmp_path):
    """The server killed mid-episode and restarted empty: the writer's episode goes on there as
    a new one from its first unconfirmed chunk, whose sequences begin at its own first step."""
    config = "replay:\n  tables:" + table("fifo")
    server = ServerProcess(tmp_path, config_text=config)
    port = server.port
    client = ReplayClient(server.address, timeout=20)
    writer = Writer(client, "fifo", chunk_length=3)  # the lost chunk begins off the period

    def step(k: int) -> None:  # every field holds the step's number
        writer.append(obs=np.full(3, k, np.float32), action=k, reward=float(k), terminal=k == 29)

    for k in range(10):
        step(k)
    writer.flush()  # steps 0..8 confirmed (three chunks), 9 kept
    server.process.kill()
    server.process.wait()
    restarted = ServerProcess(tmp_path, config_text=config, port=port)
    try:
        for k in range(10, 30):
            step(k)
        writer.end_episode()
        writer.close()
        assert writer.reconnects == 1 and writer.episodes_lost == 1
        batch = sample_all(client, "fifo", 6)  # steps 9..29: sequences at 9, 13, ..., 29
        starts = batch["action"][:, 0]
        np.testing.assert_array_equal(np.sort(starts), [9, 13, 17, 21, 25, 29])
        for i, t in enumerate(starts):
            steps = np.arange(t, t + LENGTH)
            real = steps <= 29
            np.testing.assert_array_equal(batch["mask"][i], real)
            np.testing.assert_array_equal(batch["action"][i], np.where(real, steps, 0))
            np.testing.assert_array_equal(batch["obs"][i, :, 0], np.where(real, steps, 0))
    finally:
        client.close()
        restarted.stop()
