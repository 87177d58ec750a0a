"""The end-of-run choice of ``best.pt``: the strongest in-run candidates played again on a
budget that can rank strong birds.

An in-run evaluation (curve.py) plays a fixed, small budget so that it never eats the run: a
strong bird crashes 0-2 times in it, too few to rank the later checkpoints. So when a run ends,
the K best checkpoints of its in-run evaluations (the last checkpoint always one of them: the
K - 1 best others and the last; and the last's weight average, learner.average_from) play
``steps`` greedy env steps each (fewer for one that crashes
FINAL_CRASHES times first), on the same games (seeds from FINAL_SEED, apart from the in-run
evaluations' and from ablate's), spread over the cores, with no score limit; the one with
the most pipes per crash becomes ``RUN_DIR/best.pt``. The table (checkpoint, update, in-run
and final pipes per crash with its 95 % interval) goes to ``RUN_DIR/final.csv`` and to the
run's log; each candidate's episodes (score, steps, what ended it, where a crash touched) to
``RUN_DIR/final/CHECKPOINT.json``, for ``flappy-dist analyze --eval``.

``eval_json`` runs one ``flappy-dist eval --json`` child; the in-run evaluations and ablate use
its command too.
"""

import csv
import json
import math
import os
import pathlib
import shutil
import tempfile
import threading
import time

from flappy_dist import children

FINAL_SEED = 3_000_000
FINAL_ENVS = 32  # per process
MAX_PROCESSES = 16
# Enough for a bird of ~5,000 pipes per crash (~38 env steps a pipe; the 60-minute runs of
# cpu.yaml make 5,000-8,000) to crash ~20 times: its pipes per crash known to 0.65-1.64x
# (95 %), where the in-run budget leaves it at 0-2 crashes; ~90 s a candidate on 2 cores.
DEFAULT_STEPS = 4_000_000
# A candidate stops once it has crashed this often: its pipes per crash then known to
# 0.76-1.35x (95 %), as the budget knows a bird of ~2,000; a weak one (a 10-minute run's) so
# takes seconds, not the budget's ~90 s.
FINAL_CRASHES = 50
DEFAULT_CANDIDATES = 3
CANDIDATES_DIR = "candidates"  # copies of the in-run evaluations' best checkpoints
TABLE = "final.csv"
TIMEOUT_S = 3600.0  # the longest one candidate's final evaluation may take
COLUMNS = (
    "checkpoint",
    "train_step",
    "in_run_pipes_per_crash",  # empty: no crash in the in-run evaluation, or none was made
    "pipes_per_crash",  # empty: no crash (more than pipes_per_crash_low)
    "pipes_per_crash_low",
    "pipes_per_crash_high",  # empty: no upper bound (no crash)
    "pipes",
    "crashes",
    "steps",
    "chosen",  # 1 for the checkpoint that became best.pt
)


def merit(pipes_per_crash, train_step) -> tuple[float, int]:
    """What a checkpoint is ranked by: pipes per crash; with no crash, above any bird that
    crashed. Ties go to the later checkpoint: "no crash" on a fixed budget is a lower bound
    alike for all that reach it (a run of 60 minutes had 12 such in-run evaluations; the first
    of them, at 64,000 updates, then made 778 pipes per crash in the final selection, later ones
    6,623 and 9,935: docs/results.md)."""
    ratio = math.inf if pipes_per_crash in ("", None) else float(pipes_per_crash)
    return ratio, int(train_step)


def eval_processes() -> int:
    """Eval processes for a measurement over every core (the result is the same in any
    number)."""
    return max(1, min(os.cpu_count() or 1, MAX_PROCESSES))


