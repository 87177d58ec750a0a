import os

# The tests run in 3 processes at once on 2 cores (make test): torch's default of a thread per
# core in each spun them against each other (a tiny train step took 50-220 ms on 2 threads and
# 5 ms on 1 with both cores busy). One thread each, set before torch is imported; the
# commands the tests start set their own (learner.threads, eval --threads) where it matters.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest
from replay_helpers import ServerProcess

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

# The replay tests, which run on the core install (no torch) too: `make test-core` runs them in
# a venv of each other Python (FLAPPY_DIST_CORE=1: only these files are collected, those marked
# full left out), and `make test` runs every other test here (-m "not core"), so each runs once.
CORE_FILES = {
    "test_control_port.py",
    "test_crash_table.py",
    "test_core_install.py",
    "test_flow_control.py",
    "test_rate_limiter.py",
    "test_replay_checkpoint.py",
    "test_replay_example.py",
    "test_replay_service.py",
    "test_security.py",
    "test_selectors.py",
    "test_sequences.py",
    "test_signatures.py",
    "test_storage.py",
    "test_table.py",
}


def pytest_ignore_collect(collection_path, config):
    core_run = os.environ.get("FLAPPY_DIST_CORE") == "1"
    test_file = collection_path.name.startswith("test_") and collection_path.suffix == ".py"
    return True if core_run and test_file and collection_path.name not in CORE_FILES else None


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in CORE_FILES and not item.get_closest_marker("full"):
            item.add_marker("core")


@pytest.fixture(autouse=True)
def no_server_outlives_its_test():
    """Kill the servers a test started and left running (it failed before stopping them);
    not those of module-scoped fixtures, started before it."""
    before = len(ServerProcess.started)
    yield
    while len(ServerProcess.started) > before:
        process = ServerProcess.started.pop().process
        if process.poll() is None:
            process.kill()
            process.wait()


@pytest.fixture
def one_torch_thread():
    """torch on one CPU thread for this test, as many as before after it."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def reference_env():
    """The authors' env, flappy-bird-gymnasium 0.4.0 (it hard-codes private zone 30)."""
    import flappy_bird_gymnasium  # noqa: F401  (registers FlappyBird-v0)
    import gymnasium

    env = gymnasium.make("FlappyBird-v0").unwrapped
    yield env
    env.close()


def assert_same_game(ref, game, step):
    """Every piece of state the reference keeps equals ours, exactly.

    The reference keeps its pipes in a fixed list order; we keep them in ascending x.
    """
    where = f"at step {step}"
    assert ref._player_y == game.player_y[0], where
    assert ref._player_vel_y == game.vel_y[0], where
    assert ref._player_rot == game.rot[0], where
    assert ref._score == game.score[0], where
    order = sorted(range(len(ref._upper_pipes)), key=lambda i: ref._upper_pipes[i]["x"])
    upper = [ref._upper_pipes[i] for i in order]
    lower = [ref._lower_pipes[i] for i in order]
    assert [p["x"] for p in upper] == game.pipe_x[0].tolist(), where
    assert [p["x"] for p in lower] == game.pipe_x[0].tolist(), where
    assert [p["y"] for p in upper] == game.upper_y[0].tolist(), where
    assert [p["y"] for p in lower] == game.lower_y[0].tolist(), where


def expected_observation(ref_obs):
    """Our observation for a reference observation: float32, clipped to the Box's [0, 1]."""
    return np.minimum(ref_obs, 1.0).astype(np.float32)
