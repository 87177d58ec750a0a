"""``flappy-dist run``: the replay server, N actors and the learner as child processes on
127.0.0.1, supervised, one progress line, and a clean stop of every child at the end or on
Ctrl-C.

Everything lands in the run directory: ``config.yaml`` (the config with its ``--set``
overrides, which every child reads), ``logs/`` (one file per process, and ``run.log``, this
launcher's lines), ``replay/`` (the server's checkpoints, every ``replay.checkpoint_every_s``),
``checkpoints/`` and ``tensorboard/`` (the learner's).

A child that dies is started again, after a backoff that doubles with each death in a row:
the server from its newest checkpoint (the actors and the learner reconnect and go on), the
learner with ``--resume``, an actor afresh with a new seed. One that dies MAX_RESTARTS times in
a row (none running STABLE_S between), or exits 2 (a usage or config error), stops the run.
``resume=True`` continues a stopped run from its directory: its config, the server's and the
learner's checkpoints, its curve. ``hosts`` (from ``run --hosts-file``, which ``chaos --hosts
netns`` writes) puts each child in a network namespace of its own: the server listens on its
host's address, the others reach it there.

The run ends when the learner has spent its budget (``learner.train_steps`` or
``train_minutes``: it tells the actors to stop), on Ctrl-C/SIGTERM, or, should the learner not
finish by itself, ``minutes`` plus LEARNER_GRACE_S after the start: then the learner is stopped
first (it writes a checkpoint), the actors next, the server last (it writes one too). Unless
the run failed or was interrupted, the last checkpoint is then evaluated for curve.csv, and
the final selection (selection.py) plays the best ``final_candidates`` of the in-run
evaluations again for ``final_eval_steps`` steps each: the winner is best.pt. A run stopped
after its training, before its final selection ended (no final.csv), resumes to what is left:
the last evaluation and the selection, no process started.
"""

import collections
import signal
import subprocess
import sys
import threading
import time

from flappy_dist import children, lab, published, selection
from flappy_dist.children import free_port, set_on_signals
from flappy_dist.config import load, resolved_yaml
from flappy_dist.curve import Curve
from flappy_dist.learner import finished_checkpoint, newest_checkpoint
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.protocol import ReplayError

STOP_WAIT_S = 60.0  # how long a child may take to exit after SIGTERM before it is killed
FIRST_PUBLISH_WAIT_S = 120.0  # a resumed run's actors wait this long for the learner's weights
TICK_S = 0.5  # how often the children are looked at
POLL_S = 2.0  # how often the server is asked for progress
RATE_WINDOW_S = 20.0  # rates on the progress line are averages over this long
MAX_RESTARTS = 5  # deaths in a row of one child that stop the run
STABLE_S = 60.0  # a child running this long since its start has recovered: its count resets
MAX_BACKOFF_S = 30.0
USAGE_ERROR = 2  # a child that exits with it would fail again: not restarted
SERVER_CHECKPOINT_EVERY_S = 60.0  # when the config sets no replay.checkpoint_every_s
# A learner with a budget of M minutes of training finishes by itself a little after M
# minutes of the run (its start, the actors' warm-up); past this much more the run stops it.
LEARNER_GRACE_S = 120.0


