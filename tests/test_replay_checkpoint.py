"""Checkpoints: a restarted server holds what it held; bad files are reported and skipped."""

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from replay_helpers import (
    ServerProcess,
    all_items,
    flappy_dist,
    random_steps,
    small_disk,
    wait_until,
    write_episode,
)

from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.protocol import ReplayError
from flappy_dist.replay.server import checkpoint
from flappy_dist.replay.writer import Writer


def state(client):
    (t,) = client.server_info().tables
    return (t.size, t.inserts, t.samples, t.deletes, t.chunks, t.episodes, t.stored_bytes)


def fill(client):
    writer = Writer(client, "experience", chunk_length=8)
    write_episode(writer, 40)
    write_episode(writer, 25, start=1000)
    writer.begin_episode(np.full(180, 5000, np.float32))  # an episode still open
    for k in range(12):
        writer.step(1, float(k), False, np.full(180, 5001 + k, np.float32))
    writer.flush()
    return writer


def test_a_restarted_server_holds_what_it_held(tmp_path):
    folder = tmp_path / "ckpt"
    server = ServerProcess(tmp_path, 50, "{min_size_to_sample: 1}", "--checkpoint-dir", str(folder))
    with ReplayClient(server.address) as client:
        fill(client)
        client.set_params(b"old weights", version=8)
        path = subprocess.run(
            [sys.executable, "-m", "flappy_dist", "checkpoint", "--server", server.address],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        ).stdout.strip()
        assert path.endswith(checkpoint.SUFFIX)
        # What only SIGTERM's checkpoint holds: 5 more steps, newer params
        writer = Writer(client, "experience")
        write_episode(writer, 5, start=8000)
        writer.close()
        client.set_params(b"weights" * 1000, version=9, metadata={"train_step": "90"})
        items = all_items(client)
        assert len(items) == 50  # FIFO kept the newest 50 of 77
        before = state(client)
    assert server.stop() == 0  # SIGTERM writes one more
    assert len(list(folder.glob(f"*{checkpoint.SUFFIX}"))) == 2
    server = ServerProcess(tmp_path, 50, "{min_size_to_sample: 1}", "--checkpoint-dir", str(folder))
    try:
        assert any("restored checkpoint" in line for line in server.log)
        with ReplayClient(server.address) as client:
            restored = state(client)
            assert restored[:2] == before[:2] and restored[4:] == before[4:]
            assert restored[2] >= before[2]  # the samples counter survives (plus prefetches)
            assert all_items(client) == items
            version, blob, metadata = client.get_params(0)
            assert (version, blob, metadata) == (9, b"weights" * 1000, {"train_step": "90"})
            writer = Writer(client, "experience")  # and it takes new data
            write_episode(writer, 5, start=7000)
            writer.close()
            assert state(client)[1] == restored[1] + 5
    finally:
        assert server.stop() == 0


