"""The learning curve of a run: the learner's newest checkpoint evaluated every few minutes.

Each evaluation is a ``flappy-dist eval --json`` child process on one core (greedy, a budget of
``steps`` env steps over EVAL_ENVS envs, score limit 1000, private zone 15, seeds from EVAL_SEED
up, which no config is tuned on): a fixed cost, whatever the bird, so that it never eats the
run. Its result is one row of ``RUN_DIR/curve.csv``: pipes per crash and its 95 % interval, the
pipes and crashes it counts, and the mean and max of the episodes that ended. The checkpoint
under evaluation is copied first (the learner rotates its checkpoints); the one with the most
pipes per crash so far becomes ``RUN_DIR/best.pt``, and copies of the ``keep`` best stay in
``RUN_DIR/candidates/`` for the end-of-run choice (selection.py); a resumed run appends to the
curve. When the run ends normally, ``finish`` waits for the evaluation under way and evaluates
the learner's last checkpoint too, with every other process stopped.
"""

import csv
import json
import math
import os
import pathlib
import shutil
import subprocess
import threading
import time

from flappy_dist import children, selection
from flappy_dist.learner import newest_checkpoint

EVAL_SEED = 1_000_000
EVAL_ENVS = 16  # few envs: episodes long enough to meet what a strong bird meets
SCORE_LIMIT = 1000
FINISH_TIMEOUT_S = 900.0  # the longest a final evaluation may take
COLUMNS = (
    "wall_s",
    "train_step",
    "env_steps",
    "pipes_per_crash",  # empty: no crash (more than pipes_per_crash_low)
    "pipes_per_crash_low",  # its 95 % interval
    "pipes_per_crash_high",  # empty: no upper bound (no crash)
    "pipes",
    "crashes",
    "mean_score",  # of the episodes that ended (empty: none did)
    "max_score",
    "episodes",
    "checkpoint",
)


def merit(row: dict) -> tuple[float, int]:
    """What best.pt is chosen by in the run (selection.merit of the row)."""
    return selection.merit(row["pipes_per_crash"], row["train_step"])


