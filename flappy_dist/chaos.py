"""``flappy-dist chaos``: a training run (``flappy-dist run``) whose processes are hit by faults
at random moments, seeded, and what survived each fault, checked.

Faults (``KINDS``): kill -9 of the server, of the learner, of an actor; ``stall``: the server
stopped (SIGSTOP) for ``stall_s`` s and let go, which its clients meet as a cut link does (no
answer, keepalive and deadlines expire); ``disk-full``: the server's checkpoint folder (a
tmpfs of its own, sized from the tables: ``checkpoint_disk_mb``) filled up for ``stall_s`` s: a
checkpoint asked for meanwhile must be written whole by removing older ones to make room, or
refused saying so, none left half-written, training must go on, and the next one after must
be whole;
``torn-checkpoint``: the server's newest checkpoint cut to half its length, then kill -9 of
the server: its restart must pass over the torn one, say so, and load the one before.
With ``hosts="netns"`` (lab.py) each process runs on a host of its own (a network namespace
on one bridge) and three more kinds cut the network (NETWORK_KINDS): ``link``: the learner's
or an actor's link down for ``stall_s`` s; ``slow``: one host's link at ~1 Mbit/s (tc tbf)
for ``stall_s`` s; ``partition``: the server's link down, so that no other host reaches it.

Before each fault the server writes a checkpoint; after it, once training goes on, another;
the two are compared item by item (replay/server/audit.py): every item of the first is in the second
unchanged (but for the oldest ones FIFO deleted meanwhile), no item is there twice, the
table's counters add up, and every episode's chunks follow each other with no gap or overlap
(a writer's unconfirmed chunks resent once, after a cut link, and only once). A killed
learner must come back at its last checkpoint's step or later. The time to recover is from the
fault until the learner publishes a step past the one before the fault (for the learner:
past the step it resumed at).

Every minute the resident memory of each process of the run is sampled; the report gives
each one's slope (MB per hour, least squares, after a warm-up). With no faults this is the
soak; with faults a restarted process starts low again, so its slope means little.

A fault whose precondition fails (its process not running, the table not readable through a
checkpoint) is recorded as skipped, with why, and the next one goes on. After the last fault
the run trains on for ``finish_s`` (it must move on), then is stopped, unless it ended first.
"""

import dataclasses
import json
import math
import os
import pathlib
import random
import signal
import statistics
import subprocess
import sys
import time

from flappy_dist import children, lab, published
from flappy_dist.config import load
from flappy_dist.learner import newest_checkpoint
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.protocol import ReplayError
from flappy_dist.replay.server import audit, checkpoint
from flappy_dist.replay.server.checkpointer import KEEP_CHECKPOINTS

NETWORK_KINDS = ("link", "slow", "partition")  # with hosts="netns" only
KINDS = ("server", "learner", "actor", "stall", "disk-full", "torn-checkpoint", *NETWORK_KINDS)
LOCAL_KINDS = ("server", "learner", "actor", "stall")  # `make chaos`'s
SLOW_RATE = "1mbit"
ITEM_OVERHEAD = 64  # bytes a checkpoint holds per item beyond its step's fields (at most)
# A full disk stays full until training is seen going on, for at least the fault's stall and
# up to this: a learner a restart held back can take more than a 4 s stall to go on (seen so
# under a loaded machine's tests), a server that blocks on the full disk never does.
DISK_FULL_PROGRESS_S = 20.0
RECOVER_TIMEOUT_S = 180.0
# A checkpoint being written (a 200,000-item table's ~75 MB: about a second) is not one left
# behind: a partial file counts as left only if it is still there after this.
PARTIAL_GRACE_S = 30.0
START_TIMEOUT_S = 300.0
POLL_S = 0.2
MEMORY_EVERY_S = 60.0
WARM_UP_S = 120.0  # memory samples left out of a process's slope


