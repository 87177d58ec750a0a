"""``flappy-dist run``: the replay server, N actors and the learner as child processes on
127.0.0.1, one progress line, and a clean stop of every child at the end or on Ctrl-C.

Everything lands in the run directory: ``config.yaml`` (the config with its ``--set``
overrides, which every child reads), ``logs/`` (one file per process), ``checkpoints/`` and
``tensorboard/`` (the learner's). The run ends when the learner has done its train steps (it
tells the actors to stop), when ``minutes`` have passed, or on Ctrl-C/SIGTERM: then the
learner is stopped first (it writes a checkpoint), the actors next, the server last. Unless
the run failed or was interrupted, the last checkpoint is then evaluated for curve.csv.
"""

import collections
import signal
import socket
import subprocess
import sys
import threading
import time

from flappy_dist.config import resolved_yaml
from flappy_dist.curve import Curve
from flappy_dist.replay.client import ReplayClient, ReplayError

STOP_WAIT_S = 60.0  # how long a child may take to exit after SIGTERM before it is killed
POLL_S = 2.0
RATE_WINDOW_S = 20.0  # rates on the progress line are averages over this long


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Child:
    def __init__(self, name: str, args: list[str], log_dir):
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self.log_file = open(self.log_path, "w")  # noqa: SIM115 (closed in stop)
        self.process = subprocess.Popen(
            [sys.executable, "-m", "flappy_dist", *args],
            stdout=self.log_file,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # Ctrl-C reaches only the launcher, which stops in order
        )

    def stop(self, wait_first: float = 0.0) -> int:
        """Give it ``wait_first`` s to exit by itself, then SIGTERM, then SIGKILL."""
        try:
            self.process.wait(wait_first)
        except subprocess.TimeoutExpired:
            pass
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.log_file.close()
        return self.process.returncode

    def tail(self, lines: int = 5) -> str:
        self.log_file.flush()
        return "\n".join(self.log_path.read_text().splitlines()[-lines:])


def launch(
    config: str,
    overrides: list[str],
    actors: int,
    minutes: float | None,
    run_dir,
    eval_every_minutes: float = 5.0,
    eval_episodes: int = 20,
    port: int = 8000,
    log=print,
) -> int:
    """Run everything; ``eval_every_minutes`` minutes (0: never) the newest checkpoint is evaluated
    on ``eval_episodes`` episodes into RUN_DIR/curve.csv (see curve.py). The server listens on
    127.0.0.1:``port`` (0: a free port), where ``flappy-dist stats`` finds it by default."""
    log_dir = run_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    # Every child reads the one resolved config that the run directory keeps.
    resolved = run_dir / "config.yaml"
    resolved.write_text(resolved_yaml(config, overrides))
    config = str(resolved)
    address = f"127.0.0.1:{port or free_port()}"
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    server = Child(
        "server", ["server", "--config", config, "--port", address.split(":")[1]], log_dir
    )
    children = [server]
    curve, outcome = None, None
    try:
        with ReplayClient(address, timeout=30.0) as client:
            learner = Child(
                "learner",
                [
                    "learner",
                    "--server",
                    address,
                    "--config",
                    config,
                    "--run-dir",
                    str(run_dir),
                ],
                log_dir,
            )
            children.append(learner)
            for i in range(actors):
                children.append(
                    Child(
                        f"actor-{i}",
                        [
                            "actor",
                            "--server",
                            address,
                            "--config",
                            config,
                            "--seed",
                            str(1000 * i),
                        ],
                        log_dir,
                    )
                )
            log(f"run {run_dir}: server {address}, {actors} actors, learner; logs in {log_dir}")
            curve = (
                Curve(run_dir, 60 * eval_every_minutes, eval_episodes, log)
                if eval_every_minutes
                else None
            )
            outcome = _watch(client, children, learner, minutes, stop, curve, log)
            if sys.stdout.isatty():
                print()  # end the progress line
    except ReplayError as error:
        outcome = f"the replay server did not come up: {error}\n{server.tail()}"
    finally:
        codes = _stop_all(children)
        if curve is not None:
            if outcome == "" or outcome == _time_up(minutes):  # not failed, not interrupted
                log("evaluating the last checkpoint (Ctrl-C skips it)")
                curve.finish(stop)
            else:
                curve.close()
    failed = {name: code for name, code in codes.items() if code != 0}
    if outcome:
        log(f"run stopped: {outcome}")
    if failed:
        log(f"exit codes: {failed} (see {log_dir})")
    log(
        f"run directory: {run_dir} (config.yaml, checkpoints/, tensorboard/, logs/, curve.csv, "
        "best.pt)"
    )
    return 1 if failed or outcome.startswith("the replay server") else 0