class Curve:
    def __init__(self, run_dir: pathlib.Path, every_s: float, steps: int, log, keep: int = 0):
        """Evaluate every ``every_s`` s on ``steps`` env steps; keep copies of the ``keep``
        best checkpoints evaluated."""
        self.run_dir, self.every_s, self.steps, self.log = run_dir, every_s, steps, log
        self.keep = keep
        self.path = run_dir / "curve.csv"
        self.start = time.monotonic()
        self.next_at = self.start + every_s
        self.best = (-math.inf, -1)
        self.env_steps = 0  # the table's inserts at the last poll
        self.evaluated: set[str] = set()  # checkpoint names
        self.merits: dict[str, tuple] = {}  # of the checkpoints evaluated, by name
        self._running = None  # (process, row so far, checkpoint, its output file)
        if self.path.exists():  # a resumed run: go on with its curve, its clock and its best
            with open(self.path, newline="") as f:
                reader = csv.DictReader(f)
                rows = list(reader)
            if tuple(reader.fieldnames or ()) != COLUMNS:  # a curve of an older version
                older = self.path.with_name("curve-before.csv")
                os.replace(self.path, older)
                log(f"{self.path} has other columns: kept as {older}, a new curve begins")
                rows = []
            if rows:
                self.start -= float(rows[-1]["wall_s"])
                self.merits = {r["checkpoint"]: merit(r) for r in rows}
                self.best = max(self.merits.values())
                self.evaluated = set(self.merits)
        if not self.path.exists():
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(COLUMNS)

    def poll(self, env_steps: int) -> None:
        """Start an evaluation when one is due; record the one that finished."""
        self.env_steps = env_steps
        if self._running is not None:
            if self._running[0].poll() is None:
                return
            self._record(*self._running)
        now = time.monotonic()
        checkpoint = newest_checkpoint(self.run_dir / "checkpoints")
        if now < self.next_at or checkpoint is None or checkpoint.name in self.evaluated:
            return  # not due, or no checkpoint newer than the last one evaluated
        self.next_at = now + self.every_s
        self._start(checkpoint)

    def finish(self, stop: threading.Event) -> None:
        """The run is over: wait for the evaluation under way, then evaluate the last
        checkpoint unless that was it. Setting ``stop`` cuts this short."""
        if self._running is not None:
            self._wait(stop)
        checkpoint = newest_checkpoint(self.run_dir / "checkpoints")
        done = self._running is not None or stop.is_set()  # cut short, or timed out
        if not done and checkpoint is not None and checkpoint.name not in self.evaluated:
            self._start(checkpoint)
            self._wait(stop)
        self.close()

    def _wait(self, stop: threading.Event) -> None:
        process, _, checkpoint, _ = self._running
        deadline = time.monotonic() + FINISH_TIMEOUT_S
        while process.poll() is None:
            if stop.wait(0.5):
                return
            if time.monotonic() > deadline:
                self.log(f"evaluation of {checkpoint.name} took over {FINISH_TIMEOUT_S:.0f} s")
                return
        self._record(*self._running)

    def _start(self, checkpoint: pathlib.Path) -> None:
        step = int(checkpoint.stem.split("-")[1])
        row = {
            "wall_s": round(time.monotonic() - self.start),
            "train_step": step,
            "env_steps": self.env_steps,
        }
        self.evaluated.add(checkpoint.name)
        candidate = self.run_dir / "evaluating.pt"
        shutil.copyfile(checkpoint, candidate)
        # into a file, not a pipe: a weak bird's JSON (every episode's record) outgrows a pipe's
        # buffer, and a child blocked on a full pipe never ends
        output = open(self.run_dir / "evaluating.json", "w+")  # noqa: SIM115 (read at its end)
        process = children.start(
            selection.eval_command(candidate, self.steps, EVAL_ENVS, EVAL_SEED + step, SCORE_LIMIT),
            stdout=output,
            stderr=subprocess.DEVNULL,
        )
        self._running = (process, row, checkpoint, output)

    def _record(self, process, row: dict, checkpoint: pathlib.Path, output) -> None:
        self._running = None
        output.seek(0)
        text = output.read()
        output.close()
        try:
            result = json.loads(text)
        except json.JSONDecodeError:
            self.log(f"evaluation of {checkpoint} failed (exit {process.returncode})")
            return
        ratio, (low, high) = result["pipes_per_crash"], result["pipes_per_crash_95"]
        mean = result["mean_score"]
        row.update(
            pipes_per_crash="" if ratio is None else round(ratio, 2),
            pipes_per_crash_low=round(low, 2),
            pipes_per_crash_high="" if high is None else round(high, 2),
            pipes=result["pipes"],
            crashes=result["crashes_total"],
            mean_score="" if mean is None else round(mean, 2),
            max_score=result["max_score"],
            episodes=result["episodes"],
            checkpoint=checkpoint.name,
        )
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([row[c] for c in COLUMNS])
        self.merits[checkpoint.name] = merit(row)
        evaluated = self.run_dir / "evaluating.pt"
        if self.keep:
            ranked = sorted(self.merits, key=self.merits.get, reverse=True)
            selection.keep_candidate(self.run_dir, evaluated, checkpoint.name, ranked, self.keep)
        if merit(row) > self.best:
            self.best = merit(row)
            os.replace(evaluated, self.run_dir / "best.pt")
        shown = "no crash" if ratio is None else f"{ratio:.1f}"
        self.log(
            f"eval at step {row['train_step']:,}: {shown} pipes per crash (95 %: {low:.0f} to "
            f"{'-' if high is None else f'{high:.0f}'}; {result['pipes']:,} pipes, "
            f"{result['crashes_total']} crashes in {self.steps:,} steps), max "
            f"{result['max_score']} pipes"
        )

    def close(self) -> None:
        if self._running is not None:
            self._running[0].kill()
            self._running[0].wait()
            self._running[3].close()
            self._running = None
        (self.run_dir / "evaluating.pt").unlink(missing_ok=True)
        (self.run_dir / "evaluating.json").unlink(missing_ok=True)