@dataclasses.dataclass
class FaultResult:
    kind: str
    at_s: float  # since the run started
    train_step: int  # published before the fault
    recovered: bool
    recover_s: float | None
    items_checked: int = 0  # items of the checkpoint before the fault
    items_lost: int = 0
    items_changed: int = 0
    items_duplicated: int = 0
    counters_off: int = 0
    broken_episodes: int = 0  # episodes whose chunks leave a gap or overlap
    evicted: int = 0  # FIFO deletes meanwhile: not losses
    reconnects: int = 0  # the actors' writers', during the fault and its recovery
    chunks_resent: int = 0
    broken_rule: str = ""  # what the fault's own rule found wrong (disk-full, torn-checkpoint)
    learner_went_back: bool = False  # a learner that came back before its last checkpoint
    updates_lost: int = 0  # a killed learner's: published before the fault - where it resumed
    note: str = ""
    skipped: bool = False  # not injected: its precondition failed (the note says which)

    @property
    def survived(self) -> bool:
        return self.recovered and not (
            self.items_lost
            or self.items_changed
            or self.items_duplicated
            or self.counters_off
            or self.broken_episodes
            or self.learner_went_back
            or self.broken_rule
        )


def stall(pid: int, seconds: float) -> None:
    """Stop process ``pid`` (SIGSTOP) for ``seconds``; it goes on (SIGCONT) whatever ends the
    wait, Ctrl-C included: an interrupted harness leaves no process stopped."""
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def left_behind(folder: pathlib.Path, grace_s: float = PARTIAL_GRACE_S) -> list[str]:
    """The partial checkpoints (``.NAME.tmp``) in ``folder`` still there after ``grace_s``:
    one the server is writing now (its timer's, or one making room) is renamed or removed
    within it; one left behind stays until the server starts again."""
    deadline = time.monotonic() + grace_s
    partial = sorted(p.name for p in folder.glob(".*.tmp"))
    while partial and time.monotonic() < deadline:
        time.sleep(POLL_S)
        partial = [n for n in partial if (folder / n).exists()]
    return partial


def run_processes(pid: int) -> dict[str, int]:
    """The run's child processes by name (server, learner, actor-I), from /proc."""
    found = {}
    for stat in pathlib.Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) != pid:
                continue
            argv = (stat.parent / "cmdline").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue  # gone meanwhile
        argv = [a.decode() for a in argv if a]
        if "flappy_dist" not in argv:
            continue
        role = argv[argv.index("flappy_dist") + 1]
        if role == "actor":
            role = f"actor-{int(argv[argv.index('--seed') + 1]) // 1000}"
        found[role] = int(stat.parent.name)
    return found


def resident_mb(pid: int) -> float | None:
    try:
        for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def slope_per_hour(points: list[tuple[float, float]]) -> float | None:
    """Least-squares slope of (seconds, MB) points, in MB per hour, after the first
    WARM_UP_S of the process's samples (imports, buffers filling); None with < 3 points."""
    points = [p for p in points if p[0] >= points[0][0] + WARM_UP_S]
    if len(points) < 3:
        return None
    xs, ys = zip(*points, strict=True)
    return statistics.linear_regression(xs, ys).slope * 3600


