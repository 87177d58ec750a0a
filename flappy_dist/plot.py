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
    """Mean and max greedy score against wall time and against env steps; returns the PNG."""
    plt = pyplot()
    path = run_dir / "curve.csv"
    if not path.is_file():
        raise RuntimeError(
            f"{path}: no such file (flappy-dist run writes it, --eval-every-minutes)"
        )
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise RuntimeError(f"{path}: no evaluation yet")
    minutes = [float(r["wall_s"]) / 60 for r in rows]
    env_steps = [int(r["env_steps"]) for r in rows]
    means = [float(r["mean_score"]) for r in rows]
    maxes = [float(r["max_score"]) for r in rows]
    figure, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, xs, label in (
        (axes[0], minutes, "wall time (minutes)"),
        (axes[1], env_steps, "env steps"),
    ):
        ax.plot(xs, means, marker="o", label="mean")
        ax.plot(xs, maxes, marker=".", linestyle="--", label="max")
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"pipes per greedy episode ({rows[-1]['episodes']} episodes)")
    axes[0].legend()
    figure.suptitle(f"{run_dir.name}: greedy evaluation during training")
    figure.tight_layout()
    out = out or run_dir / "curve.png"
    figure.savefig(out, dpi=100)
    plt.close(figure)
    return out
