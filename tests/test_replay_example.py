"""docs/examples/replay_cartpole.py end to end: CartPole-v1 steps written to a real server,
sampled by priority and their priorities sent back, on a server of its own and on one given
with --server. With torch it trains a DQN; on the core install it plays at random."""

import pathlib
import subprocess
import sys

import pytest
from replay_helpers import ServerProcess

pytest.importorskip("gymnasium", reason="the example plays gymnasium's CartPole-v1")

ROOT = pathlib.Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "docs/examples/replay_cartpole.py"


def run_example(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(EXAMPLE), "--episodes", "60", *args],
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