class Chaos:
    def __init__(
        self,
        config,
        overrides,
        actors,
        run_dir: pathlib.Path,
        minutes=None,
        hosts: str = "local",
        disk_mb: int | None = None,
    ):
        """``hosts``: "local" (all on 127.0.0.1) or "netns" (a host each); ``disk_mb``: the
        server's checkpoint folder on a tmpfs of this size (None: on the run's disk)."""
        self.config, self.run_dir = load(config, overrides), run_dir
        self.port = children.free_port()
        self.address = f"127.0.0.1:{self.port}"
        command = ["run", "--config", str(config)]
        command += [arg for o in overrides for arg in ("--set", o)]
        command += ["--actors", str(actors), "--run-dir", str(run_dir)]
        command += ["--port", str(self.port), "--eval-every-minutes", "0"]
        command += ["--minutes", f"{minutes:g}"] if minutes else []
        run_dir.mkdir(parents=True, exist_ok=True)
        self.hosts = self.disk = self.run = self.client = None
        try:
            if hosts == "netns":
                command += ["--hosts-file", str(self._make_hosts(actors))]
            if disk_mb:
                self.disk = lab.SmallDisk(run_dir / "replay", disk_mb)
            self.output = run_dir / "chaos-run.out"  # what `flappy-dist run` printed
            self.started = time.monotonic()
            with open(self.output, "w") as out:
                self.run = children.start(command, stdout=out, stderr=subprocess.STDOUT)
            self.memory: dict[str, list[tuple[float, float]]] = {}
            self._memory_at = 0.0
            self.client = self._connect()
        except BaseException:
            self.close()
            raise

    def _make_hosts(self, actors: int) -> pathlib.Path:
        """A host (network namespace) for each process, this one joined to their bridge too;
        the file that tells `flappy-dist run` where each process goes."""
        why = lab.missing()
        if why:
            raise lab.LabError(why)
        names = ["server", "learner", *(f"actor-{i}" for i in range(actors))]
        tag = f"fc{os.getpid() % 100000}"
        self.hosts = lab.Hosts(tag, names, net=os.getpid() % 200 + 20, join=True)
        self.address = f"{self.hosts.address['server']}:{self.port}"
        path = self.run_dir / "hosts.json"
        netns = {n: {"netns": self.hosts.ns(n), "address": self.hosts.address[n]} for n in names}
        path.write_text(json.dumps(netns, indent=2) + "\n")
        return path

    def close(self) -> None:
        """The namespaces and the small disk removed (also after a failure, or a Ctrl-C)."""
        if self.client is not None:
            self.client.close()
        if self.run is not None and self.run.poll() is None:  # a failed start: stop it first
            self.run.kill()
            self.run.wait(60)
        if self.hosts is not None:
            self.hosts.close()
        if self.disk is not None:
            self.disk.close()

    def _connect(self) -> ReplayClient:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if self.run.poll() is not None:
                raise RuntimeError(
                    f"the run exited ({self.run.returncode}) before it served: "
                    + self.output.read_text()[-2000:]
                )
            try:
                return ReplayClient(self.address, timeout=5.0)
            except ReplayError:
                if time.monotonic() > deadline:
                    raise
                self._sample_memory()

    def info(self):
        """ServerInfo, or None while the server is away."""
        self._sample_memory()
        try:
            return self.client.server_info()
        except ReplayError:
            return None

    def train_step(self) -> int | None:
        return self.published()[0]

    def published(self) -> tuple[int | None, int]:
        """(train step, version) of the weights the server holds; (None, 0) while it is away."""
        info = self.info()
        if info is None:
            return None, 0
        params = published.parse(info.params)
        return params.train_step, params.version

    def _sample_memory(self) -> None:
        now = time.monotonic()
        if now - self._memory_at < MEMORY_EVERY_S:
            return
        self._memory_at = now
        for name, pid in run_processes(self.run.pid).items():
            mb = resident_mb(pid)
            if mb is not None:
                self.memory.setdefault(name, []).append((now - self.started, mb))

    def wait_for(self, predicate, timeout: float) -> float | None:
        """Seconds until ``predicate()`` held, or None after ``timeout`` s."""
        start = time.monotonic()
        while time.monotonic() - start < timeout:
            if self.run.poll() is not None:
                return None
            if predicate():
                return time.monotonic() - start
            time.sleep(POLL_S)
        return None

    def items(self) -> tuple[audit.TableItems | None, str]:
        """The table's items, through a checkpoint the server writes now (its path in
        ``self.saved``), or None and why not."""
        try:
            self.saved = pathlib.Path(self.client.checkpoint())
        except ReplayError as error:
            return None, str(error)
        name = self.config.learner.table
        return audit.read_items(self.saved, list(self.config.tables))[name], ""

    def fleet_resends(self) -> tuple[int, int]:
        """(reconnects, chunks resent) of the actors' writers, summed; (0, 0) while the server
        is away."""
        info = self.info()
        if info is None:
            return 0, 0
        return sum(a.reconnects for a in info.actors), sum(a.chunks_resent for a in info.actors)

    def fault(self, kind: str, rng: random.Random, stall_s: float) -> FaultResult:
        before_items, why = self.items()
        step_before, version_before = self.published()
        step_before = step_before or 0
        resends_before = self.fleet_resends()
        saved = newest_checkpoint(self.run_dir / "checkpoints")
        saved_step = int(saved.stem.split("-")[1]) if saved else 0
        names = run_processes(self.run.pid)
        actors = sorted(n for n in names if n.startswith("actor")) or ["-"]
        target = {
            "learner": "learner",
            "actor": rng.choice(actors),
            "link": rng.choice(["learner", *actors]),
            "slow": rng.choice(["server", "learner", *actors]),
        }.get(kind, "server")
        result = FaultResult(kind, time.monotonic() - self.started, step_before, False, None)
        if target not in names:
            result.note, result.skipped = f"{target} was not running", True
            return result
        if before_items is None:
            result.note = f"the table could not be read before the fault ({why})"
            result.skipped = True
            return result
        hit = time.monotonic()
        self._inject(kind, target, names[target], stall_s, step_before, result)
        lowest = [None]  # the lowest step the new learner published

        def resumed() -> bool:
            step, version = self.published()
            if step is None:
                return False
            if kind == "learner":  # the new learner's first publication is where it resumed
                if version <= version_before:
                    return False
                if lowest[0] is None or step < lowest[0]:
                    lowest[0] = step
                return step > lowest[0]
            return step > step_before

        waited = self.wait_for(resumed, RECOVER_TIMEOUT_S)
        result.recovered = waited is not None
        result.recover_s = None if waited is None else time.monotonic() - hit
        if kind == "learner" and lowest[0] is not None:
            result.learner_went_back = lowest[0] < saved_step
            result.updates_lost = max(0, step_before - lowest[0])
        if kind == "torn-checkpoint" and result.recovered:
            self._check_torn(result)
        if not result.recovered:
            result.note = result.note or "training did not resume"
            return result
        after_items, why = self.items()
        if after_items is None:
            result.recovered = False
            result.note = f"the table could not be read after the fault ({why})"
            return result
        finding = audit.compare(before_items, after_items)
        result.items_checked = len(before_items.items)
        result.items_lost, result.items_changed = finding.lost, finding.changed
        result.items_duplicated, result.counters_off = finding.duplicated, finding.counters_off
        result.broken_episodes, result.evicted = finding.broken_episodes, finding.evicted
        reconnects, resent = self.fleet_resends()
        result.reconnects = max(0, reconnects - resends_before[0])
        result.chunks_resent = max(0, resent - resends_before[1])
        return result

    def _inject(self, kind, target, pid, stall_s, step_before, result) -> None:
        """The fault itself; what its own rule finds wrong goes in ``result.broken_rule``."""
        if kind == "stall":
            stall(pid, stall_s)
        elif kind in ("link", "partition"):
            self.hosts.link(target, "down")
            try:
                time.sleep(stall_s)
            finally:
                self.hosts.link(target, "up")
        elif kind == "slow":
            self.hosts.slow(target, SLOW_RATE)
            try:
                time.sleep(stall_s)
            finally:
                self.hosts.slow(target, None)
        elif kind == "disk-full":
            self._fill_disk(stall_s, step_before, result)
        elif kind == "torn-checkpoint":
            self.torn = self._tear_newest_checkpoint()
            os.kill(pid, signal.SIGKILL)
        else:  # kill -9 of a process
            os.kill(pid, signal.SIGKILL)

    def _tear_newest_checkpoint(self, tries: int = 5) -> pathlib.Path | None:
        """A checkpoint the server writes now, cut to half its length, once it is still the
        newest after the cut (one the server's timer wrote meanwhile would be the restart's
        first, and the torn one never read: then another); None after ``tries``."""
        for _ in range(tries):
            path = pathlib.Path(self.client.checkpoint())
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
            if sorted(path.parent.glob(f"*{checkpoint.SUFFIX}"))[-1] == path:
                return path
        return None

    def _fill_disk(self, full_s: float, step_before: int, result: FaultResult) -> None:
        """The checkpoint folder's disk filled up (what its checkpoints leave) for ``full_s`` s
        (longer, up to DISK_FULL_PROGRESS_S, until training goes on): a checkpoint asked for
        must be written whole by making room (older checkpoints of its own removed, as
        ServerInfo counts) or refused saying there is no room, as ServerInfo says; training
        must go on, no partial file may stay."""
        wrong = []
        before = self.info()
        removed = before.checkpoints.removed_for_room if before is not None else 0
        self.disk.fill()
        try:
            try:
                path = self.client.checkpoint()
                info = self.info()
                if info is not None and info.checkpoints.removed_for_room <= removed:
                    wrong.append("a checkpoint was written on a full disk, no room made")
                checkpoint.read(path)  # whole
            except ReplayError as error:
                info = self.info()
                if "No space left" not in str(error):
                    wrong.append(f"the refusal does not say the disk is full: {error}")
                elif info is not None and "No space left" not in info.checkpoints.last_error:
                    wrong.append("ServerInfo's checkpoints do not say the disk is full")
            except checkpoint.CorruptCheckpoint as error:
                wrong.append(f"the checkpoint written on a full disk does not read: {error}")
            window = max(full_s, DISK_FULL_PROGRESS_S)
            went_on = self.wait_for(lambda: (self.train_step() or 0) > step_before, window)
            if went_on is None:
                wrong.append(f"training stood still for the {window:g} s the disk was full")
            time.sleep(max(0.0, full_s - (went_on or full_s)))
            partial = left_behind(self.disk.folder)
            if partial:
                wrong.append(f"partial checkpoints left behind: {partial}")
        finally:
            self.disk.free()
        result.broken_rule = "; ".join(wrong)

    def _check_torn(self, result: FaultResult) -> None:
        """The restarted server passed over the torn checkpoint, said so, and loaded another."""
        info = self.info()
        if self.torn is None or info is None:
            result.note = "the torn checkpoint was not the newest at the kill: not checked"
            return
        shown = info.checkpoints
        if not any(s.startswith(f"skipping checkpoint {self.torn}:") for s in shown.skipped):
            result.broken_rule = f"the restart did not report the torn {self.torn.name}"
        elif not shown.restored or shown.restored == str(self.torn):
            result.broken_rule = f"the restart loaded {shown.restored or 'nothing'}"

    def finish(self, timeout: float) -> tuple[int | None, str, int]:
        """Let the run train on for up to ``timeout`` s (0: stop it now, as Ctrl-C does), then
        stop it, unless it ended by itself first (its learner done); its exit code (None:
        stopped), run.log, and the train steps it published meanwhile."""
        deadline = time.monotonic() + timeout
        first = last = None
        while self.run.poll() is None and time.monotonic() < deadline:
            step = self.train_step()
            if step is not None:
                first, last = first if first is not None else step, step
            time.sleep(1.0)
        if self.run.poll() is None:
            self.run.send_signal(signal.SIGINT)
            self.run.wait(300)
            code = None
        else:
            code = self.run.returncode
        trained = 0 if first is None else last - first
        return code, (self.run_dir / "logs" / "run.log").read_text(), trained