def test_a_corrupt_or_truncated_newest_checkpoint_is_skipped(tmp_path):
    folder = tmp_path / "ckpt"
    server = ServerProcess(
        tmp_path, 1000, "{min_size_to_sample: 1}", "--checkpoint-dir", str(folder)
    )
    with ReplayClient(server.address) as client:
        writer = Writer(client, "experience")
        write_episode(writer, 30)
        writer.close()
        good = client.checkpoint()
        writer = Writer(client, "experience")
        write_episode(writer, 30, start=100)
        writer.close()
        newer = client.checkpoint()
    server.process.kill()  # no checkpoint at exit
    server.process.wait()
    data = bytearray(open(newer, "rb").read())
    data[len(data) // 2] ^= 0xFF
    open(newer, "wb").write(bytes(data))
    truncated = folder / ("zzzz" + checkpoint.SUFFIX)  # sorts newest
    truncated.write_bytes(open(good, "rb").read()[:-40])
    server = ServerProcess(
        tmp_path, 1000, "{min_size_to_sample: 1}", "--checkpoint-dir", str(folder)
    )
    try:
        log = "".join(server.log)
        assert f"skipping checkpoint {truncated}: truncated" in log
        assert f"skipping checkpoint {newer}: checksum mismatch" in log
        assert f"restored checkpoint {good}" in log
        with ReplayClient(server.address) as client:
            assert state(client)[0] == 30
            shown = client.server_info().checkpoints  # and `stats` says so
            assert shown.restored == str(good)
            assert [s.split(":")[0] for s in shown.skipped] == [
                f"skipping checkpoint {truncated}",
                f"skipping checkpoint {newer}",
            ]
    finally:
        assert server.stop() == 0


def test_a_server_killed_while_it_writes_a_checkpoint_restarts_from_the_one_before(tmp_path):
    folder = tmp_path / "ckpt"
    args = (tmp_path, 100_000, "{min_size_to_sample: 1}", "--checkpoint-dir", str(folder))
    server = ServerProcess(*args)
    rng = np.random.default_rng(0)
    with ReplayClient(server.address, timeout=60) as client:
        writer = Writer(client, "experience")
        write_episode(writer, 30)
        writer.flush()
        good = client.checkpoint()
        writer.begin_episode(rng.random(180, dtype=np.float32))
        for _ in range(60_000):  # ~43 MB that lz4 cannot shrink: a write that takes a while
            writer.step(0, 0.0, False, rng.random(180, dtype=np.float32))
        writer.close()
        seen = threading.Event()

        def kill_at_the_temporary_file():
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not seen.is_set():
                if any(name.endswith(".tmp") for name in os.listdir(folder)):
                    server.process.kill()
                    seen.set()

        watcher = threading.Thread(target=kill_at_the_temporary_file)
        watcher.start()
        with pytest.raises(ReplayError):
            client.checkpoint()  # killed while it writes
        seen.set()
        watcher.join()
    server.process.wait(10)
    (partial,) = folder.glob(".*.tmp")  # else the kill came after the write
    server = ServerProcess(*args)
    try:
        assert any(f"restored checkpoint {good}" in line for line in server.log), server.log
        assert any(f"removing {partial}: a checkpoint cut short" in x for x in server.log)
        assert not partial.exists()
        with ReplayClient(server.address) as client:
            assert state(client)[0] == 30
    finally:
        assert server.stop() == 0


def test_a_full_checkpoint_disk_never_stops_the_server_nor_leaves_a_partial_file(tmp_path):
    disk = small_disk(tmp_path / "ckpt", megabytes=4)
    args = (tmp_path, 1000, "{min_size_to_sample: 1}", "--checkpoint-dir", str(disk.folder))
    server = ServerProcess(*args)
    try:
        with ReplayClient(server.address) as client:
            writer = fill(client)
            good = client.checkpoint()  # the only one: the newest valid, which never goes
            disk.fill()
            held_when_full = state(client)[1]
            write_episode(writer, 30, start=2000)
            writer.flush()
            for _ in range(2):
                with pytest.raises(ReplayError, match="No space left on device.*serves on"):
                    client.checkpoint()
            shown = client.server_info().checkpoints
            assert shown.failed == 2 and shown.removed_for_room == 0
            assert "No space left on device" in shown.last_error
            assert "too small for a checkpoint" in shown.last_error
            shown = flappy_dist("stats", "--server", server.address).stdout
            assert f"checkpoints in {disk.folder}: " in shown
            assert "FAILING: No space left on device" in shown
            kept = sorted(disk.folder.glob(f"*{checkpoint.SUFFIX}"))
            assert str(kept[-1]) >= good
            assert sorted(disk.folder.iterdir()) == sorted([*kept, disk.folder / disk.FILLER])
            for path in kept:  # each reads whole, and none is of after the disk filled
                assert checkpoint.read(path)[0][0]["inserts"] <= held_when_full
            write_episode(writer, 10, start=3000)  # it serves on: inserts and samples
            writer.flush()
            items = all_items(client)
            assert len(items) == state(client)[0] == 40 + 25 + 12 + 30 + 10
            disk.free()  # room again: the next checkpoint is whole
            newer = client.checkpoint()
            assert client.server_info().checkpoints.last_error == ""
            snapshots, _ = checkpoint.read(newer)
            assert snapshots[0]["inserts"] == state(client)[1]
        assert server.stop() == 0
        printed = server.process.stdout.read()
        assert "checkpoint failed: No space left on device" in printed
        assert "Traceback" not in printed
    finally:
        server.stop()
        disk.close()


def test_a_checkpoint_folder_short_of_room_removes_the_oldest_and_keeps_writing(tmp_path):
    """A 4 MB folder holds two checkpoints of ~1.5 MB, not the three kept: each checkpoint
    removes the oldest (never the newest valid one), says so, and is written whole."""
    disk = small_disk(tmp_path / "ckpt", megabytes=4)
    args = (tmp_path, 10_000, "{min_size_to_sample: 1}", "--checkpoint-dir", str(disk.folder))
    server = ServerProcess(*args)
    try:
        with ReplayClient(server.address) as client:
            random_steps(client, 2000, seed=1)
            written = []
            for round_ in range(5):
                written.append(client.checkpoint())
                random_steps(client, 20, seed=10 + round_)  # each a little larger
            shown = client.server_info().checkpoints
            assert shown.failed == 0 and shown.written == 5
            assert shown.removed_for_room >= 2 and 1 << 20 < shown.last_bytes < 2 << 20
            kept = sorted(disk.folder.glob(f"*{checkpoint.SUFFIX}"))
            assert 1 <= len(kept) <= 2 and str(kept[-1]) == written[-1]
            assert checkpoint.read(kept[-1])[0][0]["inserts"] == 2000 + 4 * 20
            text = flappy_dist("stats", "--server", server.address).stdout
            assert "older removed to make room" in text and "the last took 1." in text
        assert server.stop() == 0
        printed = server.process.stdout.read()
        assert "is short of room" in printed and "to make room" in printed
        assert "Traceback" not in printed
    finally:
        server.stop()
        disk.close()


def test_a_checkpoint_folder_too_small_for_one_says_so_and_the_server_serves_on(tmp_path):
    disk = small_disk(tmp_path / "ckpt", megabytes=1)
    args = (tmp_path, 10_000, "{min_size_to_sample: 1}", "--checkpoint-dir", str(disk.folder))
    server = ServerProcess(*args)
    try:
        with ReplayClient(server.address) as client:
            random_steps(client, 2000, seed=1)  # a checkpoint of ~1.5 MB
            with pytest.raises(ReplayError, match="too small for a checkpoint.*empty.*serves on"):
                client.checkpoint()
            assert list(disk.folder.iterdir()) == []  # nothing left behind
            random_steps(client, 10, seed=2)  # it serves on
            assert state(client)[0] == 2010
    finally:
        server.stop()
        disk.close()


def test_periodic_checkpoints_keep_the_newest_three(tmp_path):
    folder = tmp_path / "ckpt"
    server = ServerProcess(
        tmp_path,
        1000,
        "{min_size_to_sample: 1}",
        "--checkpoint-dir",
        str(folder),
        "--checkpoint-every-seconds",
        "0.2",
    )
    try:
        assert wait_until(lambda: len(list(folder.glob("*" + checkpoint.SUFFIX))) == 3)
        assert "checkpoint written" in server.process.stdout.readline()
        time.sleep(0.5)  # two more periods: still three files (four for a moment while writing)
        assert wait_until(lambda: len(list(folder.glob("*" + checkpoint.SUFFIX))) == 3)
    finally:
        assert server.stop() == 0


def test_checkpoint_without_a_folder_says_how_to_get_one(tmp_path):
    server = ServerProcess(tmp_path)
    try:
        with (
            ReplayClient(server.address) as client,
            pytest.raises(ReplayError, match="--checkpoint-dir"),
        ):
            client.checkpoint()
    finally:
        assert server.stop() == 0


def test_checkpoint_records_refuse_tampering(tmp_path):
    snaps = [
        {
            "name": "t",
            "inserts": 0,
            "samples": 0,
            "deletes": 0,
            "episodes_started": 0,
            "codebook": np.float32([1.0, 0.5]),
            "escaped_values": 0,
            "episodes": [],
            "items": (np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, np.int32)),
            "item_fields": {"reward": np.zeros(0, np.float32)},
        }
    ]
    path = checkpoint.write(tmp_path, snaps, (0, b"", {}))
    assert checkpoint.read(path)[0][0]["name"] == "t"
    data = path.read_bytes()
    for bad in (data[:-1], data[:10], data + data[-20:]):
        path.write_bytes(bad)
        with pytest.raises(checkpoint.CorruptCheckpoint):
            checkpoint.read(path)
