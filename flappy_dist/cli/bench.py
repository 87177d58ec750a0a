"""``flappy-dist bench TARGET``: speed of the env, the replay server, a fleet and the learner."""

import json
import pathlib
import sys

from flappy_dist.cli.options import (
    CommandError,
    add_json_argument,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
)


def bench_env(args) -> int:
    from flappy_dist.bench import env

    result = env.run(args.steps, args.vector_steps, args.envs, args.seed)
    print(json.dumps(result) if args.json else env.format_table(result))
    return 0


def add_env_parser(targets, name: str):
    env = targets.add_parser(
        name,
        help="steps/s of our single and vector env against the reference env, on one core",
        description="Steps/s of FlappyBirdEnv and FlappyBirdVectorEnv against "
        "flappy-bird-gymnasium 0.4.0, measured side by side in one process pinned to one core, "
        "all driven by the scripted policy that survives for hundreds of pipes.",
    )
    add_json_argument(env)
    env.add_argument(
        "--steps",
        type=positive_int,
        default=3000,
        help="env steps for the reference and the single env (default 3000)",
    )
    env.add_argument(
        "--vector-steps",
        type=positive_int,
        default=200,
        help="vector env steps, each stepping every env (default 200)",
    )
    env.add_argument(
        "--envs", type=positive_int, default=256, help="envs in the vector env (default 256)"
    )
    env.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    return env


def bench_replay(args) -> int:
    from flappy_dist.bench import replay
    from flappy_dist.bench.workloads import WORKLOADS

    if args.workload.startswith("sequences"):
        from flappy_dist.bench import sequences

        result = sequences.run(
            args.sample_seconds, args.workload, args.games, args.peer, args.peer_python, sys.stderr
        )
        print(json.dumps(result) if args.json else replay.format_table(result))
        return 0
    workloads = list(WORKLOADS) if args.workload == "all" else [args.workload]
    result = replay.run(
        args.games,
        args.steps,
        args.sample_seconds,
        args.chunk_length,
        args.tls,
        args.peer,
        args.peer_python,
        sampler=args.sampler,
        rounds=args.rounds,
        workloads=workloads,
    )
    print(json.dumps(result) if args.json else replay.format_table(result))
    return 0


def add_replay_parser(targets, name: str):
    replay = targets.add_parser(
        name,
        help="replay server speed and memory: server, writer and sampler in three processes",
        description="Fill a replay server with items of frames recorded from a real env "
        "(--workload), sample batches of 256, then both at once; server memory and CPU per item "
        "from /proc; 4.3 MB parameter push/pull. The envs come with the extra bench "
        "(pip install 'flappy-dist[bench]'; make install has it).",
    )
    add_json_argument(replay)
    replay.add_argument(
        "--workload",
        choices=["flappy", "pong", "breakout", "cheetah", "all", "sequences", "sequences-pong"],
        default="flappy",
        help="what the items hold (default flappy): flappy, 16 stacked 180-ray LIDAR frames "
        "(float32) of scripted play; pong and breakout, 4 stacked 84x84 grayscale ALE v5 frames "
        "(uint8, frameskip 4) of random play; cheetah, MuJoCo HalfCheetah-v5 transitions (17 "
        "float32, 6 float32 actions) of random play; all: each of them in turn; sequences: "
        "R2D2-style items of 80 steps every 40 (a float32 [64] observation, batches of 32 "
        "sequences; inserts in steps/s, samples in sequences/s, memory per step; --games: "
        "episodes of 500-1,500 steps, default 200); sequences-pong: the same items of ALE Pong's "
        "84x84 uint8 frames, stored lz4, one episode per game (--games: envs recorded, 6,000 "
        "steps each, default 8)",
    )
    replay.add_argument(
        "--games",
        type=positive_int,
        help="recorded episodes, one per env played (default: flappy 64, the others 4)",
    )
    replay.add_argument(
        "--steps",
        type=positive_int,
        help="transitions per episode (default: flappy 1600, 102,400 items; the others 5000, "
        "20,000 items)",
    )
    replay.add_argument(
        "--sample-seconds",
        type=float,
        default=10.0,
        help="how long to sample, alone and mixed (default 10)",
    )
    replay.add_argument(
        "--chunk-length",
        type=positive_int,
        default=64,
        help="steps per chunk the writer sends (default 64)",
    )
    replay.add_argument(
        "--tls",
        action="store_true",
        help="measure again over TLS with a token, and print both and their ratios",
    )
    replay.add_argument(
        "--peer",
        choices=["reverb"],
        help="run the same workload on a peer right after (reverb: DeepMind Reverb 0.14.0) and "
        "print both and their ratios",
    )
    replay.add_argument(
        "--peer-python",
        default=".venv-reverb/bin/python",
        help="the Python of the peer's venv (default .venv-reverb/bin/python, which "
        "`make bench-peers` builds)",
    )
    replay.add_argument(
        "--rounds",
        type=positive_int,
        default=1,
        help="measure that many times in turn (with --peer: ours, then the peer's, each round) "
        "and print each round and every figure's median over them (default 1)",
    )
    replay.add_argument(
        "--sampler",
        choices=["uniform", "prioritized"],
        default="uniform",
        help="the table's sampler (default uniform); prioritized also measures priority "
        "updates/s (applied by the server, of updates of 256 keys sent on a "
        "MutatePrioritiesStream and as unary MutatePriorities calls; the peer's are unary, its "
        "client has no stream), and the peer uses Reverb's Prioritized selector",
    )
    return replay


