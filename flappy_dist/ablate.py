"""``flappy-dist ablate``: named variants of a config (each a list of ``--set``s) x seeds, each
trained by ``flappy-dist run`` for the same budget (minutes, or learner updates), one run after
another on this machine, then each run's best.pt (the final selection's winner, selection.py)
tested alike: on a fixed budget of env steps, or on the same episodes (``Test``).

Every run lands in OUT/<variant>-s<seed>/ (a whole run directory: curve.csv, logs, ...). The
result, printed as a table and written to OUT/ablation.json, has per variant its pipes per
crash over the seeds (median, worst, best: ``variants``) and per run: pipes per crash and
its 95 % interval, the mean and median of the episodes that ended, updates/s and env steps/s
over the run, the minutes to the first pipe (the first in-run evaluation whose greedy bird
passed one), and the final selection's table (``final``: each candidate's update, in-run and
final pipes per crash, which won; ``last_pipes_per_crash``: the last checkpoint's there);
OUT/ablation.png draws the runs' curves side by side. The step budget's seeds (EVAL_SEED on)
are neither the in-run evaluations', nor the final selection's, nor docs/results.md's tests':
best.pt won on other games than these. The episodes test is docs/results.md's (20 episodes
capped at 3,000 from seed 80,000,000; 100 capped at 10,000 from 90,000,000): every run is then
measured as the README's learning figures are, on the same games.

An ablation longer than one sitting goes on where it stopped (``ablate --resume``): the runs
that OUT/ablation.json holds are kept (``finished_runs``), the one that stopped part way goes
on from its own checkpoints (``run --resume``, its row marked ``resumed``), the rest run.
"""

import csv
import dataclasses
import json
import math
import pathlib
import statistics
import subprocess
import time

from flappy_dist import children, selection
from flappy_dist.learner import load_checkpoint, newest_checkpoint

EVAL_SEED = 2_000_000
EVAL_ENVS = 16
SCORE_LIMIT = 1000
RUN_MARGIN_S = 900  # past a variant's budget: its safety deadline, its last evaluation
SLOWEST_UPDATES_PER_S = 5  # a budget of updates must be done at this pace, or the run is killed
EVAL_TIMEOUT_S = 1800
STEPS_PER_PIPE = 38  # env steps a pipe takes (376,691 for 10,000 pipes)
SLOWEST_TEST_STEPS_PER_S = 500  # an episodes test must go at this pace, or it is killed
ABLATION = "ablation.json"  # OUT's table of every run, written after each


@dataclasses.dataclass(frozen=True)
class Budget:
    """Each run's training budget: minutes, or learner updates (train_steps)."""

    minutes: float | None = None
    train_steps: int | None = None

    def __post_init__(self):
        if (self.minutes is None) == (self.train_steps is None):
            raise ValueError("a budget is minutes or train_steps, one of them")

    def run_arguments(self) -> list[str]:
        if self.minutes is not None:
            return ["--minutes", f"{self.minutes:g}"]
        return ["--train-steps", str(self.train_steps)]

    def deadline_s(self) -> float:
        """How long a run may take before it is killed."""
        if self.minutes is not None:
            return 60 * self.minutes + RUN_MARGIN_S
        return self.train_steps / SLOWEST_UPDATES_PER_S + RUN_MARGIN_S

    def __str__(self) -> str:
        if self.minutes is not None:
            return f"{self.minutes:g} minutes"
        return f"{self.train_steps:,} updates"


@dataclasses.dataclass(frozen=True)
class Test:
    """How each run's best.pt is measured: ``steps`` greedy env steps (EVAL_ENVS envs, score
    limit SCORE_LIMIT, seeds from EVAL_SEED), or, with ``episodes``, those episodes capped at
    ``score_limit`` from ``seed`` over every core."""

    steps: int = 200_000
    episodes: int | None = None
    score_limit: int = 3000
    seed: int = 80_000_000

    def command(self, checkpoint: pathlib.Path) -> list[str]:
        if self.episodes is None:
            return selection.eval_command(checkpoint, self.steps, EVAL_ENVS, EVAL_SEED, SCORE_LIMIT)
        return [
            "eval",
            *("--checkpoint", str(checkpoint), "--episodes", str(self.episodes)),
            *("--score-limit", str(self.score_limit), "--seed", str(self.seed)),
            *("--processes", str(selection.eval_processes()), "--json"),
        ]

    def timeout_s(self) -> float:
        if self.episodes is None:
            return EVAL_TIMEOUT_S
        longest = self.episodes * self.score_limit * STEPS_PER_PIPE / SLOWEST_TEST_STEPS_PER_S
        return max(EVAL_TIMEOUT_S, longest)

    def record(self) -> dict:
        """ablation.json's ``eval``."""
        if self.episodes is None:
            return {"steps": self.steps, "envs": EVAL_ENVS, "seed": EVAL_SEED, "limit": SCORE_LIMIT}
        return {"episodes": self.episodes, "seed": self.seed, "limit": self.score_limit}