def checkpoint_disk_mb(config) -> int:
    """The size of the server's checkpoint disk for disk-full: room for the checkpoints the
    server keeps and one more being written, each at most its full tables' raw bytes, and
    64 MB (the disk-full fault fills what they leave)."""
    full = sum(
        t.max_size * (sum(f.nbytes(1) for f in t.signature.fields) + ITEM_OVERHEAD)
        for t in config.tables
    )
    return (KEEP_CHECKPOINTS + 1) * full // (1 << 20) + 64


def run_chaos(
    config,
    overrides: list[str],
    actors: int,
    faults: int,
    seed: int,
    run_dir: pathlib.Path,
    gap_s: tuple[float, float] = (5.0, 15.0),
    stall_s: float = 15.0,
    kinds: tuple[str, ...] = LOCAL_KINDS,
    finish_timeout_s: float = 300.0,
    minutes: float | None = None,
    log=print,
    hosts: str = "local",
) -> dict:
    """Run, inject ``faults`` faults (kinds in turn, in a seeded order, at seeded moments),
    let the run finish its train steps (or its ``minutes``); the report as a dict (see
    ``summary``). ``hosts``: "local", or "netns" (a host each: needed by NETWORK_KINDS).
    Raises lab.LabError if the machine cannot make the hosts or the small disk."""
    if hosts != "netns" and set(kinds) & set(NETWORK_KINDS):
        raise lab.LabError(
            f"fault kinds {sorted(set(kinds) & set(NETWORK_KINDS))} cut links between hosts: "
            "give --hosts netns"
        )
    rng = random.Random(seed)
    disk_mb = checkpoint_disk_mb(load(config, overrides)) if "disk-full" in kinds else None
    chaos = Chaos(config, overrides, actors, run_dir, minutes, hosts, disk_mb)
    results: list[FaultResult] = []
    interrupted = False
    try:
        if chaos.wait_for(lambda: (chaos.train_step() or 0) > 0, START_TIMEOUT_S) is None:
            raise RuntimeError("training did not start: see " + str(run_dir / "logs"))
        log(f"chaos: training started; {faults} faults, seed {seed}")
        order = []
        while len(order) < faults:
            order += rng.sample(kinds, len(kinds))
        budget = chaos.config.learner  # --minutes replaces the config's budget (run's rule)
        total = None if minutes else budget.train_steps
        seconds = 60 * (minutes or budget.train_minutes or math.inf)

        def near_end() -> bool:
            steps_done = total is not None and (chaos.train_step() or 0) >= 0.9 * total
            return steps_done or time.monotonic() - chaos.started >= 0.9 * seconds

        for i, kind in enumerate(order[:faults]):
            time.sleep(rng.uniform(*gap_s))
            if near_end():
                log("chaos: the run is near its end: no more faults")
                break
            result = chaos.fault(kind, rng, stall_s)
            results.append(result)
            if result.skipped:
                log(f"chaos: fault {i + 1} {kind}: skipped ({result.note})")
                continue
            log(
                f"chaos: fault {i + 1} {kind}: "
                + (
                    f"recovered in {result.recover_s:.1f} s, {result.items_checked} items "
                    f"checked, lost {result.items_lost}, duplicated {result.items_duplicated}, "
                    f"{result.chunks_resent} chunks resent"
                    + (f"; BROKEN: {result.broken_rule}" if result.broken_rule else "")
                    + (f"; {result.note}" if result.note else "")
                    if result.recovered
                    else f"NOT recovered ({result.note})"
                )
            )
            if not result.recovered:
                break
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if minutes:  # a run of so many minutes (a soak) lasts them, whatever the faults took
            left = 60 * minutes - (time.monotonic() - chaos.started)
            finish_timeout_s = max(finish_timeout_s, left + 300)
        try:
            code, run_log, trained = chaos.finish(0 if interrupted else finish_timeout_s)
        finally:
            chaos.close()
    report = summary(results, chaos.memory)
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    report["run"] = {
        "exit_code": code,
        "finished": "learner: finished at step" in learner_log,  # its whole budget
        "stopped": code is None and not interrupted,  # by chaos, once the finish time was up
        "finish_s": finish_timeout_s,
        "finish_steps": trained,  # train steps published after the last fault
        "restarts": _last_restarts(run_log),
        "errors": sum(log_text.count("Traceback") for log_text in _logs(run_dir)),
    }
    report["seed"], report["faults_planned"] = seed, faults
    return report


