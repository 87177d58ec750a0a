"""Signatures unlike Flappy Bird's, over a real server: every field of every dtype comes back
exactly as written, with a stacked field and without, over horizons > 1; a step that does not
fit is refused by the writer, naming the field, before anything is sent."""

import numpy as np
import pytest
from replay_helpers import ServerProcess

from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.sampler import Sampler
from flappy_dist.replay.writer import Writer

# fifo + max_times_sampled 1: a batch is every item once, oldest first
TABLE = """
    - name: {name}
      max_size: 1000
      sampler: fifo
      max_times_sampled: 1
      rate_limiter: {{min_size_to_sample: 1}}
      signature:
{signature}
"""
SIGNATURES = {
    # CartPole's transition and a policy's log-probability, no frame stacking
    "cartpole": """        stacked: obs
        stack: 1
        fields:
          obs: {dtype: float32, shape: [4]}
          action: {dtype: int64}
          reward: {dtype: float32}
          terminal: {dtype: bool}
          logprob: {dtype: float32}""",
    # Atari-like frames, three stacked, two steps ahead; no terminal field
    "pixels": """        stacked: frame
        stack: 3
        horizon: 2
        fields:
          frame: {dtype: uint8, shape: [6, 5]}
          action: {dtype: int32}
          reward: {dtype: float64}""",
    # no stacked field: trajectories of three steps, every step an item's own
    "steps": """        stacked: null
        horizon: 3
        fields:
          obs: {dtype: float32, shape: [4]}
          action: {dtype: int64, shape: [2]}
          value: {dtype: float16}
          terminal: {dtype: bool}""",
}
CONFIG = "replay:\n  tables:" + "".join(
    TABLE.format(name=name, signature=signature) for name, signature in SIGNATURES.items()
)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    process = ServerProcess(tmp_path_factory.mktemp("signatures"), config_text=CONFIG)
    yield process
    process.stop()


def random_episode(rng, signature, length: int, terminated: bool) -> dict[str, np.ndarray]:
    """``length`` steps of every field, and one more of the stacked field (the last one); a
    ``terminal`` field is true at the last step if ``terminated``."""
    steps = {}
    for field in signature.fields:
        size = (length + (field.name == signature.stacked), *field.shape)
        if field.dtype == bool:
            values = np.zeros(size, bool)
        elif field.dtype.kind == "f":
            values = rng.standard_normal(size).astype(field.dtype)
        else:
            values = rng.integers(0, 200, size).astype(field.dtype)
        steps[field.name] = values
    if "terminal" in steps:
        steps["terminal"][-1] = terminated
    return steps


def write(writer, episode, env: int, terminated=None) -> None:
    sig = writer.signature
    length = len(next(v for n, v in episode.items() if n != sig.stacked))
    for k in range(length):
        writer.append({name: values[k] for name, values in episode.items()}, env=env)
    last = {sig.stacked: episode[sig.stacked][length]} if sig.stacked else {}
    writer.end_episode(env=env, terminated=terminated, **last)


def expected_items(sig, episode, terminated: bool) -> list[dict]:
    """What a sample of each item holds, computed from the episode as written."""
    length = len(next(v for n, v in episode.items() if n != sig.stacked))
    h = sig.horizon
    count = length if terminated else length - h + 1  # a cut-short one: whole windows only
    items = []
    for t in range(count):
        item = {}
        for field in sig.fields:
            values = episode[field.name]
            if field.name == sig.stacked:
                rows = np.clip(np.arange(t - sig.stack + 1, t + h + 1), 0, length)
                item[field.name] = values[rows[: sig.stack]]
                item[f"next_{field.name}"] = values[rows[h:]]
                continue
            ahead = np.zeros((h, *field.shape), field.dtype)
            real = values[t : t + h]
            ahead[: len(real)] = real
            item[field.name] = ahead if h > 1 else ahead[0]
        items.append(item)
    return items