def eval_command(
    checkpoint, steps: int, envs: int, seed: int, score_limit, processes=1, out=None, crashes=None
):
    """``flappy-dist eval --json`` of ``checkpoint`` on a budget of ``steps`` env steps
    (``out``: also every episode's record into that file; ``crashes``: or until that many)."""
    limit = "none" if score_limit is None else str(score_limit)
    return [
        "eval",
        *("--checkpoint", str(checkpoint), "--steps", str(steps), "--envs", str(envs)),
        *("--seed", str(seed), "--score-limit", limit, "--processes", str(processes), "--json"),
        *(() if out is None else ("--out", str(out))),
        *(() if crashes is None else ("--crashes", str(crashes))),
    ]


def eval_json(command: list[str], timeout_s: float, stop: threading.Event | None = None):
    """Run an eval ``command`` (eval_command's); its JSON result, or None if ``stop`` was set
    first. RuntimeError if it fails or takes over ``timeout_s``."""
    stop = stop or threading.Event()
    # into a file, not a pipe: a weak bird's JSON (every episode's record) outgrows a pipe's
    # buffer, and a child blocked on a full pipe never ends
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        process = children.start(command, stdout=out, stderr=err, text=True)
        deadline = time.monotonic() + timeout_s
        while process.poll() is None:
            if stop.wait(0.5) or time.monotonic() > deadline:
                process.kill()
                process.wait()
                if stop.is_set():
                    return None
                raise RuntimeError(f"`flappy-dist {' '.join(command)}` took over {timeout_s:.0f} s")
        out.seek(0)
        err.seek(0)
        if process.returncode != 0:
            raise RuntimeError(
                f"`flappy-dist {' '.join(command)}` failed (exit {process.returncode}): "
                f"{err.read().strip()[-500:]}"
            )
        return json.loads(out.read())


def keep_candidate(run_dir: pathlib.Path, evaluated: pathlib.Path, name: str, ranked, keep: int):
    """Keep a copy of the checkpoint ``evaluated`` (named ``name``) in RUN_DIR/candidates/ if it
    is among the ``keep`` best of ``ranked`` (checkpoint names, best first); drop the copies
    that fell out of them."""
    folder = run_dir / CANDIDATES_DIR
    folder.mkdir(exist_ok=True)
    best = set(ranked[:keep])
    if name in best:
        shutil.copyfile(evaluated, folder / name)
    for copy in folder.glob("*.pt"):
        if copy.name not in best:
            copy.unlink()


def candidates(rows: list[dict], last: str, k: int) -> list[str]:
    """The checkpoints to play again: the k - 1 best of the in-run evaluations ``rows``
    (curve.csv's) other than ``last``, best first, then ``last``."""
    others = [r for r in rows if r["checkpoint"] != last]
    others.sort(key=lambda r: merit(r["pipes_per_crash"], r["train_step"]), reverse=True)
    return [r["checkpoint"] for r in others[: max(k - 1, 0)]] + [last]


def average_candidate(last: pathlib.Path, folder: pathlib.Path) -> pathlib.Path | None:
    """The weight average that learner checkpoint ``last`` holds (learner.average_from), as a
    model file ``average-STEP.pt`` in ``folder``; None if it holds none."""
    import torch

    from flappy_dist.learner import load_checkpoint

    state = load_checkpoint(last)
    if "average" not in state:
        return None
    folder.mkdir(exist_ok=True)
    path = folder / f"average-{state['step']:09d}.pt"
    record = {"model_config": state["model_config"], "policy": state["average"]}
    record |= {"averaged": state["averaged"], "step": state["step"]}
    torch.save(record, path.with_suffix(".tmp"))
    os.replace(path.with_suffix(".tmp"), path)
    return path