def _last_restarts(run_log: str) -> str:
    """What the run's last line on restarts says ("server 1, learner 2"), or ""."""
    lines = [line for line in run_log.splitlines() if " restarts: " in line]
    return lines[-1].rsplit("restarts: ", 1)[1] if lines else ""


def _logs(run_dir: pathlib.Path):
    for path in sorted((run_dir / "logs").glob("*.log")):
        yield path.read_text(errors="replace")


def summary(results: list[FaultResult], memory: dict) -> dict:
    by_kind = {}
    for kind in sorted({r.kind for r in results}):
        rows = [r for r in results if r.kind == kind]
        times = sorted(r.recover_s for r in rows if r.recover_s is not None)
        by_kind[kind] = {
            "injected": len(rows),
            "survived": sum(r.survived for r in rows),
            "items_checked": sum(r.items_checked for r in rows),
            "items_lost": sum(r.items_lost + r.items_changed for r in rows),
            "items_duplicated": sum(r.items_duplicated for r in rows),
            "broken_episodes": sum(r.broken_episodes for r in rows),
            "reconnects": sum(r.reconnects for r in rows),
            "chunks_resent": sum(r.chunks_resent for r in rows),
            "rule_broken": sum(bool(r.broken_rule) for r in rows),
            "skipped": sum(r.skipped for r in rows),
            "recover_p50_s": round(statistics.median(times), 1) if times else None,
            "recover_max_s": round(times[-1], 1) if times else None,
            "updates_lost_max": max((r.updates_lost for r in rows), default=0),
        }
    return {
        "faults": by_kind,
        "all_survived": all(r.survived for r in results),
        "memory_mb_per_hour": {
            role: None if slope_per_hour(points) is None else round(slope_per_hour(points), 1)
            for role, points in sorted(memory.items())
        },
        "memory_mb_last": {role: round(points[-1][1]) for role, points in sorted(memory.items())},
        "memory_mb": {  # the samples: (seconds since the start, MB) of each process
            role: [(round(t), round(mb, 1)) for t, mb in points]
            for role, points in sorted(memory.items())
        },
        "details": [dataclasses.asdict(r) for r in results],
    }


