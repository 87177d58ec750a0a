"""The ``flappy-dist`` command: one subcommand per role."""

import argparse
import json
import sys


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1, got {value}")
    return value


def bench_env(args) -> int:
    from flappy_dist.bench import env

    result = env.run(args.steps, args.vector_steps, args.num_envs, args.seed)
    print(json.dumps(result) if args.json else env.format_table(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flappy-dist",
        description="Distributed actor-learner DQN that plays Flappy Bird from a 180-ray LIDAR.",
    )
    roles = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    bench = roles.add_parser("bench", help="measure speed (prints figures, checks nothing)")
    targets = bench.add_subparsers(dest="target", metavar="TARGET", required=True)
    env = targets.add_parser(
        "env",
        help="steps/s of our single and vector env against the reference env, on one core",
        description="Steps/s of FlappyBirdEnv and FlappyBirdVectorEnv against "
        "flappy-bird-gymnasium 0.4.0, measured side by side in one process pinned to one core, "
        "all driven by the scripted policy that survives for hundreds of pipes.",
    )
    env.add_argument(
        "--json", action="store_true", help="print one JSON object and nothing else on stdout"
    )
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
        "--num-envs", type=positive_int, default=256, help="envs in the vector env (default 256)"
    )
    env.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    env.set_defaults(run=bench_env)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
