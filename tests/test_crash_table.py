"""The crash table (learner.crashes) over a real server: the actor's recorder writes exactly the
steps before each crash with their real windows, and the learner's batches take their share
from it, priorities going to the learner's table only."""

import re

import numpy as np
import pytest
from replay_helpers import ServerProcess

from flappy_dist.config import ConfigError, load
from flappy_dist.crashes import CrashRecorder
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.sampler import MixedSampler, Sampler
from flappy_dist.replay.writer import Writer

TABLE = """
    - name: {name}
      max_size: 1000
      sampler: {sampler}
      max_times_sampled: {times}
      rate_limiter: {{min_size_to_sample: 1}}
      signature:
        stack: 4
        horizon: 2
        fields:
          obs: {{dtype: float32, shape: [180]}}
          action: {{dtype: int64}}
          reward: {{dtype: float32}}
          terminal: {{dtype: bool}}
"""
# fifo + max_times_sampled 1: a batch is every item once, oldest first
CONFIG = "replay:\n  tables:" + "".join(
    TABLE.format(name=name, sampler=sampler, times=times)
    for name, sampler, times in (
        ("crashes", "fifo", 1),
        ("experience", "prioritized", 0),
        ("other", "uniform", 0),
    )
)


def frame(k: float) -> np.ndarray:
    """The observation of step k of an episode: 180 times k."""
    return np.full(180, k, dtype=np.float32)


def play(recorder, env: int, length: int, crash: bool, base: float) -> None:
    """An episode of ``length`` transitions (observations base + 0, 1, ...), its last a crash
    or not (a score limit)."""
    recorder.begin(env)
    for k in range(length):
        terminal = crash and k == length - 1
        recorder.step(env, frame(base + k), k % 2, 0.1, terminal, frame(base + k + 1))


def test_the_recorder_writes_the_steps_before_each_crash_with_their_real_windows(tmp_path):
    """8 steps kept, T = 4: a crash after 40 transitions writes items 32..39, whose windows
    reach back to step 29 (stored, no item); one after 5 writes them all from the episode's
    start, padded there as the learner's table is; an episode cut short writes nothing."""
    server = ServerProcess(tmp_path, config_text=CONFIG)
    try:
        with ReplayClient(server.address) as client:
            writer = Writer(client, "crashes", chunk_length=64)
            recorder = CrashRecorder(writer, envs=2, steps=8, frames=4)
            play(recorder, 0, 40, crash=True, base=0)
            play(recorder, 1, 25, crash=False, base=1000)  # cut short: nothing
            play(recorder, 1, 5, crash=True, base=2000)
            writer.flush(timeout=10)
            assert recorder.crashes == 2
            sampler = Sampler(client, "crashes", batch_size=13, timeout=10)
            try:
                batch = sampler.next()
            finally:
                sampler.close()
            writer.close()
    finally:
        server.stop()
    firsts = batch["obs"][:, -1, 0].tolist()  # each item's own step: its window's newest
    assert firsts == [*range(32, 40), *(2000.0 + k for k in range(5))]
    windows = batch["obs"][:, :, 0]
    for row, t in zip(windows[:8], range(32, 40), strict=True):
        assert row.tolist() == [t - 3, t - 2, t - 1, t]  # the real frames before each
    assert windows[8].tolist() == [2000.0] * 4  # the episode's first step, padded
    assert windows[10].tolist() == [2000.0, 2000.0, 2001.0, 2002.0]
    assert batch["terminal"][:, :].any(axis=1).tolist() == [False] * 6 + [True] * 2 + (
        [False] * 3 + [True] * 2
    )  # a horizon of 2: the last two items of each reach the crash
    assert batch["next_obs"][7, -1, 0] == 40.0  # after the crash: its last observation


def test_a_mixed_batch_takes_its_share_from_each_table_and_priorities_go_to_the_first(
    tmp_path,
):
    server = ServerProcess(tmp_path, config_text=CONFIG)
    try:
        with ReplayClient(server.address) as client:
            for table, base in (("experience", 0.0), ("other", 5000.0)):
                writer = Writer(client, table, chunk_length=16)
                writer.begin_episode(frame(base))
                for k in range(60):
                    writer.step(0, 0.1, k == 59, frame(base + k + 1))
                writer.end_episode()
                writer.close()
            mixed = MixedSampler(client, [("experience", 12), ("other", 4)], 2, timeout=10)
            try:
                batch = mixed.next()
                assert batch["obs"].shape == (16, 4, 180)
                own = batch["obs"][:, -1, 0]
                assert (own[:12] < 5000).all() and (own[12:] >= 5000).all()
                mixed.update_priorities(batch["key"], np.full(16, 50.0))
                mixed.samplers[0].priorities.close()
                info = {t.name: t for t in client.server_info().tables}
                # the first 12 rows' keys, and only those (keys are per table: the other
                # rows' might name other items of the first)
                assert info["experience"].priority_updates == len(set(batch["key"][:12]))
                assert info["experience"].priority_max == 50.0
                assert info["other"].priority_updates == 0
            finally:
                mixed.close()
    finally:
        server.stop()


@pytest.mark.parametrize(
    "assignment, says",
    [
        ("learner.crashes={table: experience}", "other than the learner's"),
        ("replay.tables.0.signature.stack=8", "must have the signature of 'experience'"),
        ("learner.crashes={table: crashes, share: 0.01}", "is 0 items"),
    ],
)
def test_a_crash_table_must_be_another_table_of_the_same_signature(tmp_path, assignment, says):
    (tmp_path / "c.yaml").write_text(
        "learner: {batch_size: 32, crashes: {table: crashes, share: 0.25}}\n" + CONFIG
    )
    config = load(str(tmp_path / "c.yaml"), ["model.frames=4"])
    assert config.learner.crashes.table == "crashes"
    with pytest.raises(ConfigError, match=re.escape(says)):
        load(str(tmp_path / "c.yaml"), ["model.frames=4", assignment])


def test_a_crash_table_not_declared_is_made_from_the_learners():
    config = load("configs/cpu.yaml", ["learner.crashes={table: crashes, max_size: 5000}"])
    own, made = config.tables
    assert (made.name, made.max_size, made.sampler) == ("crashes", 5000, "uniform")
    assert made.signature == own.signature and made.signature.horizon == config.learner.n_step
    assert made.rate_limiter.min_size_to_sample == 32  # sampled from the first crash on
    assert made.rate_limiter.max_diff == float("inf")  # MinSize: never holds the actors back
