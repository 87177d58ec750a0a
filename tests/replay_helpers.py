"""A real replay server process for tests, and steps that say which step they are."""

import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from flappy_dist.children import free_port
from flappy_dist.lab import LabError, SmallDisk
from flappy_dist.proto import replay_pb2
from flappy_dist.replay.chunk_codec import Field, encode_column
from flappy_dist.replay.sampler import Sampler
from flappy_dist.replay.writer import Writer

SMALL_CONFIG = """
replay:
  tables:
    - name: experience
      max_size: {max_size}{selection}
      rate_limiter: {rate_limiter}
      signature:
        stack: 4
        horizon: {horizon}
        fields:
          obs: {{dtype: float32, shape: [180]}}
          action: {{dtype: int64}}
          reward: {{dtype: float32}}
          terminal: {{dtype: bool}}
"""


def require(available: bool, what: str) -> None:
    """A test that needs a tool CI has (kubectl, root with ip netns): where it is missing, the
    test fails and says what to install; FLAPPY_DIST_SKIP_MISSING=1 skips it instead."""
    if available:
        return
    message = f"needs {what} (CI has it); FLAPPY_DIST_SKIP_MISSING=1 skips such tests"
    if os.environ.get("FLAPPY_DIST_SKIP_MISSING") == "1":
        pytest.skip(message)
    pytest.fail(message, pytrace=False)


def flappy_dist(*args, timeout=300, **kwargs) -> subprocess.CompletedProcess:
    """``python -m flappy_dist ARGS`` to its end: its exit code, stdout and stderr."""
    return subprocess.run(
        [sys.executable, "-m", "flappy_dist", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        **kwargs,
    )


class ServerProcess:
    """``flappy-dist server`` in its own process, on a free port of 127.0.0.1. One that a
    failed test left running is killed after it (conftest.py)."""

    started: list["ServerProcess"] = []

    def __init__(
        self,
        tmp_path,
        max_size=10_000,
        rate_limiter="{min_size_to_sample: 1}",
        *args,
        port=None,
        horizon=1,
        selection="",
        config_text=None,
    ):
        """``config_text``: the server's config (YAML), in place of SMALL_CONFIG's."""
        config = tmp_path / "replay.yaml"
        config.write_text(
            config_text
            or SMALL_CONFIG.format(
                max_size=max_size, rate_limiter=rate_limiter, horizon=horizon, selection=selection
            )
        )
        self.port = port or free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.process = subprocess.Popen(
            [
                sys.executable,
                "-X",
                "faulthandler",  # SIGABRT prints every thread's stack (stop() on a hang)
                "-m",
                "flappy_dist",
                "server",
                "--config",
                str(config),
                "--port",
                str(self.port),
                "--grace",
                "1",
                *args,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        ServerProcess.started.append(self)
        self.log = []  # what the server printed before it listened (checkpoint loading)
        for line in self.process.stdout:
            self.log.append(line)
            if "listening on" in line:
                break
        else:
            raise AssertionError("server did not start:\n" + "".join(self.log))

    def stop(self, timeout=15) -> int:
        if self.process.poll() is None:
            self.process.terminate()
        try:
            return self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.process.send_signal(signal.SIGABRT)
            printed, _ = self.process.communicate(timeout=10)
            raise AssertionError(
                f"the server did not end within {timeout} s of SIGTERM; what it printed, "
                f"its threads' stacks last:\n{printed[-20000:]}"
            ) from None


def step_obs(k: int) -> np.ndarray:
    return np.full(180, k, dtype=np.float32)


def write_episode(writer, length: int, start: int = 0) -> None:
    """length transitions whose observations hold their step number (plus ``start``)."""
    writer.begin_episode(step_obs(start))
    for k in range(length):
        writer.step(k % 2, float(k), k == length - 1, step_obs(start + k + 1))
    writer.end_episode()


def all_items(client, batch_size=2000):
    """The distinct items of a big uniform batch: every one of 50 items, but with odds of 1e-16."""
    sampler = Sampler(client, "experience", batch_size)
    batch = sampler.next()
    sampler.close()
    return {(float(r), tuple(o[:, 0])) for r, o in zip(batch["reward"], batch["obs"], strict=True)}


def wait_until(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def chunk(episode_id: int, steps: int = 3, seed: int = 0) -> replay_pb2.InsertRequest:
    """A chunk of ``steps`` random steps opening an episode, with its steps - 1 items."""
    obs = np.random.default_rng(seed).random((steps, 180), dtype=np.float32)
    values = {
        "obs": obs,
        "action": np.zeros(steps, np.int64),
        "reward": np.zeros(steps, np.float32),
        "terminal": np.zeros(steps, bool),
    }
    columns = [
        replay_pb2.Column(name=name, data=encode_column(Field(name, v.dtype, v.shape[1:]), v))
        for name, v in values.items()
    ]
    return replay_pb2.InsertRequest(
        table="experience",
        episode_id=episode_id,
        first_step=0,
        steps=steps,
        columns=columns,
        items=list(range(steps - 1)),
        request_id=episode_id,
        timeout_s=600,
    )


def running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's new parent may be slow to reap it)."""
    try:
        return "\tZ" not in pathlib.Path(f"/proc/{pid}/status").read_text().split("State:")[1][:4]
    except OSError:
        return False


def hold(loop, seconds: float) -> None:
    """Keep an in-process server's event ``loop`` busy for ``seconds`` (as a flood of inserts
    does); returns once it holds."""
    holding = threading.Event()

    def busy() -> None:
        holding.set()
        time.sleep(seconds)

    loop.call_soon_threadsafe(busy)
    assert holding.wait(5)


def small_disk(folder, megabytes: int) -> SmallDisk:
    """A tmpfs of ``megabytes`` MB mounted on ``folder``: a disk that fills (needs root)."""
    try:
        return SmallDisk(folder, megabytes)
    except LabError as error:
        require(False, str(error))


def random_steps(client, steps: int, seed: int) -> None:
    """``steps`` steps of random observations into SMALL_CONFIG's table, one episode cut
    short: 720 bytes each in a checkpoint, whatever the form."""
    rng = np.random.default_rng(seed)
    writer = Writer(client, "experience")
    writer.begin_episode(rng.standard_normal(180).astype(np.float32))
    for k in range(steps):
        writer.step(k % 2, 0.0, False, rng.standard_normal(180).astype(np.float32))
    writer.close()