def choose(
    run_dir: pathlib.Path,
    last: pathlib.Path,
    k: int,
    steps: int,
    log,
    stop: threading.Event | None = None,
) -> list[dict] | None:
    """Play the candidates again (and the weight average of ``last``, if it holds one) and
    make the winner best.pt; the rows of final.csv (in
    candidate order), or None when there is nothing to choose (fewer than two candidates) or
    ``stop`` cut it short (best.pt then stays the in-run evaluations' best)."""
    with open(run_dir / "curve.csv", newline="") as f:
        in_run = {r["checkpoint"]: r for r in csv.DictReader(f)}
    names = candidates(list(in_run.values()), last.name, k)
    files = {n: run_dir / CANDIDATES_DIR / n for n in names[:-1]}
    files[last.name] = last
    names = [n for n in names if files[n].is_file()]
    average = average_candidate(last, run_dir / CANDIDATES_DIR)
    if average is not None:
        names.append(average.name)
        files[average.name] = average
    if len(names) < 2:
        return None
    processes = eval_processes()
    log(
        f"final selection: {len(names)} checkpoints ({', '.join(names)}), {steps:,} greedy steps "
        f"each (or until {FINAL_CRASHES} crashes) on seeds from {FINAL_SEED:,}, "
        f"{processes} processes"
    )
    rows = []
    (run_dir / "final").mkdir(exist_ok=True)
    for name in names:
        out = (run_dir / "final" / name).with_suffix(".json")
        command = eval_command(
            files[name], steps, FINAL_ENVS, FINAL_SEED, None, processes, out, FINAL_CRASHES
        )
        started = time.monotonic()
        result = eval_json(command, TIMEOUT_S, stop)
        if result is None:
            log("final selection cut short: best.pt stays the in-run evaluations' best")
            return None
        ratio, (low, high) = result["pipes_per_crash"], result["pipes_per_crash_95"]
        row = {
            "checkpoint": name,
            "train_step": int(pathlib.Path(name).stem.split("-")[1]),
            # None: not played in the run (the weight average)
            "in_run_pipes_per_crash": in_run[name]["pipes_per_crash"] if name in in_run else None,
            "pipes_per_crash": "" if ratio is None else round(ratio, 2),
            "pipes_per_crash_low": round(low, 2),
            "pipes_per_crash_high": "" if high is None else round(high, 2),
            "pipes": result["pipes"],
            "crashes": result["crashes_total"],
            "steps": result["steps"],
            "chosen": 0,
        }
        rows.append(row)
        log(f"final selection: {format_row(row)} ({time.monotonic() - started:.0f} s)")
    winner = max(rows, key=lambda r: merit(r["pipes_per_crash"], r["train_step"]))
    winner["chosen"] = 1
    shutil.copyfile(files[winner["checkpoint"]], run_dir / "best.pt.tmp")
    os.replace(run_dir / "best.pt.tmp", run_dir / "best.pt")
    with open(run_dir / TABLE, "w", newline="") as f:
        writer = csv.DictWriter(f, COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    log(f"best.pt: {winner['checkpoint']} ({run_dir / TABLE}):\n{table(rows)}")
    return rows


def _figure(value) -> str:
    return "no crash" if value in ("", None) else f"{float(value):,.1f}"


def _in_run(value) -> str:
    return "-" if value is None else _figure(value)


def format_row(row: dict) -> str:
    high = row["pipes_per_crash_high"]
    return (
        f"{row['checkpoint']} (update {row['train_step']:,}): "
        f"{_figure(row['pipes_per_crash'])} pipes per crash (95 %: "
        f"{float(row['pipes_per_crash_low']):,.0f} to {'-' if high == '' else f'{high:,.0f}'}; "
        f"{row['pipes']:,} pipes, {row['crashes']} crashes), in-run "
        f"{_in_run(row['in_run_pipes_per_crash'])}"
    )


def table(rows: list[dict]) -> str:
    """The final selection as a Markdown table."""
    lines = [
        "| checkpoint | update | in-run pipes per crash | pipes per crash (95 %) | crashes "
        "| chosen |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        high = r["pipes_per_crash_high"]
        lines.append(
            f"| {r['checkpoint']} | {r['train_step']:,} | {_in_run(r['in_run_pipes_per_crash'])} "
            f"| {_figure(r['pipes_per_crash'])} ({float(r['pipes_per_crash_low']):,.0f}-"
            f"{'' if high == '' else f'{high:,.0f}'}) | {r['crashes']} "
            f"| {'best.pt' if r['chosen'] else ''} |"
        )
    return "\n".join(lines)
