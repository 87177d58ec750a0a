"""The commands that play a policy: eval, play (a GIF), and export-model."""

import json
import pathlib
import sys

from flappy_dist.cli.options import (
    CommandError,
    add_json_argument,
    check_output,
    nonnegative_int,
    positive_int,
    private_zone,
    score_limit,
    shard,
)

# The policy of the 60-minute configs/cpu.yaml run in docs/results.md: what play and eval use
# when no --checkpoint is given.
SHIPPED_MODEL = pathlib.Path(__file__).parents[1] / "assets" / "cpu-60min.pt"

MAX_SCORES_SHOWN = 200  # eval prints every score of at most this many episodes (--out: all)


def run_eval(args) -> int:
    import torch

    from flappy_dist.agent import load_model
    from flappy_dist.analysis.evaluate import ALL_EPISODES, Progress, evaluate, shard_ids

    torch.set_num_threads(args.threads)
    if args.out:
        check_output(args.out)
    if args.crashes and not args.steps:
        raise CommandError("--crashes N stops a step budget early: give --steps too", 2)
    index, count = args.shard
    ids = shard_ids(ALL_EPISODES if args.steps else args.episodes, index, count)
    if not ids:
        raise CommandError(
            f"shard {index}/{count} of {args.episodes} episodes is empty: "
            "use fewer shards than episodes",
            2,
        )
    label = "eval" + (" (reference env)" if args.reference else "")
    model = load_model(args.checkpoint)
    result = evaluate(
        model,
        ids,
        args.score_limit,
        args.seed,
        args.private_zone,
        args.envs,
        args.reference,
        args.processes,
        Progress(len(ids), label, args.steps, args.crashes),
        args.steps,
        args.crashes,
    )
    result = {
        "checkpoint": args.checkpoint,
        "reference_env": args.reference,
        "seed": args.seed,
        "score_limit": args.score_limit,
        "private_zone": 30 if args.reference else args.private_zone,
        "total_episodes": None if args.steps else args.episodes,
        "step_budget": args.steps,
        "crash_budget": args.crashes,
        "shard": f"{index}/{count}",
        **result,
    }
    status = 0
    if args.out:
        try:
            pathlib.Path(args.out).write_text(json.dumps(result) + "\n")
        except OSError as error:  # the results still go to stdout below
            print(f"flappy-dist eval: cannot write {args.out}: {error.strerror}", file=sys.stderr)
            status = 1
    if args.json:
        print(json.dumps(result))
    else:
        crashes = ", ".join(f"{k} {v}" for k, v in result["crashes"].items() if v)
        part = f" (shard {index}/{count} of {args.episodes})" if count > 1 else ""
        mean, median = result["mean_score"], result["median_score"]
        ended = f"mean {mean:.1f} pipes, median {median:g}" if mean is not None else "none ended"
        print(
            f"{args.checkpoint}: {result['episodes']} episodes{part}, {ended}, max "
            f"{result['max_score']}, {result['steps']:,} steps; ended by: {crashes}"
        )
        print(f"pipes per crash: {pipes_per_crash_text(result)}")
        if len(result["scores"]) <= MAX_SCORES_SHOWN:
            print("scores:", " ".join(map(str, result["scores"])))
        if args.out and not status:
            print(f"wrote {args.out}: every episode's record (flappy-dist analyze --eval)")
    return status


def pipes_per_crash_text(result: dict) -> str:
    """'812.0 (95 %: 640 to 1,020; 4,060 pipes, 5 crashes)' from an eval result."""
    ratio, (low, high) = result["pipes_per_crash"], result["pipes_per_crash_95"]
    value = "no crash" if ratio is None else f"{ratio:,.1f}"
    top = "no bound" if high is None else f"{high:,.0f}"
    return (
        f"{value} (95 %: {low:,.0f} to {top}; {result['pipes']:,} pipes, "
        f"{result['crashes_total']:,} crashes)"
    )