@pytest.mark.parametrize("table", sorted(SIGNATURES))
def test_every_field_comes_back_as_written(server, table):
    rng = np.random.default_rng(7)
    with ReplayClient(server.address) as client:
        writer = Writer(client, table, chunk_length=4)  # episodes span several chunks
        sig = writer.signature
        # the first terminates, the second is cut short: as its terminal field says, or, in a
        # table without one, as end_episode is told
        episodes = [random_episode(rng, sig, 9, True), random_episode(rng, sig, 6, False)]
        told = [None, None] if "terminal" in sig.described() else [True, False]
        for env, (episode, terminated) in enumerate(zip(episodes, told, strict=True)):
            write(writer, episode, env, terminated)
        writer.close()
        wanted = [
            item
            for episode, terminated in zip(episodes, [True, False], strict=True)
            for item in expected_items(sig, episode, terminated)
        ]
        assert writer.items_confirmed == len(wanted)
        sampler = Sampler(client, table, batch_size=len(wanted), timeout=10)
        batch = sampler.next()
        sampler.close()
    assert set(batch) == {*wanted[0], "key", "probability", "priority", "table_size"}
    for name in wanted[0]:
        got = batch[name]
        want = np.stack([item[name] for item in wanted])
        assert got.dtype == want.dtype, name
        np.testing.assert_array_equal(got.view(np.uint8), want.view(np.uint8), err_msg=name)


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"obs": np.zeros(5, np.float32)}, "'obs' is float32[4]; got a value of shape [5]"),
        ({"action": 1.5}, "'action' is int64[]; got a float64 value"),
        ({"logprob": "x"}, "'logprob' is float32[]; got a <U1 value"),
        ({"extra": 1}, "not in the signature: ['extra']"),
        ({"reward": None}, "missing ['reward']"),
    ],
)
def test_a_step_that_does_not_fit_is_refused_before_anything_is_sent(server, change, named):
    step = {"obs": np.zeros(4, np.float32), "action": 1, "reward": 0.5, "terminal": False}
    step["logprob"] = np.float32(-0.7)
    step.update(change)
    step = {name: value for name, value in step.items() if value is not None}
    with ReplayClient(server.address) as client:
        before = {t.name: t.chunks for t in client.server_info().tables}["cartpole"]
        writer = Writer(client, "cartpole", chunk_length=1)  # a step that fits is sent at once
        with pytest.raises(ValueError, match="cartpole") as refused:
            writer.append(step)
        assert named in str(refused.value)
        writer.close()
        after = {t.name: t.chunks for t in client.server_info().tables}["cartpole"]
    assert writer.items_confirmed == 0 and after == before


def test_the_stacked_field_ends_an_episode_only_where_there_is_one(server):
    with ReplayClient(server.address) as client:
        writer = Writer(client, "steps")
        with pytest.raises(ValueError, match="no stacked field"):
            writer.begin_episode(np.zeros(4, np.float32))
        writer.append(obs=np.zeros(4, np.float32), action=[1, 2], value=0.5, terminal=False)
        with pytest.raises(ValueError, match="no stacked field"):
            writer.end_episode(obs=np.zeros(4, np.float32))
        writer.close()


def test_a_table_without_a_stacked_field_survives_a_checkpoint(tmp_path):
    """Its chunks hold no coded rows: the items read back the same after a checkpoint file
    is written, read and restored."""
    from flappy_dist.config import replay_config
    from flappy_dist.replay.chunk_codec import encode_column
    from flappy_dist.replay.server import checkpoint, readback
    from flappy_dist.replay.server.table import Table

    (tmp_path / "steps.yaml").write_text(
        "replay:\n  tables:" + TABLE.format(name="steps", signature=SIGNATURES["steps"])
    )
    (config,) = replay_config(tmp_path / "steps.yaml").tables
    table = Table(config, seed=0)
    episode = random_episode(np.random.default_rng(3), config.signature, 10, True)
    columns = {f.name: encode_column(f, episode[f.name]) for f in config.signature.fields}
    table.insert(1, 0, 10, columns, list(range(10)), end_of_episode=True)
    path = checkpoint.write(tmp_path, [table.snapshot()], (0, b"", {}))
    (snap,), _ = checkpoint.read(path)
    restored = Table(config, seed=0)
    restored.restore(snap)
    assert restored.stats()["size"] == 10 and restored.stats()["codebook_values"] == 0
    before, after = (readback.sample(t, 10, timeout=1) for t in (table, restored))  # fifo, once
    for name in ("obs", "action", "value", "terminal"):
        np.testing.assert_array_equal(after[name], before[name], err_msg=name)
    np.testing.assert_array_equal(after["value"][:, 0], episode["value"])  # item t: steps t..
