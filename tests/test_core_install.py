"""The core install: the replay server and its clients load without torch, gymnasium,
tensorboard or numba, and a command that needs one of them says which extra to install. Here those
modules are blocked (an import of one fails as where it is not installed); `make test-core`
runs this file in a venv that lacks them for real."""

import subprocess
import sys

BLOCK = "import sys; sys.modules.update(torch=None, gymnasium=None, tensorboard=None, numba=None); "


def python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", BLOCK + code], capture_output=True, text=True, timeout=120
    )


def test_the_replay_server_and_its_clients_load_without_the_training_extra():
    done = python(
        "import flappy_dist.replay.server.process, flappy_dist.replay.writer, "
        "flappy_dist.replay.sampler, flappy_dist.replay.server.audit, flappy_dist.bench.replay, "
        "flappy_dist.cli.main; print('loaded')"
    )
    assert done.returncode == 0 and done.stdout.strip() == "loaded", done.stderr


def test_a_command_that_needs_the_training_extra_names_it():
    for command in (["eval", "--episodes", "1"], ["run", "--train-steps", "1"]):
        done = python(f"from flappy_dist.cli.main import main; sys.exit(main({command!r}))")
        assert done.returncode == 2, done.stderr
        assert "pip install 'flappy-dist[train]'" in done.stderr
        assert "Traceback" not in done.stderr
    helped = python("from flappy_dist.cli.main import main; main(['learner', '--help'])")
    assert helped.returncode == 0 and "--server" in helped.stdout  # --help needs no torch
