"""The learning curve of a run: the learner's newest checkpoint evaluated every few minutes.

Each evaluation is a ``flappy-dist eval --json`` child process (greedy, ``episodes`` episodes,
score limit 1000, private zone 15, seeds from EVAL_SEED up, which no config is tuned on); its
result is one row of ``RUN_DIR/curve.csv``. The checkpoint under evaluation is copied first
(the learner rotates its checkpoints); the one with the best mean so far becomes
``RUN_DIR/best.pt``.
"""

import csv
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

from flappy_dist.learner import newest_checkpoint

EVAL_SEED = 1_000_000
SCORE_LIMIT = 1000
COLUMNS = ("wall_s", "train_step", "env_steps", "mean_score", "max_score", "episodes", "checkpoint")


class Curve:
    def __init__(self, run_dir: pathlib.Path, every_s: float, episodes: int, log):
        self.run_dir, self.every_s, self.episodes, self.log = run_dir, every_s, episodes, log
        self.path = run_dir / "curve.csv"
        self.start = time.monotonic()
        self.next_at = self.start + every_s
        self.best = float("-inf")
        self._running = None  # (process, row so far, checkpoint)
        with open(self.path, "w", newline="") as f:
            csv.writer(f).writerow(COLUMNS)

    def poll(self, env_steps: int) -> None:
        """Start an evaluation when one is due; record the one that finished."""
        if self._running is not None:
            process, row, checkpoint = self._running
            if process.poll() is None:
                return
            self._running = None
            self._record(process, row, checkpoint)
        now = time.monotonic()
        checkpoint = newest_checkpoint(self.run_dir / "checkpoints")
        if now < self.next_at or checkpoint is None:
            return
        self.next_at = now + self.every_s
        step = int(checkpoint.stem.split("-")[1])
        row = {"wall_s": round(now - self.start), "train_step": step, "env_steps": env_steps}
        candidate = self.run_dir / "evaluating.pt"
        shutil.copyfile(checkpoint, candidate)
        process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "flappy_dist",
                "eval",
                "--checkpoint",
                str(candidate),
                "--episodes",
                str(self.episodes),
                "--score-limit",
                str(SCORE_LIMIT),
                "--seed",
                str(EVAL_SEED + step),
                "--json",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        self._running = (process, row, checkpoint)

    def _record(self, process, row: dict, checkpoint: pathlib.Path) -> None:
        try:
            result = json.loads(process.stdout.read())
        except json.JSONDecodeError:
            self.log(f"evaluation of {checkpoint} failed (exit {process.returncode})")
            return
        row.update(
            mean_score=round(result["mean_score"], 2),
            max_score=result["max_score"],
            episodes=result["episodes"],
            checkpoint=checkpoint.name,
        )
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([row[c] for c in COLUMNS])
        if result["mean_score"] > self.best:
            self.best = result["mean_score"]
            os.replace(self.run_dir / "evaluating.pt", self.run_dir / "best.pt")
        self.log(
            f"eval at step {row['train_step']:,}: mean {result['mean_score']:.1f}, "
            f"max {result['max_score']} pipes ({self.episodes} episodes); best {self.best:.1f}"
        )

    def close(self) -> None:
        if self._running is not None:
            self._running[0].kill()
            self._running[0].wait()
        (self.run_dir / "evaluating.pt").unlink(missing_ok=True)