def bench_scale(args) -> int:
    from flappy_dist.bench import scale
    from flappy_dist.config import load

    load(args.config)  # before any process starts
    if args.server_from is not None and not (args.server_from / "flappy_dist").is_dir():
        raise CommandError(
            f"--server-from {args.server_from}: no flappy_dist package there; give a checkout "
            "of flappy-dist (e.g. git worktree add ../before COMMIT)",
            2,
        )
    result = scale.run(args)
    print(json.dumps(result) if args.json else scale.format_table(result))
    return 0


def add_scale_parser(targets, name: str):
    grow = targets.add_parser(
        name,
        help="one server against 1 to 1,024 insert streams, then a fleet of real actors",
        description="Insert streams at once (from up to 4 processes): inserts/s, chunk round "
        "trip p50/p99, server memory per stream, ServerInfo latency meanwhile. Then ACTORS "
        "actor processes and a learner on CONFIG: each actor's env steps/s and longest stall, "
        "the learner's updates/s.",
    )
    add_json_argument(grow)
    grow.add_argument(
        "--streams",
        type=positive_int,
        nargs="+",
        default=[1, 16, 64, 256, 1024],
        help="stream counts to measure (default 1 16 64 256 1024)",
    )
    grow.add_argument(
        "--seconds", type=positive_float, default=5.0, help="seconds per stream count (default 5)"
    )
    grow.add_argument(
        "--start-spread",
        type=nonnegative_float,
        default=1.0,
        help="the streams start at random moments over this many seconds before each "
        "count's measured seconds, as independent actors do (default 1; 0: all at one moment, "
        "as before 2026-12-18: they then stay in step, one wave of chunks per round trip)",
    )
    grow.add_argument(
        "--info-every",
        type=positive_float,
        default=0.02,
        help="seconds between the ServerInfo calls whose latency is measured during each "
        "stream count (default 0.02)",
    )
    grow.add_argument(
        "--server-from",
        type=pathlib.Path,
        metavar="CHECKOUT",
        help="run the stream counts' server from this checkout of flappy-dist (a git worktree "
        "of another commit), to compare its build with this one's on the same machine",
    )
    grow.add_argument(
        "--config",
        default="cpu",
        help="the fleet's config: model, table, limiter (default cpu)",
    )
    grow.add_argument(
        "--actors",
        type=nonnegative_int,
        default=16,
        help="actor processes in the fleet (default 16; 0: no fleet)",
    )
    grow.add_argument(
        "--actor-envs", type=positive_int, default=4, help="envs per actor (default 4)"
    )
    grow.add_argument(
        "--fleet-seconds",
        type=positive_float,
        default=60.0,
        help="how long the fleet is measured once every actor plays (default 60)",
    )
    return grow


def bench_learner(args) -> int:
    from flappy_dist.bench import learner

    try:
        result = learner.run(args.configs, args.seconds, args.device)
    except ValueError as error:  # a ConfigError, or --device cuda without a GPU
        raise CommandError(str(error), 2) from None
    print(json.dumps(result) if args.json else learner.format_table(result))
    return 0


def add_learner_parser(targets, name: str):
    learn = targets.add_parser(
        name,
        help="learner updates/s on batches in memory against batches from a real server",
        description="Per config: train-step updates/s on batches held in memory (bare) and fed "
        "by a replay server in another process through the prefetching sampler (served), their "
        "ratio, and the actor loop's env steps/s with inference at 1, 16 and 64 envs.",
    )
    add_json_argument(learn)
    learn.add_argument(
        "--configs",
        nargs="+",
        default=["cpu", "paper"],
        help="configs to measure, by name or path (default: cpu paper)",
    )
    learn.add_argument(
        "--seconds",
        type=float,
        default=20.0,
        help="seconds per measurement (bare, served; a third of it per actor size) (default 20)",
    )
    learn.add_argument(
        "--device",
        choices=["auto", "cpu", "cuda"],
        help="where the learner trains (default: each config's learner.device)",
    )
    return learn