def add_eval_parser(roles, name: str):
    evaluation = roles.add_parser(
        name,
        help="play greedy episodes with a checkpoint and report pipes per episode",
        description="Greedy evaluation: per-episode scores (pipes passed), mean, max, steps, "
        "what ended each episode (upper pipe, lower pipe, ground, or the score limit) and where "
        "a crash touched the obstacle. Episode k is seeded with SEED + k, so its result is the "
        "same whatever --envs, --processes or --shard.",
    )
    evaluation.add_argument(
        "--checkpoint",
        default=str(SHIPPED_MODEL),
        help="a .pt model or learner checkpoint, a Keras .h5 file, or paper:NAME "
        "(e.g. paper:LIDAR_AVG_16steps_15px, the authors' weights; default: the shipped "
        "model, from a 60-minute run on 2 CPU cores)",
    )
    evaluation.add_argument(
        "--episodes", type=positive_int, default=20, help="episodes to play (default 20)"
    )
    evaluation.add_argument(
        "--steps",
        type=positive_int,
        help="instead of --episodes, a budget of env steps over all envs: episodes 0, 1, ... "
        "until the budget is spent (those then running are cut short: cause budget), reported "
        "as pipes per crash with a 95%% interval; which episodes fit depends on --envs",
    )
    evaluation.add_argument(
        "--crashes",
        type=positive_int,
        metavar="N",
        help="with --steps: end earlier, once N episodes have crashed (each of --processes at "
        "its share, N / processes rounded up; those then running end as cause budget): a "
        "weak bird is ranked in a fraction of a strong one's budget",
    )
    evaluation.add_argument(
        "--score-limit",
        type=score_limit,
        default=1000,
        help="end an episode at this many pipes; none: play until the bird crashes, as the "
        "paper's 500 episodes (default 1000)",
    )
    evaluation.add_argument(
        "--seed",
        type=nonnegative_int,
        default=0,
        help="episode k is seeded with SEED + k (default 0)",
    )
    evaluation.add_argument(
        "--private-zone",
        type=private_zone,
        default=15,
        help="none, 0, 15 or 30 (default 15); changes rewards only, not what the bird sees",
    )
    evaluation.add_argument(
        "--envs",
        type=positive_int,
        default=64,
        help="episodes played side by side in one batch, per process (default 64)",
    )
    evaluation.add_argument(
        "--processes",
        type=positive_int,
        default=1,
        help="play in this many processes, one torch thread each, and merge (default 1)",
    )
    evaluation.add_argument(
        "--shard",
        type=shard,
        default=(0, 1),
        metavar="K/N",
        help="play only part K (0 to N-1) of N: episodes K, K+N, K+2N, ...; `flappy-dist "
        "analyze --eval` merges the parts' --out files (default 0/1: all)",
    )
    evaluation.add_argument(
        "--out",
        metavar="FILE.json",
        help="also write the result, every episode's record included, to this file",
    )
    evaluation.add_argument(
        "--reference",
        action="store_true",
        help="play on the authors' env (flappy-bird-gymnasium 0.4.0, private zone 30) instead, "
        "one episode at a time per process",
    )
    evaluation.add_argument(
        "--threads",
        type=positive_int,
        default=1,
        help="torch CPU threads of this process (default 1; --processes uses one each)",
    )
    add_json_argument(evaluation)
    return evaluation


def run_play(args) -> int:
    import torch

    from flappy_dist.agent import load_model
    from flappy_dist.analysis.play import play

    torch.set_num_threads(1)
    check_output(args.out)
    model = load_model(args.checkpoint)
    result = play(
        model,
        pathlib.Path(args.out),
        args.seed,
        args.max_steps,
        args.frame_skip,
        args.private_zone,
    )
    print(
        f"wrote {args.out}: {result['frames']} frames, {result['steps']} steps, "
        f"{result['score']} pipes, ended by {result['ended']}"
    )
    return 0


def add_play_parser(roles, name: str):
    show_play = roles.add_parser(
        name,
        help="render one greedy episode, rays and private zone drawn, to a GIF",
        description="Play one greedy episode with a checkpoint and write it as an animated GIF.",
    )
    show_play.add_argument(
        "--checkpoint",
        default=str(SHIPPED_MODEL),
        help="a .pt model or learner checkpoint, .h5, or paper:NAME (default: the shipped "
        "model, from a 60-minute run on 2 CPU cores)",
    )
    show_play.add_argument("--out", default="play.gif", help="the GIF to write (default play.gif)")
    show_play.add_argument(
        "--seed", type=nonnegative_int, default=0, help="seed of the episode (default 0)"
    )
    show_play.add_argument(
        "--max-steps",
        type=positive_int,
        default=900,
        help="stop after this many steps (default 900)",
    )
    show_play.add_argument(
        "--frame-skip",
        type=positive_int,
        default=2,
        help="keep every Nth frame: 30/N frames per second (default 2)",
    )
    show_play.add_argument(
        "--private-zone", type=private_zone, default=15, help="none, 0, 15 or 30 (default 15)"
    )
    return show_play


def export_model(args) -> int:
    import torch

    from flappy_dist.agent import load_model
    from flappy_dist.agent.ensemble import Ensemble
    from flappy_dist.agent.weights import model_record

    check_output(args.output)
    members = []
    for source in args.source:  # an ensemble's members join as members, not as one
        model = load_model(source)
        members += model.members if isinstance(model, Ensemble) else [model]
    try:
        model = Ensemble(members) if len(members) > 1 else members[0]
    except ValueError as error:
        raise CommandError(str(error), 2) from None
    torch.save(model_record(model), args.output)
    c = model.config
    size = pathlib.Path(args.output).stat().st_size
    kind = (
        f"an ensemble of {len(members)} (the mean of their Q-values), " if len(members) > 1 else ""
    )
    print(
        f"wrote {args.output}: {kind}T={c.frames}, reduction {c.reduction}, "
        f"{sum(p.numel() for p in model.parameters()):,} parameters, {size:,} bytes"
    )
    return 0


def add_export_model_parser(roles, name: str):
    export = roles.add_parser(
        name,
        help="write the policy network of a checkpoint or of the authors' weights as a model file",
        description="Read SOURCE (a learner checkpoint, a model file, a Keras .h5 file as "
        "shipped in flappy-bird-gymnasium 0.4.0 (needs h5py), or paper:NAME) and write its "
        "policy network alone (the EMA network of a learner checkpoint, without the optimizer) "
        "as a flappy-dist model file that eval, play and actors read. Several SOURCEs make an "
        "ensemble that plays the mean of their Q-values (eval and play read it; every member "
        "sees the same T).",
    )
    export.add_argument(
        "source",
        metavar="SOURCE",
        nargs="+",
        help="checkpoint .pt, model .pt, .h5, paper:NAME or a run directory (several: an "
        "ensemble of them)",
    )
    export.add_argument("output", metavar="OUT.pt", help="the model file to write")
    return export