class Child:
    """A child process, its log file and its restarts."""

    def __init__(self, name: str, args: list[str], log_dir, resumed: bool = False, hosts=None):
        self.name = name
        netns = (hosts or {}).get(name, {}).get("netns")
        self.prefix = lab.netns_prefix(netns) if netns else []
        self.args, self.again = args, args  # the arguments to start it, and again
        self.log_path = log_dir / f"{name}.log"
        self.restarts = 0
        self.in_a_row = 0  # deaths since it last ran STABLE_S
        self.due: float | None = None  # when a dead child starts again
        self._start(self.args, "--- flappy-dist run --resume ---" if resumed else None)

    def _start(self, args: list[str], header: str | None) -> None:
        """Start it, its output appended to its log after ``header`` (None: a new log)."""
        self.log_file = open(self.log_path, "a" if header else "w")  # noqa: SIM115 (see stop)
        if header:
            self.log_file.write(f"\n{header}\n")
            self.log_file.flush()
        self.process = children.start(
            args,
            self.prefix,
            stdout=self.log_file,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # Ctrl-C reaches only the launcher, which stops in order
        )
        self.started = time.monotonic()

    def restart(self) -> None:
        self.log_file.close()
        self.restarts += 1
        self.due = None
        self._start(self.again, f"--- flappy-dist run: restart {self.restarts} ---")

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
    eval_every_minutes: float = 2.0,
    eval_steps: int = 60_000,
    port: int = 8000,
    log=print,
    resume: bool = False,
    seed: int = 0,
    final_candidates: int = selection.DEFAULT_CANDIDATES,
    final_eval_steps: int = selection.DEFAULT_STEPS,
    hosts: dict | None = None,
) -> int:
    """Run everything; ``eval_every_minutes`` minutes (0: never) the newest checkpoint is
    evaluated on a budget of ``eval_steps`` env steps into RUN_DIR/curve.csv (see curve.py).
    The server listens on 127.0.0.1:``port`` (0: a free port), where ``flappy-dist stats``
    finds it by default. Actor i plays from seed 100000 ``seed`` + 1000 i. At the end the
    final selection plays ``final_candidates`` checkpoints (0: none; best.pt is then the in-run
    evaluations' best) ``final_eval_steps`` env steps each.
    ``resume``: continue the run of ``run_dir`` (``config`` is then its config.yaml).
    ``hosts``: {child name: {"netns": namespace, "address": its address}} (see above)."""
    log_dir = run_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    log = _also_into(log_dir / "run.log", log)
    # Every child reads the one resolved config that the run directory keeps.
    resolved = run_dir / "config.yaml"
    resolved.write_text(resolved_yaml(config, overrides))
    config = str(resolved)
    loaded = load(config)
    stop = threading.Event()
    set_on_signals(stop)
    final = (final_candidates, final_eval_steps)
    last = finished_checkpoint(loaded, run_dir) if resume and eval_every_minutes else None
    if last is not None:  # trained to its budget: what is left is its final selection, if any
        if (run_dir / "best.pt").is_file() and (
            not final_candidates or (run_dir / selection.TABLE).exists()
        ):
            log(
                f"run {run_dir}: finished (trained to {last.name}, best.pt chosen): nothing "
                "to continue; give a longer --minutes or --train-steps to train on"
            )
            return 0
        if final_candidates:  # stopped before or in its final selection
            log(f"run {run_dir}: training finished at {last.name}, the final selection did not")
            curve = Curve(run_dir, 60 * eval_every_minutes, eval_steps, log, final_candidates)
            return 0 if _finish(curve, run_dir, final, log, stop) else 1
    every_s = loaded.limits.checkpoint_every_s or SERVER_CHECKPOINT_EVERY_S
    server_host = (hosts or {}).get("server", {}).get("address", "127.0.0.1")
    address = f"{server_host}:{port or free_port()}"
    server_args = ["server", "--config", config, "--port", address.split(":")[1]]
    server_args += ["--checkpoint-dir", str(run_dir / "replay")]
    server_args += ["--checkpoint-every-seconds", f"{every_s:g}"]
    if server_host != "127.0.0.1":  # on namespaces this run's caller made, nobody else's
        server_args += ["--host", server_host, "--insecure"]
    server = Child("server", server_args, log_dir, resume, hosts)
    children = [server]
    curve, outcome, chosen = None, None, True
    try:
        with ReplayClient(address, timeout=30.0) as client:
            learn = ["learner", "--server", address, "--config", config, "--run-dir", str(run_dir)]
            learn_args = learn + (["--resume"] if resume else [])
            learner = Child("learner", learn_args, log_dir, resume, hosts)
            learner.again = learn + ["--resume"]
            children.append(learner)
            if resume:  # the table restored may say stop: a finished run given a longer budget
                _await_first_publish(client, learner, log)
            for i in range(actors):
                act = ["actor", "--server", address, "--config", config]
                act += ["--fleet", f"{i}/{actors}", "--seed"]
                actor_seed = 100_000 * seed + 1000 * i
                actor = Child(f"actor-{i}", [*act, str(actor_seed)], log_dir, resume, hosts)
                children.append(actor)
            log(
                f"run {run_dir}{' resumed' if resume else ''}: server {address}, {actors} actors, "
                f"learner; logs in {log_dir}"
            )
            curve = (
                Curve(run_dir, 60 * eval_every_minutes, eval_steps, log, final_candidates)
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
                chosen = _finish(curve, run_dir, final, log, stop)
            else:
                curve.close()
    failed = {name: code for name, code in codes.items() if code != 0}
    if outcome:
        log(f"run stopped: {outcome}")
    if failed:
        log(f"exit codes: {failed} (see {log_dir})")
    restarts = _restarts(children)
    if restarts:
        log(f"restarts: {restarts}")
    log(
        f"run directory: {run_dir} (config.yaml, checkpoints/, replay/, tensorboard/, logs/, "
        f"curve.csv, final.csv, best.pt); continue it with `flappy-dist run --resume {run_dir}`"
    )
    stopped = outcome.startswith(("the replay server", "gave up"))
    return 1 if failed or stopped or not chosen else 0


def _await_first_publish(client, learner, log) -> None:
    """Until the weights the server holds no longer say stop (the resumed learner's first
    publish): an actor that read the stop of the run's end from the restored parameter table
    would stop at once, and the learner then waits for data that never comes. Gives up after
    FIRST_PUBLISH_WAIT_S, or when the learner exits (the supervisor restarts it)."""
    deadline = time.monotonic() + FIRST_PUBLISH_WAIT_S
    while published.parse(client.server_info().params).stop:
        if learner.process.poll() is not None or time.monotonic() > deadline:
            log("the resumed learner has not published yet: actors start anyway")
            return
        time.sleep(TICK_S)


def _finish(curve, run_dir, final, log, stop) -> bool:
    """The end of a run that trained to its end: the last checkpoint evaluated, then the final
    selection of ``final`` (candidates, steps; none for 0 candidates); False if it failed."""
    log("evaluating the last checkpoint (Ctrl-C skips it)")
    curve.finish(stop)
    if final[0] and not stop.is_set():
        return _final_selection(run_dir, *final, log, stop)
    return True


def _final_selection(run_dir, candidates: int, steps: int, log, stop) -> bool:
    """The end-of-run choice of best.pt; False if it failed (and says why)."""
    last = newest_checkpoint(run_dir / "checkpoints")
    try:
        if selection.choose(run_dir, last, candidates, steps, log, stop) is None:
            if not stop.is_set():
                log("final selection: fewer than two checkpoints to choose from")
    except (RuntimeError, OSError) as error:
        log(f"the final selection failed: {error}; best.pt is the in-run evaluations' best")
        return False
    return True


def _also_into(path, log):
    """``log``, which also appends each line to ``path``."""
    file = open(path, "a")  # noqa: SIM115 (open for the launcher's life)

    def both(line: str) -> None:
        log(line)
        file.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}\n")
        file.flush()

    return both


