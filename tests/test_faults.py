"""Faults: a broken stream, a server killed and restarted from a checkpoint. Whatever the server
confirmed and checkpointed is there afterwards, once; no item's window mixes two episodes."""

import contextlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest
from replay_helpers import (
    ServerProcess,
    free_port,
    random_steps,
    require,
    running,
    small_disk,
    step_obs,
    wait_until,
)

from flappy_dist import lab
from flappy_dist.config import replay_config
from flappy_dist.proto import replay_pb2
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.sampler import Sampler
from flappy_dist.replay.server import audit
from flappy_dist.replay.writer import Writer

STACK = 4  # SMALL_CONFIG's


def proxy(listen_port: int, upstream: str) -> subprocess.Popen:
    """A TCP proxy without delay: killing it cuts every connection through it."""
    process = subprocess.Popen(
        [sys.executable, "tests/delay_proxy.py", f"127.0.0.1:{listen_port}", upstream]
        + ["--delay", "0"],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert "listening" in process.stdout.readline()
    return process


def assert_windows_are_whole(batch) -> None:
    """Observations hold their step number: a window is consecutive steps of one episode,
    padded at its start by repeats of the episode's first step."""
    for window in np.asarray(batch["obs"][:, :, 0]):
        steps = np.diff(window)
        assert set(steps.tolist()) <= {0.0, 1.0}, window
        padded = int(np.argmax(steps == 1.0)) if (steps == 1.0).any() else len(steps)
        assert (steps[:padded] == 0).all() and (steps[padded:] == 1).all(), window


def test_a_broken_stream_is_resent_and_the_server_stores_each_item_once(tmp_path):
    """The limiter holds chunks unconfirmed when the link breaks; the writer reconnects and
    resends them; the server keeps the episode open for it and creates only missing items."""
    server = ServerProcess(
        tmp_path, 10_000, "{samples_per_insert: 1, min_size_to_sample: 1, error_buffer: 10}"
    )
    port = free_port()
    link = proxy(port, server.address)
    direct = ReplayClient(server.address, timeout=20)
    client = ReplayClient(f"127.0.0.1:{port}", timeout=20)
    try:
        writer = Writer(client, "experience", chunk_length=4, max_in_flight=4)
        done = threading.Event()

        def play():
            writer.begin_episode(step_obs(0))
            for k in range(60):
                writer.step(0, float(k), k == 59, step_obs(k + 1))
            writer.end_episode()
            writer.flush()
            done.set()

        player = threading.Thread(target=play)
        player.start()
        assert wait_until(lambda: direct.server_info().tables[0].waiting_inserts == 1)
        link.kill()  # mid-insert: chunks unconfirmed, one with its items cut short
        link.wait()
        assert wait_until(lambda: direct.server_info().limits.episodes_awaiting_writer == 1)
        link = proxy(port, server.address)
        one = replay_pb2.SampleRequest(table="experience", batch_size=1, credit=1, timeout_s=1)
        deadline = time.monotonic() + 60
        while not done.wait(0.01):  # sampling lets the limiter admit the rest
            assert time.monotonic() < deadline, "the writer did not finish"
            try:
                list(direct.stub.SampleStream(iter([one]), timeout=5))
            except grpc.RpcError as error:  # past the last item a sample waits in vain (1 s)
                assert error.code() == grpc.StatusCode.DEADLINE_EXCEEDED, error
        player.join(5)
        (info,) = direct.server_info().tables
        assert writer.reconnects >= 1 and writer.resent >= 1 and writer.episodes_lost == 0
        assert info.inserts == 60 and info.size == 60  # each transition once
        assert info.episodes_started == 1 and info.duplicate_chunks >= 1
        assert direct.server_info().limits.episodes_awaiting_writer == 0
    finally:
        client.close()
        direct.close()
        link.kill()
        assert server.stop() == 0


def test_after_a_kill_the_checkpointed_items_are_back_and_the_episode_goes_on_anew(tmp_path):
    """kill -9 after a checkpoint: what the checkpoint held comes back unchanged; the steps
    confirmed after it are gone, so the server answers episode_lost and the writer sends the
    episode on as a new one: no window mixes the two."""
    ckpt = tmp_path / "ckpt"
    server = ServerProcess(tmp_path, 10_000, "{min_size_to_sample: 1}", "--checkpoint-dir", ckpt)
    client = ReplayClient(server.address, timeout=20)
    try:
        writer = Writer(client, "experience", chunk_length=4)
        writer.begin_episode(step_obs(0))
        for k in range(20):
            writer.step(0, float(k), False, step_obs(k + 1))
        writer.flush()
        saved = client.checkpoint()
        for k in range(20, 40):
            writer.step(0, float(k), False, step_obs(k + 1))
        writer.flush()
        server.process.kill()
        server.process.wait()
        server = ServerProcess(
            tmp_path, 10_000, "{min_size_to_sample: 1}", "--checkpoint-dir", ckpt, port=server.port
        )
        for k in range(40, 60):
            writer.step(0, float(k), k == 59, step_obs(k + 1))
        writer.close()
        assert writer.reconnects == 1 and writer.episodes_lost == 1
        (info,) = client.server_info().tables
        assert info.episodes_lost >= 1 and info.episodes_started == 2
        sampler = Sampler(client, "experience", batch_size=512)
        assert_windows_are_whole(sampler.next())
        sampler.close()
        tables = replay_config(tmp_path / "replay.yaml").tables
        before = audit.read_items(saved, tables)["experience"]
        after = audit.read_items(client.checkpoint(), tables)["experience"]
        finding = audit.compare(before, after)
        assert finding.ok and finding.kept == len(before.items) == 19, finding
    finally:
        client.close()
        assert server.stop() == 0


def test_an_episode_whose_writer_stays_away_ends_after_the_grace(tmp_path):
    server = ServerProcess(
        tmp_path, 10_000, "{min_size_to_sample: 1}", "--set", "replay.writer_grace_s=1.5"
    )
    try:
        with ReplayClient(server.address, timeout=20) as client:
            assert client.server_info().limits.writer_grace_s == 1.5
            writer = Writer(client, "experience", chunk_length=4)
            writer.begin_episode(step_obs(0))
            for k in range(10):
                writer.step(0, float(k), False, step_obs(k + 1))
            writer.flush()
            writer._call.cancel()  # the stream breaks; the writer does not come back
            assert wait_until(lambda: client.server_info().limits.episodes_awaiting_writer == 1)
            assert wait_until(lambda: client.server_info().limits.episodes_abandoned == 1, 5)
            (info,) = client.server_info().tables
            assert info.size == 7 and info.chunks == 2  # its items stay; the chunk they need
    finally:
        assert server.stop() == 0


FLOOD = """
import sys, threading, time
import numpy as np
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.writer import Writer
client = ReplayClient(sys.argv[1], timeout=60)
writers = [Writer(client, "experience", chunk_length=64, name=f"flood-{i}") for i in range(64)]
def flood(writer):
    rng = np.random.default_rng()
    while True:
        writer.begin_episode(rng.random(180, dtype=np.float32))
        for _ in range(1000):
            writer.step(0, 0.0, False, rng.random(180, dtype=np.float32))
for writer in writers:
    threading.Thread(target=flood, args=(writer,), daemon=True).start()
time.sleep(float(sys.argv[2]))
waiting = [w.waiting[0] if w.waiting else "-" for w in writers]
print(sum(what == "the table's rate limiter" for what in waiting), flush=True)
time.sleep(600)
"""


def resident_kb(pid: int) -> int:
    status = open(f"/proc/{pid}/status").read()
    return int(status.split("VmRSS:")[1].split()[0])


def test_an_insert_flood_with_nothing_sampling_leaves_the_servers_memory_bounded(tmp_path):
    """64 writers insert as fast as they can; nothing samples. The limiter holds them, each
    stream keeps a bounded few chunks, and each writer knows it waits for the limiter."""
    blocking = "{samples_per_insert: 1, min_size_to_sample: 10, error_buffer: 2}"
    server = ServerProcess(tmp_path, 10_000, blocking)
    flood = None
    try:
        idle = resident_kb(server.process.pid)
        flood = subprocess.Popen(
            [sys.executable, "-c", FLOOD, server.address, "8"], stdout=subprocess.PIPE, text=True
        )
        with ReplayClient(server.address, timeout=20) as client:
            assert wait_until(lambda: client.server_info().writers == 64, timeout=30)
            time.sleep(3)
            early = resident_kb(server.process.pid)
            assert flood.stdout.readline().strip() == "64"  # every writer: "the rate limiter"
            late = resident_kb(server.process.pid)
            info = client.server_info()
        (table,) = info.tables
        assert table.size == 12 and table.waiting_inserts == 64
        # a chunk of 64 steps is ~47 KB: one waiting per stream, a few more in transit
        assert info.limits.pending_insert_bytes <= 64 * 2 * 64 * 800
        assert late - early < 8 * 1024, (idle, early, late)  # KB: not growing
        assert late - idle < 150 * 1024, (idle, early, late)
    finally:
        if flood is not None:
            flood.kill()
        assert server.stop() == 0


@pytest.mark.slow
def test_a_run_survives_kill_9_of_each_process_and_a_stalled_server(tmp_path):
    """The chaos suite's short version: one fault of each kind, seeded. Its run is long
    enough for all four (at 4,000 updates a fresh clone's run once ended after two of them)."""
    report = tmp_path / "chaos.json"
    done = subprocess.run(
        [sys.executable, "-m", "flappy_dist", "chaos", "--config", "tests/tiny.yaml"]
        + ["--set", "learner.train_steps=8000", "--faults", "4", "--seed", "1"]
        + ["--min-gap-seconds", "2", "--max-gap-seconds", "4", "--stall-seconds", "5"]
        + ["--run-dir", str(tmp_path / "run"), "--json", str(report)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(report.read_text())
    assert sorted(result["faults"]) == ["actor", "learner", "server", "stall"]
    for kind, row in result["faults"].items():
        assert row["injected"] == row["survived"] == 1, (kind, row)
        assert row["items_checked"] > 0 and row["items_lost"] == row["items_duplicated"] == 0
    assert result["run"]["finished"] and result["run"]["errors"] == 0
    assert result["run"]["restarts"].startswith("server 1, learner 1, actor-")
    # tiny.yaml checkpoints every 50 updates: a killed learner loses fewer (fewer than 100 if
    # it died while writing one)
    assert 0 <= result["faults"]["learner"]["updates_lost_max"] < 100


@pytest.mark.slow
def test_a_run_on_four_hosts_survives_bad_links_a_full_disk_and_a_torn_checkpoint(
    tmp_path,
):
    """`make chaos-net`'s short version: two faults of each of the new kinds, each process on
    a network namespace of its own (removed at the end: none of this run's is left)."""
    why = lab.missing()
    require(not why, why)
    report = tmp_path / "chaos.json"
    done = subprocess.run(
        [sys.executable, "-m", "flappy_dist", "chaos", "--hosts", "netns"]
        + ["--config", "tests/tiny.yaml", "--set", "learner.train_steps=12000"]
        + ["--kinds", "link,slow,partition,disk-full,torn-checkpoint", "--faults", "10"]
        + ["--seed", "3", "--min-gap-seconds", "1", "--max-gap-seconds", "2"]
        + ["--stall-seconds", "4", "--run-dir", str(tmp_path / "run"), "--json", str(report)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(report.read_text())
    assert sorted(result["faults"]) == ["disk-full", "link", "partition", "slow", "torn-checkpoint"]
    for kind, row in result["faults"].items():
        assert row["injected"] == row["survived"] == 2, (kind, row)
        assert row["items_checked"] > 0 and row["items_lost"] == row["items_duplicated"] == 0
        assert row["rule_broken"] == row["broken_episodes"] == 0
    assert result["run"]["finished"] and result["run"]["errors"] == 0
    server_log = (tmp_path / "run/logs/server.log").read_text()
    assert server_log.count("skipping checkpoint") >= 2  # the torn ones, said so
    # the full disk: older checkpoints removed to make room, or (none to remove) a refusal
    assert "to make room" in server_log or "checkpoint failed: No space left" in server_log
    hosts = json.loads((tmp_path / "run/hosts.json").read_text())
    namespaces = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(h["netns"] in namespaces for h in hosts.values())
    assert str(tmp_path) not in pathlib.Path("/proc/mounts").read_text()


def descendants(pid: int) -> set[int]:
    """Every process below ``pid``, from /proc."""
    found, todo = set(), [pid]
    while todo:
        parent = todo.pop()
        for task in pathlib.Path(f"/proc/{parent}/task").glob("*/children"):
            with contextlib.suppress(OSError):
                todo += [int(child) for child in task.read_text().split()]
        found.update(todo)
    return found


def test_a_run_killed_with_9_leaves_no_process_and_its_port_free(tmp_path):
    port = free_port()
    run = subprocess.Popen(
        [sys.executable, "-m", "flappy_dist", "run", "--config", "tests/tiny.yaml"]
        + ["--minutes", "5", "--port", str(port), "--run-dir", str(tmp_path / "run")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        with ReplayClient(f"127.0.0.1:{port}", timeout=60) as client:

            def training() -> bool:
                return int(client.server_info().params.metadata.get("train_step", "0")) > 0

            assert wait_until(training, timeout=120)
        below = descendants(run.pid)  # server, learner, its sampler, actor
        assert len(below) >= 4, below
    finally:
        run.kill()
        run.wait()
    ended = wait_until(lambda: not any(running(pid) for pid in below), timeout=10)
    left = {}
    for pid in below:
        with contextlib.suppress(OSError):
            if running(pid):
                left[pid] = pathlib.Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
    for pid in left:  # a failed test leaves no orphan either
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    logs = {log.name: log.read_text()[-1500:] for log in (tmp_path / "run/logs").glob("*.log")}
    assert ended, f"still running 10 s after the kill: {left}; the run's logs: {logs}"
    server = ServerProcess(tmp_path, port=port)  # the next run can have the port
    assert server.stop() == 0


def test_the_audit_tells_fifo_evictions_from_losses_changes_and_doubles():
    def items(keys, inserts, deletes, changed=()):
        return audit.TableItems(
            "experience",
            [(e, t, b"other" if (e, t) in changed else b"same") for e, t in keys],
            inserts,
            deletes,
        )

    before = items([(1, 0), (1, 1), (1, 2), (2, 0)], inserts=4, deletes=0)
    # the two oldest deleted by FIFO (two deletes counted), two new items
    fine = audit.compare(before, items([(1, 2), (2, 0), (2, 1), (3, 0)], 6, 2))
    assert fine.ok and (fine.kept, fine.evicted) == (2, 2)
    # an item missing that FIFO cannot explain (one delete counted, the 2nd oldest missing)
    lost = audit.compare(before, items([(1, 0), (1, 2), (2, 0), (2, 1)], 5, 1))
    assert (lost.lost, lost.evicted) == (1, 0) and not lost.ok
    # as many deletes as missing items, but not the oldest ones: not FIFO's doing
    skipped = audit.compare(before, items([(1, 0), (2, 0)], 4, 2))
    assert (skipped.lost, skipped.evicted) == (2, 0)
    changed = audit.compare(before, items([(1, 0), (1, 1), (1, 2), (2, 0)], 4, 0, {(1, 1)}))
    assert changed.changed == 1 and not changed.ok
    doubled = audit.compare(before, items([(1, 0), (1, 1), (1, 2), (2, 0), (2, 0)], 5, 0))
    assert doubled.duplicated == 1 and not doubled.ok
    off = audit.compare(before, items([(1, 0), (1, 1), (1, 2), (2, 0)], 7, 0))
    assert off.counters_off == 3 and not off.ok
    # chunks (first step, steps) of an episode: following each other, or with a gap or overlap
    assert audit.contiguous([(8, 4), (12, 4), (16, 2)]) and audit.contiguous([])
    assert not audit.contiguous([(0, 4), (5, 4)]) and not audit.contiguous([(0, 4), (2, 4)])
    broken = items([(1, 0), (1, 1), (1, 2), (2, 0)], 4, 0)
    broken.broken_episodes = 1
    assert audit.compare(before, broken).broken_episodes == 1
    assert not audit.compare(before, broken).ok


def test_the_supervisor_restarts_a_dying_child_then_gives_up_and_never_retries_a_usage_error(
    tmp_path, monkeypatch
):
    from flappy_dist import launch

    monkeypatch.setattr(launch, "MAX_BACKOFF_S", 0.01)  # the backoff's cap: no waiting here
    lines = []
    dying = launch.Child(
        "learner", ["health", "--server", "127.0.0.1:1", "--timeout", "0.1"], tmp_path
    )
    deadline = time.monotonic() + 120
    while not (problem := launch._supervise([dying], lines.append)):
        assert time.monotonic() < deadline, lines
        time.sleep(0.05)
    assert problem.startswith(f"gave up: learner died {launch.MAX_RESTARTS + 1} times in a row")
    assert str(dying.log_path) in problem and dying.restarts == launch.MAX_RESTARTS
    assert dying.log_path.read_text().count("--- flappy-dist run: restart") == launch.MAX_RESTARTS
    assert len([line for line in lines if "starting it again" in line]) == launch.MAX_RESTARTS
    wrong = launch.Child("server", ["server", "--port", "99999"], tmp_path)
    wrong.process.wait(60)
    problem = launch._supervise([wrong], lines.append)
    assert problem.startswith("server exited (2): it would fail again") and wrong.restarts == 0
    assert "--port" in problem  # the tail of its log says what was wrong


def test_a_child_that_ran_stable_s_before_it_died_starts_its_count_again(tmp_path, monkeypatch):
    """Deaths in a row count only while the child keeps dying young: one that ran STABLE_S
    had recovered, so a run that loses a child now and then is never given up."""
    from flappy_dist import launch

    monkeypatch.setattr(launch, "MAX_BACKOFF_S", 0.01)
    monkeypatch.setattr(launch, "STABLE_S", 1.0)  # each life below lasts ~2.5 s
    lines = []
    slow = launch.Child(
        "learner", ["health", "--server", "127.0.0.1:1", "--timeout", "1.5"], tmp_path
    )
    deadline = time.monotonic() + 120
    while slow.restarts < launch.MAX_RESTARTS + 2:
        assert not launch._supervise([slow], lines.append), lines
        assert slow.in_a_row <= 1 and time.monotonic() < deadline, lines
        time.sleep(0.05)
    slow.process.kill()
    slow.process.wait()


def test_retry_waits_out_an_absent_server_then_names_it_and_other_errors_pass_at_once():
    import grpc

    from flappy_dist.replay.client import Retry
    from flappy_dist.replay.protocol import ReplayError

    lines = []
    retry = Retry("10.0.0.9:8000", timeout=1.0, log=lines.append)
    calls = []

    def away():
        calls.append(time.monotonic())
        raise ReplayError("unavailable", grpc.StatusCode.UNAVAILABLE)

    with pytest.raises(ReplayError, match=r"replay server 10.0.0.9:8000 has been away for 1 s"):
        retry.call(away, what="publishing")
    assert calls[-1] - calls[0] >= 1.0 and retry.retries == len(calls) - 1
    assert "is away (publishing: unavailable); retrying for up to 1 s" in lines[0]
    answers = iter([ReplayError("unavailable", grpc.StatusCode.UNAVAILABLE), "ok"])

    def back():
        answer = next(answers)
        if isinstance(answer, Exception):
            raise answer
        return answer

    fresh = Retry("10.0.0.9:8000", timeout=5.0, log=lines.append)
    assert fresh.call(back) == "ok" and fresh.away_since is None
    assert lines[-1].startswith("replay server 10.0.0.9:8000 is back after")

    def refused():
        raise ReplayError("no such table", grpc.StatusCode.NOT_FOUND)

    with pytest.raises(ReplayError, match="no such table"):
        fresh.call(refused)


def test_the_chaos_harness_reports_a_failed_read_as_such_and_not_as_a_dead_process(tmp_path):
    """A server whose checkpoint folder is too small for one: the harness cannot read the
    table before a fault, says why, and skips the fault (the server still runs, untouched),
    rather than calling the server not running."""
    import random
    import types

    from flappy_dist import chaos
    from flappy_dist.config import load

    disk = small_disk(tmp_path / "ckpt", megabytes=1)
    server = ServerProcess(tmp_path, 10_000, "{min_size_to_sample: 1}", "--checkpoint-dir",
                           str(disk.folder))  # fmt: skip
    try:
        with ReplayClient(server.address) as client:
            random_steps(client, 2000, seed=0)  # ~1.5 MB in a checkpoint: more than it holds
            harness = object.__new__(chaos.Chaos)  # the harness's own state, on this server
            harness.client, harness.config = client, load("tests/tiny.yaml")
            # the run whose children the harness looks at: this test's (the server)
            harness.run = types.SimpleNamespace(pid=os.getpid(), poll=lambda: None)
            harness.run_dir, harness.started = tmp_path, time.monotonic()
            harness.memory, harness._memory_at = {}, time.monotonic()
            result = harness.fault("server", random.Random(0), 1.0)
            assert result.skipped and not result.recovered
            assert "could not be read before the fault" in result.note, result.note
            assert "too small for a checkpoint" in result.note, result.note
            assert "not running" not in result.note
            assert server.process.poll() is None  # not killed: the fault was not injected
    finally:
        server.stop()
        disk.close()


def test_a_stall_cut_short_by_ctrl_c_leaves_the_process_running():
    """The harness stopped (Ctrl-C) during a stall fault: the stalled process goes on, not
    left stopped (a stopped server held the run's stop for as long as one waited)."""
    from flappy_dist import chaos

    sleeper = subprocess.Popen(["sleep", "60"])

    def state() -> str:
        return pathlib.Path(f"/proc/{sleeper.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    before = signal.signal(signal.SIGALRM, interrupt)
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.5)
        with pytest.raises(KeyboardInterrupt):
            chaos.stall(sleeper.pid, 30.0)
        deadline = time.monotonic() + 5
        while state() == "T" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert state() != "T"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, before)
        sleeper.kill()
        sleeper.wait()


def test_a_checkpoint_being_written_is_not_a_partial_one_left_behind(tmp_path):
    """The disk-full rule's check: a .tmp the server renames within the grace (its timer's
    checkpoint, written while the harness looked) is not reported; one that stays is."""
    from flappy_dist import chaos

    (tmp_path / ".left.fdckpt.tmp").write_bytes(b"cut short")
    (tmp_path / ".writing.fdckpt.tmp").write_bytes(b"half")
    done = threading.Timer(
        0.5, os.replace, (tmp_path / ".writing.fdckpt.tmp", tmp_path / "writing.fdckpt")
    )
    done.start()
    try:
        assert chaos.left_behind(tmp_path, grace_s=3.0) == [".left.fdckpt.tmp"]
    finally:
        done.join()
    os.unlink(tmp_path / ".left.fdckpt.tmp")
    started = time.monotonic()
    assert chaos.left_behind(tmp_path, grace_s=30.0) == []
    assert time.monotonic() - started < 1.0  # nothing partial: no wait