def _watch(client, children, learner, minutes, stop, curve, log) -> str:
    """Show progress until the run should end; say why it ended ("" if the learner finished)."""
    deadline = None if minutes is None else time.monotonic() + 60 * minutes
    history: collections.deque = collections.deque()  # (time, info) of the last RATE_WINDOW_S
    interactive = sys.stdout.isatty()
    last_line = 0.0
    while True:
        if stop.wait(POLL_S):
            return "interrupted"
        if learner.process.poll() is not None:
            if learner.process.returncode == 0:
                return ""
            return f"the learner failed:\n{learner.tail()}"
        for child in children:
            code = child.process.poll()
            # An actor exits 0 when the learner tells it to stop; anything else is a failure.
            if child is not learner and code is not None and (code != 0 or child is children[0]):
                return f"{child.name} exited ({code}):\n{child.tail()}"
        if deadline is not None and time.monotonic() >= deadline:
            return _time_up(minutes)
        try:
            info = client.server_info()
        except ReplayError:
            continue
        if curve is not None:
            curve.poll(info.tables[0].inserts)
        now = time.monotonic()
        history.append((now, info))
        while now - history[0][0] > RATE_WINDOW_S:
            history.popleft()
        line = _progress_line(info, *history[0])
        if interactive:
            print("\r" + line.ljust(120)[:160], end="", flush=True)
        elif now - last_line >= 30:
            log(line)
            last_line = now


def _time_up(minutes: float | None) -> str | None:
    return None if minutes is None else f"{minutes:g} minutes are up"


def _progress_line(info, then: float, before) -> str:
    """Rates over the window since ``before`` (the info at time ``then``)."""
    table = info.tables[0]
    step = int(info.params.metadata.get("train_step", "0"))
    elapsed = max(time.monotonic() - then, 1e-9)
    updates = (step - int(before.params.metadata.get("train_step", "0"))) / elapsed
    env_steps = (table.inserts - before.tables[0].inserts) / elapsed
    ratio = table.samples / max(1, table.inserts)
    recent = [e.score for e in info.episodes.recent][-20:]
    scores = f"mean {sum(recent) / len(recent):.1f}, max {max(recent)}" if recent else "-"
    return (
        f"step {step:,} ({updates:,.0f} updates/s) | {env_steps:,.0f} env steps/s | "
        f"table {table.size:,} | {ratio:.1f} samples/insert | last scores {scores}"
    )


def _stop_all(children) -> dict[str, int]:
    """The learner first (its checkpoint), then the actors, the server last. A learner that
    finished by itself told the actors to stop: they get time to do so (one still starting,
    its signal handlers not yet in place, would die of a SIGTERM)."""
    codes = {}
    learner = [c for c in children if c.name == "learner"]
    finished = bool(learner) and learner[0].process.poll() == 0
    for child in learner:
        codes[child.name] = child.stop()
    for child in children:
        if child.name.startswith("actor"):
            codes[child.name] = child.stop(wait_first=STOP_WAIT_S if finished else 0.0)
    for child in children:
        if child.name == "server":
            codes[child.name] = child.stop()
    return codes
