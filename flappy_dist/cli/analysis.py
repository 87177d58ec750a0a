"""The commands that draw figures: analyze (a model, evaluations) and plot (a run's curve)."""

import argparse
import json
import pathlib

from flappy_dist.cli.options import CommandError, nonnegative_int, positive_int, private_zone

MAX_ANALYSED_STEPS = 3000
MAX_COMPARED_STEPS = 200_000  # every frame stack is kept: ~3 KB each at T = 4, 12 KB at 16


def run_analyze(args) -> int:
    if not (args.checkpoint or args.eval or args.compare):
        raise CommandError(
            "give --checkpoint SPEC (the model's figures), --eval FILE.json (the crash and score "
            "figures), --compare SPEC SPEC... (how checkpoints decide), or several",
            2,
        )
    if args.compare and len(set(args.compare)) != len(args.compare):
        raise CommandError("--compare: give each checkpoint once", 2)
    out = pathlib.Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise CommandError(f"cannot make --out {out}: {error.strerror}", 2) from None
    written = []
    try:
        if args.eval:
            written += analyze_eval_files(args.eval, out)
        if args.checkpoint:
            written += analyze_checkpoint(args, out)
        if args.compare:
            written.append(compare_checkpoints(args, out))
    except OSError as error:  # a figure that cannot be written: a full disk, a folder in its way
        where = error.filename or "a figure"
        raise CommandError(f"cannot write {where}: {error.strerror}", 1) from None
    for path in written:
        print(f"wrote {path}")
    return 0


def analyze_eval_files(paths: list[str], out: pathlib.Path) -> list[pathlib.Path]:
    from flappy_dist.analysis.eval_figures import describe, draw_crashes, draw_scores, load_series

    series = load_series(paths)
    for s in series:
        print(describe(s))
    merged = out / "eval-merged.json"
    merged.write_text(json.dumps([s.result for s in series]) + "\n")
    return [
        draw_crashes(series, out / "crashes.png"),
        draw_scores(series, out / "scores.png"),
        merged,
    ]


def analyze_checkpoint(args, out: pathlib.Path) -> list[pathlib.Path]:
    import torch

    from flappy_dist.agent import load_model
    from flappy_dist.agent.ensemble import Ensemble
    from flappy_dist.analysis.analyze import analyze_model

    torch.set_num_threads(1)
    model = load_model(args.checkpoint)
    if isinstance(model, Ensemble):
        raise CommandError(
            f"{args.checkpoint} is an ensemble of {len(model.members)} networks: --checkpoint "
            "draws one network's attention; give one of its members (--compare takes ensembles)",
            2,
        )
    title = args.checkpoint.rstrip("/").split("/")[-1]
    return analyze_model(model, out, title, args.seed, args.steps, args.heads, args.private_zone)


def compare_checkpoints(args, out: pathlib.Path) -> pathlib.Path:
    import torch

    from flappy_dist.agent import load_model
    from flappy_dist.analysis.compare import compare, table

    torch.set_num_threads(1)
    models = {spec: load_model(spec) for spec in args.compare}
    try:
        result = compare(models, args.compare_steps, args.seed)
    except ValueError as error:
        raise CommandError(f"--compare: {error}", 2) from None
    print(table(result))
    path = out / "compare.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    return path


def _steps_up_to(limit: int, why: str):
    """An argparse type: a whole number of steps from 1 to ``limit``."""

    def steps(text: str) -> int:
        value = positive_int(text)
        if value > limit:
            raise argparse.ArgumentTypeError(f"at most {limit:,} steps ({why}), got {value:,}")
        return value

    return steps


analysed_steps = _steps_up_to(MAX_ANALYSED_STEPS, "every frame is kept in memory")
compared_steps = _steps_up_to(MAX_COMPARED_STEPS, "every frame stack is kept")


def add_analyze_parser(roles, name: str):
    analysis = roles.add_parser(
        name,
        help="the paper's analysis figures: embeddings, attention, Q-values, crashes, scores",
        description="Draw what a checkpoint learned (--checkpoint: embedding-similarity.png, "
        "attention.gif, attention-{entering,in,leaving}.png, qvalues.png, from one greedy "
        "episode) and what evaluations found (--eval: crashes.png, scores.png, "
        "eval-merged.json, shards of one evaluation merged) into --out; needs matplotlib "
        "(the plot extra). --compare: how checkpoints rate the same frame stacks (a table and "
        "compare.json; no matplotlib).",
    )
    analysis.add_argument(
        "--checkpoint",
        metavar="SPEC",
        help="a .pt model or learner checkpoint, a run directory, a Keras .h5 file or "
        "paper:NAME (e.g. paper:LIDAR_AVG_16steps_15px); default: no model figures",
    )
    analysis.add_argument(
        "--eval",
        nargs="+",
        metavar="FILE.json",
        help="files written by `flappy-dist eval --out`, or JSON Lines of `eval --json` "
        "results (the eval Job's pod logs); the shards of one evaluation are merged (of one "
        "split or several, 0/2 with 1/4 and 3/4, if every episode is there once), each "
        "evaluation gets its colour (default: no crash and score figures)",
    )
    analysis.add_argument(
        "--compare",
        nargs="+",
        metavar="SPEC",
        help="checkpoints (as --checkpoint) to compare: the first plays greedily for "
        "--compare-steps from --seed, each rates the frame stacks it saw; prints how firmly "
        "each decides (its Q gaps) and where it would act otherwise, and writes compare.json",
    )
    analysis.add_argument(
        "--compare-steps",
        type=compared_steps,
        default=40_000,
        help="env steps the first --compare checkpoint plays, over 16 envs, up to "
        f"{MAX_COMPARED_STEPS:,} (default 40000)",
    )
    analysis.add_argument(
        "--out", default="analysis", help="the folder to write into (default analysis/)"
    )
    analysis.add_argument(
        "--seed",
        type=nonnegative_int,
        default=0,
        help="seed of the analysed episode (and of --compare's first), as eval's (default 0)",
    )
    analysis.add_argument(
        "--steps",
        type=analysed_steps,
        default=600,
        help=f"the analysed episode's most steps, up to {MAX_ANALYSED_STEPS:,} (every frame is "
        "kept: ~0.5 MB a step; default 600: 20 s of game, ~15 pipes)",
    )
    analysis.add_argument(
        "--heads",
        action="store_true",
        help="draw each attention head's matrix too, besides their average",
    )
    analysis.add_argument(
        "--private-zone",
        type=private_zone,
        default=15,
        help="the zone circle drawn around the bird: none, 0, 15 or 30 (default 15)",
    )
    return analysis


def run_plot(args) -> int:
    from flappy_dist.analysis.plot import plot_curve

    print(plot_curve(pathlib.Path(args.run_dir), pathlib.Path(args.out) if args.out else None))
    return 0


def add_plot_parser(roles, name: str):
    plot = roles.add_parser(
        name,
        help="render a run's learning curve (RUN_DIR/curve.csv) to a PNG",
        description="Pipes per crash (with its 95% interval) of the run's periodic greedy "
        "evaluations against wall time and env steps, as RUN_DIR/curve.png (needs "
        "matplotlib: the plot extra).",
    )
    plot.add_argument("run_dir", metavar="RUN_DIR", help="a directory made by flappy-dist run")
    plot.add_argument("--out", help="the PNG to write (default RUN_DIR/curve.png)")
    return plot