def _watch(client, children, learner, minutes, stop, curve, log) -> str:
    """Supervise and show progress until the run should end; say why it ended ("" if the
    learner finished)."""
    deadline = None if minutes is None else time.monotonic() + 60 * minutes + LEARNER_GRACE_S
    history: collections.deque = collections.deque()  # (time, info) of the last RATE_WINDOW_S
    interactive = sys.stdout.isatty()
    last_line = last_poll = 0.0
    while True:
        if stop.wait(TICK_S):
            return "interrupted"
        if learner.process.poll() == 0:
            return ""
        problem = _supervise(children, log)
        if problem:
            return problem
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            return _time_up(minutes)
        if now - last_poll < POLL_S:
            continue
        last_poll = now
        try:
            info = client.server_info()
        except ReplayError:
            continue  # the server is away: the supervisor brings it back
        if curve is not None:
            curve.poll(info.tables[0].inserts)
        history.append((now, info))
        while now - history[0][0] > RATE_WINDOW_S:
            history.popleft()
        line = _progress_line(info, *history[0])
        restarts = _restarts(children)
        if restarts:
            line += f" | restarts: {restarts}"
        if interactive:
            print("\r" + line.ljust(120)[:200], end="", flush=True)
        elif now - last_line >= 30:
            log(line)
            last_line = now


def _supervise(children, log) -> str:
    """Start again the children that died, each after its backoff; why the run must stop
    instead, or ""."""
    now = time.monotonic()
    for child in children:
        code = child.process.poll()
        if code is None:
            if child.in_a_row and now - child.started >= STABLE_S:
                child.in_a_row = 0
            continue
        if code == 0 and child.name.startswith("actor"):
            continue  # the learner told it to stop
        if child.due is None:  # just died
            if code == USAGE_ERROR:
                return f"{child.name} exited ({code}): it would fail again\n{child.tail()}"
            child.in_a_row += 1
            if child.in_a_row > MAX_RESTARTS:
                return (
                    f"gave up: {child.name} died {child.in_a_row} times in a row (exit {code}); "
                    f"see {child.log_path}:\n{child.tail()}"
                )
            delay = min(2.0 ** (child.in_a_row - 1), MAX_BACKOFF_S)
            child.due = now + delay
            log(
                f"{child.name} exited ({code}); starting it again in {delay:g} s "
                f"(restart {child.restarts + 1}); its log: {child.log_path}"
            )
        elif now >= child.due:
            if child.name.startswith("actor"):  # afresh: other games than the ones it played
                child.again = [*child.args[:-1], str(int(child.args[-1]) + child.restarts + 1)]
            child.restart()
    return ""


def _restarts(children) -> str:
    """``server 1, learner 2`` for the children restarted so far."""
    return ", ".join(f"{c.name} {c.restarts}" for c in children if c.restarts)


def _time_up(minutes: float | None) -> str | None:
    return None if minutes is None else f"{minutes:g} minutes (and {LEARNER_GRACE_S:g} s) are up"


def _progress_line(info, then: float, before) -> str:
    """Rates over the window since ``before`` (the info at time ``then``)."""
    table = info.tables[0]
    step = published.parse(info.params).train_step
    elapsed = max(time.monotonic() - then, 1e-9)
    updates = (step - published.parse(before.params).train_step) / elapsed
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
    children = [c for c in children if c.due is None]  # not those dead, awaiting a restart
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