def print_report(report: dict, out=sys.stdout) -> None:
    print(
        f"{'fault':15} {'injected':>8} {'survived':>8} {'checked':>8} {'lost':>5} "
        f"{'doubled':>7} {'recover p50':>11} {'max':>6} {'updates lost':>12} {'resent':>6}",
        file=out,
    )
    for kind, row in report["faults"].items():
        p50 = "-" if row["recover_p50_s"] is None else f"{row['recover_p50_s']:.1f} s"
        top = "-" if row["recover_max_s"] is None else f"{row['recover_max_s']:.1f} s"
        print(
            f"{kind:15} {row['injected']:>8} {row['survived']:>8} {row['items_checked']:>8} "
            f"{row['items_lost']:>5} {row['items_duplicated']:>7} {p50:>11} {top:>6} "
            f"{row['updates_lost_max']:>12,} {row['chunks_resent']:>6,}",
            file=out,
        )
    for r in report["details"]:
        if r["skipped"]:
            print(f"  {r['kind']} at {r['at_s']:.0f} s: skipped: {r['note']}", file=out)
        if r["broken_rule"] or r["broken_episodes"]:
            print(
                f"  {r['kind']} at {r['at_s']:.0f} s: {r['broken_rule'] or ''}"
                + (f" {r['broken_episodes']} episodes with a gap" if r["broken_episodes"] else ""),
                file=out,
            )
    run = report["run"]
    finished = "finished its training" if run["finished"] else "NOT finished"
    if run["stopped"]:
        finished = (
            f"stopped {run['finish_s'] / 60:g} min after the last fault, "
            f"{run['finish_steps']:,} train steps in them"
        )
    print(
        f"run: exit {'- (stopped by chaos)' if run['exit_code'] is None else run['exit_code']}, "
        f"{finished}, restarts: {run['restarts'] or 'none'}, "
        f"tracebacks in logs: {run['errors']}",
        file=out,
    )
    slopes = ", ".join(
        f"{role} {slope if slope is not None else '?'} MB/h ({report['memory_mb_last'][role]} MB)"
        for role, slope in report["memory_mb_per_hour"].items()
    )
    print(f"resident memory: {slopes or 'not sampled (run shorter than a minute)'}", file=out)


def to_json(report: dict, path) -> None:
    pathlib.Path(path).write_text(json.dumps(report, indent=2) + "\n")