def read_variants(path: pathlib.Path) -> dict[str, list[str]]:
    """A YAML mapping of variant names to lists of ``section.key=value`` (``[]``: the config as
    it is); ValueError names what is wrong."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except OSError as error:
        raise ValueError(f"cannot read {path}: {error.strerror}") from None
    except yaml.YAMLError as error:
        raise ValueError(f"{path} is not valid YAML: {error}") from None
    if not isinstance(data, dict) or not data:
        raise ValueError(f"{path}: expected a mapping of variant names to lists of key=value")
    variants = {}
    for name, sets in data.items():
        sets = sets or []
        if not isinstance(sets, list) or not all(isinstance(s, str) and "=" in s for s in sets):
            raise ValueError(
                f"{path}: variant {name!r}: expected a list of key=value, got {sets!r}"
            )
        variants[str(name)] = sets
    return variants


def run_dir_name(variant: str, seed: int) -> str:
    return f"{variant}-s{seed}"


def train(config, sets, seed, budget, run_dir, eval_every, final, log, resume=False) -> int:
    """One ``flappy-dist run`` of the variant (``final``: its final selection's candidates and
    steps), or with ``resume`` ``run --resume`` of the one that stopped in ``run_dir``; its
    exit code."""
    if resume:  # the run's own config.yaml holds the variant's sets
        command = ["run", "--resume", str(run_dir), "--port", "0"]
    else:
        command = ["run", "--config", config, "--port", "0", "--run-dir", str(run_dir)]
        for assignment in [*sets, f"learner.seed={seed}"]:
            command += ["--set", assignment]
    command += ["--seed", str(seed), *budget.run_arguments()]
    command += ["--eval-every-minutes", f"{eval_every:g}", "--eval-steps", "20000"]
    command += ["--final-candidates", str(final[0]), "--final-eval-steps", str(final[1])]
    log(f"ablate: {' '.join(command)}")
    # appended: a resumed run's output follows what it printed before it stopped
    with open(run_dir.parent / f"{run_dir.name}.out", "a") as out:
        process = children.start(command, stdout=out, stderr=subprocess.STDOUT)
        try:  # a run ends itself (its budget, a safety deadline, its last evaluation)
            return process.wait(budget.deadline_s())
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            log(f"ablate: {run_dir.name} ran {budget.deadline_s():.0f} s: killed")
            return 1


def final_selection(run_dir: pathlib.Path) -> dict:
    """The run's final.csv: its rows and the last checkpoint's pipes per crash there."""
    path = run_dir / selection.TABLE
    if not path.is_file():  # no final selection: too few candidates, or none asked for
        return {"final": [], "last_pipes_per_crash": None}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    value = rows[-1]["pipes_per_crash"]  # the last checkpoint is the table's last row
    return {"final": rows, "last_pipes_per_crash": float(value) if value else None}


def measure(run_dir: pathlib.Path, result: dict) -> dict:
    """What a run did: updates/s over its training time, env steps/s and the minutes to the
    first pipe from its curve."""
    state = load_checkpoint(newest_checkpoint(run_dir / "checkpoints"))
    with open(run_dir / "curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    last = rows[-1] if rows else None
    first_pipe = next((float(r["wall_s"]) / 60 for r in rows if int(r["pipes"]) > 0), None)
    ratio, (low, high) = result["pipes_per_crash"], result["pipes_per_crash_95"]
    return {
        "pipes_per_crash": ratio,
        "pipes_per_crash_95": [low, high],
        "pipes": result["pipes"],
        "crashes": result["crashes_total"],
        "mean_score": result["mean_score"],
        "median_score": result["median_score"],
        "train_steps": state["step"],
        "train_minutes": state.get("trained_s", 0.0) / 60,
        "updates_per_s": state["step"] / max(state.get("trained_s", 0.0), 1e-9),
        "env_steps": int(last["env_steps"]) if last else None,
        "env_steps_per_s": int(last["env_steps"]) / float(last["wall_s"]) if last else None,
        "minutes_to_first_pipe": first_pipe,
    }


def finished_runs(out: pathlib.Path, config: str, budget: Budget, test: Test, variants) -> list:
    """The rows of OUT/ablation.json that a resumed ablation keeps: each run that gave a figure
    (a failed one runs again). ValueError, saying what differs, if that ablation had another
    config, budget or test, or a kept variant other --sets than ``variants`` gives it."""
    path = out / ABLATION
    if not path.is_file():  # stopped in its first run: nothing finished
        return []
    try:
        made = json.loads(path.read_text())
        rows = [r for r in made["runs"] if "error" not in r]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"cannot read {path} ({error!r}): give a fresh --out") from None
    asked = {"config": config, "minutes": budget.minutes, "train_steps": budget.train_steps}
    asked["eval"] = test.record()
    for key, value in asked.items():
        if made.get(key) != value:
            raise ValueError(
                f"{path} was made with {key} {made.get(key)!r}, not {value!r}: give what it was "
                "made with to continue it, or a fresh --out"
            )
    for row in rows:
        name = row["variant"]
        if name in variants and row["sets"] != variants[name]:
            raise ValueError(
                f"{path}: variant {name!r} ran with --set {row['sets']}, not "
                f"{variants[name]}: give it another name, or a fresh --out"
            )
    return rows


def ablate(
    config: str,
    variants: dict[str, list[str]],
    seeds: list[int],
    budget: Budget,
    out: pathlib.Path,
    test: Test,
    eval_every: float,
    final: tuple[int, int] = (selection.DEFAULT_CANDIDATES, selection.DEFAULT_STEPS),
    log=print,
    done: list[dict] = (),
) -> list[dict]:
    """Run every variant with every seed, one after another; the rows of the table.
    ``final``: the runs' final selection, (candidates, steps each). ``done``: the rows of
    runs already finished (finished_runs), kept and not run again; a run that stopped in its
    directory goes on from its checkpoints (``run --resume``)."""
    out.mkdir(parents=True, exist_ok=True)
    rows = list(done)
    kept = {(r["variant"], r["seed"]) for r in rows}
    todo = [(name, seed) for name in variants for seed in seeds if (name, seed) not in kept]
    total, started = len(rows) + len(todo), time.monotonic()
    if rows:
        log(f"ablate: {len(rows)} finished runs kept from {out / ABLATION}")
    for name, seed in todo:
        sets = variants[name]
        run_dir = out / run_dir_name(name, seed)
        resumed = (run_dir / "config.yaml").is_file()
        again = " (it stopped: resumed)" if resumed else ""
        log(f"ablate: run {len(rows) + 1}/{total}: {name}, seed {seed}, {budget}{again}")
        code = train(config, sets, seed, budget, run_dir, eval_every, final, log, resumed)
        row = {"variant": name, "sets": sets, "seed": seed, "run_dir": str(run_dir)}
        if resumed:
            row["resumed"] = True
        best = run_dir / "best.pt"
        if code != 0 or not best.is_file():
            row["error"] = f"the run exited {code}: see {run_dir}.out and {run_dir}/logs"
            log(f"ablate: {name}, seed {seed}: {row['error']}")
        else:
            result = selection.eval_json(test.command(best), test.timeout_s())
            row.update(measure(run_dir, result))
            row["best_step"] = load_checkpoint(best)["step"]
            row.update(final_selection(run_dir))
            log(f"ablate: {name}, seed {seed}: {format_row(row)}")
        rows.append(row)
        write(out, config, budget, test, rows)
    log(f"ablate: {len(todo)} runs in {(time.monotonic() - started) / 60:.0f} minutes")
    return rows


def distributions(rows: list[dict]) -> dict[str, dict]:
    """Per variant, its runs' pipes per crash as a distribution over seeds: ``seeds`` (the runs
    that gave a figure), ``failed``, ``median``, ``worst``, ``best`` (None: no run gave one; a
    run whose bird never crashed counts as above any that did, and shows as inf)."""
    found = {}
    for name in dict.fromkeys(r["variant"] for r in rows):
        runs = [r for r in rows if r["variant"] == name]
        values = sorted(
            math.inf if r["pipes_per_crash"] is None else r["pipes_per_crash"]
            for r in runs
            if "error" not in r
        )
        found[name] = {
            "seeds": len(values),
            "failed": len(runs) - len(values),
            "median": statistics.median(values) if values else None,
            "worst": values[0] if values else None,
            "best": values[-1] if values else None,
        }
    return found


def write(out: pathlib.Path, config: str, budget: Budget, test: Test, rows) -> None:
    spread = {
        name: {k: "no crash" if v == math.inf else v for k, v in figures.items()}
        for name, figures in distributions(rows).items()
    }
    result = {
        "config": config,
        "minutes": budget.minutes,
        "train_steps": budget.train_steps,
        "eval": test.record(),
        "runs": rows,
        "variants": spread,  # pipes per crash over the seeds (distributions)
    }
    (out / ABLATION).write_text(json.dumps(result, indent=1) + "\n")


def _number(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def format_row(row: dict) -> str:
    if "error" in row:
        return row["error"]
    low, high = row["pipes_per_crash_95"]
    return (
        f"pipes per crash {_number(row['pipes_per_crash'], ',.1f')} "
        f"({_number(low, ',.0f')} to {_number(high, ',.0f')}), "
        f"mean {_number(row['mean_score'], '.1f')}, "
        f"median {_number(row['median_score'], 'g')}, {row['updates_per_s']:.1f} updates/s, "
        f"{_number(row['env_steps_per_s'], ',.0f')} env steps/s, first pipe at "
        f"{_number(row['minutes_to_first_pipe'], '.0f')} min; best.pt from update "
        f"{row['best_step']:,}, the last checkpoint's final selection "
        f"{_number(row['last_pipes_per_crash'], ',.1f')}"
    )


def table(rows: list[dict]) -> str:
    """The runs as a Markdown table."""
    lines = [
        "| variant | seed | pipes per crash (95 %) | mean | median | updates in minutes "
        "| updates/s | env steps/s | first pipe (min) | best.pt from update "
        "| the last in the final selection |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['variant']} | {r['seed']} | {r['error']} | | | | | | | | |")
            continue
        low, high = r["pipes_per_crash_95"]
        lines.append(
            f"| {r['variant']} | {r['seed']} | {_number(r['pipes_per_crash'], ',.1f')} "
            f"({_number(low, ',.0f')}-{_number(high, ',.0f')}) | {_number(r['mean_score'], '.1f')} "
            f"| {_number(r['median_score'], 'g')} "
            f"| {r['train_steps']:,} in {r['train_minutes']:.1f} | {r['updates_per_s']:.1f} "
            f"| {_number(r['env_steps_per_s'], ',.0f')} "
            f"| {_number(r['minutes_to_first_pipe'], '.0f')} | {r['best_step']:,} "
            f"| {_number(r['last_pipes_per_crash'], ',.1f')} |"
        )
    return "\n".join(lines)


def distribution_table(rows: list[dict]) -> str:
    """Each variant's pipes per crash over its seeds, as a Markdown table."""

    def figure(value) -> str:
        return "no crash" if value == math.inf else _number(value, ",.1f")

    lines = [
        "| variant | seeds | median pipes per crash | worst | best |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, d in distributions(rows).items():
        failed = f" ({d['failed']} failed)" if d["failed"] else ""
        lines.append(
            f"| {name} | {d['seeds']}{failed} | {figure(d['median'])} | {figure(d['worst'])} "
            f"| {figure(d['best'])} |"
        )
    return "\n".join(lines)


def plot(out: pathlib.Path, rows: list[dict]) -> pathlib.Path:
    """Each run's in-run curve (pipes per crash against minutes), a panel per variant."""
    from flappy_dist.analysis.plot import pyplot

    plt = pyplot()
    names = list(dict.fromkeys(r["variant"] for r in rows))
    columns = min(4, len(names))
    lines = math.ceil(len(names) / columns)
    figure, axes = plt.subplots(
        lines, columns, figsize=(4 * columns, 3.2 * lines), sharey=True, squeeze=False
    )
    for ax, name in zip(axes.flat, names, strict=False):
        for r in rows:
            path = pathlib.Path(r["run_dir"]) / "curve.csv"
            if r["variant"] != name or not path.is_file():
                continue
            with open(path, newline="") as f:
                curve = list(csv.DictReader(f))
            minutes = [float(c["wall_s"]) / 60 for c in curve]
            ratios = [float(c["pipes_per_crash"] or c["pipes"]) for c in curve]
            ax.plot(minutes, ratios, marker="o", label=f"seed {r['seed']}")
        ax.set_title(name)
        ax.set_xlabel("minutes")
        ax.set_yscale("symlog", linthresh=1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax in axes.flat[len(names) :]:
        ax.set_visible(False)
    axes[0][0].set_ylabel("pipes per crash (in-run evaluations)")
    figure.tight_layout()
    path = out / "ablation.png"
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path
