"""docs/examples/replay_cartpole.py and replay_atari.py end to end: CartPole-v1 steps, and ALE
Pong frames stacked 4 in the table, written to a real server, sampled by priority and their
priorities sent back, on a server of its own and on one given with --server. With torch they
train a DQN; on the core install they play at random."""

import pathlib
import subprocess
import sys

import pytest
from replay_helpers import ServerProcess

pytest.importorskip("gymnasium", reason="the example plays gymnasium's CartPole-v1")

ROOT = pathlib.Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "docs/examples/replay_cartpole.py"
ATARI = ROOT / "docs/examples/replay_atari.py"


def run_example(*args: str, example=EXAMPLE) -> subprocess.CompletedProcess:
    budget = ["--episodes", "60"] if example == EXAMPLE else ["--steps", "1500"]
    return subprocess.run(
        [sys.executable, str(example), *budget, *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )


def assert_it_wrote_sampled_and_sent_priorities(done: subprocess.CompletedProcess) -> None:
    assert done.returncode == 0, done.stdout + done.stderr
    summary = done.stdout.strip().splitlines()[-1]
    written, sampled, applied = (
        int(summary.split(word)[0].split()[-1].replace(",", ""))
        for word in (" items written", " sampled", " priorities applied")
    )
    assert written >= 500 and sampled > 0 and applied > 0, summary


def test_the_example_starts_its_own_server():
    assert_it_wrote_sampled_and_sent_priorities(run_example())


def test_the_example_writes_to_a_server_it_is_given(tmp_path):
    config = (ROOT / "docs/examples/replay_cartpole.yaml").read_text()
    server = ServerProcess(tmp_path, config_text=config)
    try:
        assert_it_wrote_sampled_and_sent_priorities(run_example("--server", server.address))
    finally:
        server.stop()


def test_the_atari_example_stores_frames_once_as_lz4_rows(tmp_path):
    """Its own server, then one given with --server: 4-frame stacks sampled and priorities
    applied; the frames kept as lz4 rows, a few percent of their raw bytes."""
    pytest.importorskip("ale_py", reason="the example plays ALE Pong (pip install ale-py)")
    done = run_example(example=ATARI)
    assert_it_wrote_sampled_and_sent_priorities(done)
    assert "frames stored as lz4: lz4 (chunks: lz4 " in done.stdout, done.stdout
    stored = float(done.stdout.split("% of their raw bytes")[0].split()[-1])
    assert stored < 10, done.stdout
    config = (ROOT / "docs/examples/replay_atari.yaml").read_text()
    server = ServerProcess(tmp_path, config_text=config)
    try:
        given = run_example("--server", server.address, example=ATARI)
        assert_it_wrote_sampled_and_sent_priorities(given)
    finally:
        server.stop()


SEQUENCES = ROOT / "docs/examples/replay_sequences.py"


def test_the_sequences_example_samples_masked_sequences_and_sends_their_priorities(tmp_path):
    """CartPole with its velocities hidden, as sequences of 40 steps every 20: on its own
    server, then on one given with --server."""
    config = (ROOT / "docs/examples/replay_sequences.yaml").read_text()
    server = ServerProcess(tmp_path, config_text=config)
    try:
        for given in ([], ["--server", server.address]):
            done = subprocess.run(
                [sys.executable, str(SEQUENCES), "--episodes", "60", *given],
                capture_output=True,
                text=True,
                timeout=300,
                cwd=ROOT,
            )
            assert done.returncode == 0, done.stdout + done.stderr
            summary = done.stdout.strip().splitlines()[-1]
            assert "sequences of 40 steps written (one every 20)" in summary, summary
            written, sampled, applied = (
                int(summary.split(word)[0].split()[-1].replace(",", ""))
                for word in (" sequences of", " sampled", " priorities applied")
            )
            assert written >= 50 and sampled > 0 and applied > 0, summary
    finally:
        server.stop()
