"""``flappy-dist plot RUN_DIR``: the run's learning curve (curve.csv) as a PNG."""

import csv
import pathlib


def pyplot():
    """matplotlib.pyplot drawing to files (no display), or RuntimeError saying how to get it."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError("plotting needs matplotlib: pip install 'flappy-dist[plot]'") from None
    return plt


def plot_curve(run_dir: pathlib.Path, out: pathlib.Path | None = None) -> pathlib.Path:
    """Pipes per crash of the greedy evaluations (with their 95 % intervals) against wall time
    and against env steps; returns the PNG."""
    plt = pyplot()
    path = run_dir / "curve.csv"
    if not path.is_file():
        raise RuntimeError(
            f"{path}: no such file (flappy-dist run writes it, --eval-every-minutes)"
        )
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    if "pipes_per_crash" not in (reader.fieldnames or ()):
        raise RuntimeError(
            f"{path} has no pipes_per_crash column: a curve of an older version (its columns: "
            f"{', '.join(reader.fieldnames or ())})"
        )
    if not rows:
        raise RuntimeError(f"{path}: no evaluation yet")
    minutes = [float(r["wall_s"]) / 60 for r in rows]
    env_steps = [int(r["env_steps"]) for r in rows]
    # no crash: drawn at the interval's low end, which the bird is known to be past, marked
    uncrashed = [i for i, r in enumerate(rows) if not r["pipes_per_crash"]]
    ratios = [float(r["pipes_per_crash"] or r["pipes_per_crash_low"]) for r in rows]
    lows = [float(r["pipes_per_crash_low"]) for r in rows]
    highs = [float(r["pipes_per_crash_high"] or r["pipes_per_crash_low"]) for r in rows]
    errors = [
        [max(0.0, v - lo) for v, lo in zip(ratios, lows, strict=True)],
        [max(0.0, hi - v) for v, hi in zip(ratios, highs, strict=True)],
    ]
    figure, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, xs, label in (
        (axes[0], minutes, "wall time (minutes)"),
        (axes[1], env_steps, "env steps"),
    ):
        ax.errorbar(xs, ratios, yerr=errors, marker="o", capsize=3, label="pipes per crash")
        if uncrashed:
            at = [(xs[i], ratios[i]) for i in uncrashed]
            ax.plot(*zip(*at, strict=True), "^", color="C1", ms=10, label="no crash: at least")
            ax.legend(loc="lower right")
        ax.set_xlabel(label)
        ax.set_yscale("symlog", linthresh=1)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("pipes per crash, greedy (95 % interval)")
    figure.suptitle(f"{run_dir.name}: greedy evaluation during training")
    figure.tight_layout()
    out = out or run_dir / "curve.png"
    figure.savefig(out, dpi=100)
    plt.close(figure)
    return out
