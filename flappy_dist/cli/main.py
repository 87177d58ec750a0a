"""The list of commands, and the one place where an error that ends a command becomes its
message and exit code."""

import argparse
import gc
import os
import sys

from flappy_dist.cli import analysis, bench, evaluation, experiments, replay, training
from flappy_dist.cli.options import CommandError

# Each command: the function that adds its parser (help, flags) and the one that runs it, in the
# order `flappy-dist --help` lists them.
COMMANDS = {
    "server": (replay.add_server_parser, replay.serve),
    "checkpoint": (replay.add_checkpoint_parser, replay.take_checkpoint),
    "chaos": (experiments.add_chaos_parser, experiments.run_chaos_command),
    "health": (replay.add_health_parser, replay.health),
    "stats": (replay.add_stats_parser, replay.stats),
    "actor": (training.add_actor_parser, training.run_actor_command),
    "learner": (training.add_learner_parser, training.run_learner_command),
    "run": (training.add_run_parser, training.run_local),
    "ablate": (experiments.add_ablate_parser, experiments.run_ablate),
    "plot": (analysis.add_plot_parser, analysis.run_plot),
    "play": (evaluation.add_play_parser, evaluation.run_play),
    "eval": (evaluation.add_eval_parser, evaluation.run_eval),
    "analyze": (analysis.add_analyze_parser, analysis.run_analyze),
    "export-model": (evaluation.add_export_model_parser, evaluation.export_model),
    "token": (replay.add_token_parser, replay.new_token),
    "certs": (replay.add_certs_parser, replay.make_certs),
}
BENCH_TARGETS = {  # flappy-dist bench TARGET
    "env": (bench.add_env_parser, bench.bench_env),
    "replay": (bench.add_replay_parser, bench.bench_replay),
    "scale": (bench.add_scale_parser, bench.bench_scale),
    "learner": (bench.add_learner_parser, bench.bench_learner),
}

# The errors that end any command with one line, "flappy-dist COMMAND: ERROR", and their exit
# codes (2: what was asked cannot be done; 1: doing it failed); a CommandError carries its own.
# Named, not imported: most live beside torch or grpc, which the light commands never load.
EXIT_CODES = {
    "flappy_dist.config.ConfigError": 2,
    "flappy_dist.replay.server.auth.AuthError": 2,
    "flappy_dist.learner.RunDirInUse": 2,
    "flappy_dist.learner.TableMismatch": 2,
    "flappy_dist.replay.protocol.ReplayError": 1,
    "flappy_dist.agent.weights.WeightsError": 1,
    "flappy_dist.analysis.eval_figures.EvalFileError": 1,
    "flappy_dist.bench.replay.BenchError": 1,
    "flappy_dist.bench.workloads.MissingEnv": 2,
}
# The commands whose RuntimeError is a failure to report, exit 1 (no matplotlib or Pillow, an
# eval process that died, a chaos run that did not train); elsewhere it is a bug: a traceback.
REPORTS_RUNTIME_ERROR = {"eval", "play", "plot", "analyze", "chaos"}
# What a command may need beyond the core install (the replay server and its clients), and
# the extra of pyproject.toml that brings it.
EXTRAS = {
    "torch": "train",
    "gymnasium": "train",
    "tensorboard": "train",
    "h5py": "keras",
    "flappy_bird_gymnasium": "paper",
    "matplotlib": "plot",
}


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("flappy-dist")
    except PackageNotFoundError:
        return "(not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flappy-dist",
        description="Distributed actor-learner DQN that plays Flappy Bird from a 180-ray LIDAR.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    roles = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (add_parser, run) in COMMANDS.items():
        add_parser(roles, name).set_defaults(run=run)
    measure = roles.add_parser("bench", help="measure speed (prints figures, checks nothing)")
    targets = measure.add_subparsers(dest="target", metavar="TARGET", required=True)
    for name, (add_parser, run) in BENCH_TARGETS.items():
        add_parser(targets, name).set_defaults(run=run)
    return parser


def exit_code(error: Exception, command: str) -> int | None:
    """The exit code of an error that ends ``command`` with its message; None: a bug."""
    if isinstance(error, CommandError):
        return error.code
    for cls in type(error).__mro__:
        code = EXIT_CODES.get(f"{cls.__module__}.{cls.__qualname__}")
        if code is not None:
            return code
    if isinstance(error, RuntimeError) and command in REPORTS_RUNTIME_ERROR:
        return 1
    return None


def run_command(args) -> int:
    """Run the command of parsed ``args``: its exit code, or that of the error that ended it."""
    command = f"bench {args.target}" if args.command == "bench" else args.command
    try:
        return args.run(args)
    except ModuleNotFoundError as error:
        missing = (error.name or "").partition(".")[0]
        if missing not in EXTRAS:
            raise
        extra = EXTRAS[missing]
        print(
            f"flappy-dist {command}: needs {missing}, which this install lacks: "
            f"pip install 'flappy-dist[{extra}]' (or, in a checkout, pip install '.[{extra}]')",
            file=sys.stderr,
        )
        return 2
    except Exception as error:
        code = exit_code(error, command)
        if code is None:
            raise
        print(f"flappy-dist {command}: {error}", file=sys.stderr)
        return code


def main(argv=None) -> int:
    from flappy_dist.children import end_with_parent

    end_with_parent()
    # gRPC's C core logs every failed TLS handshake of a peer at INFO: the commands say it.
    os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
    try:
        return run_command(build_parser().parse_args(argv))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `flappy-dist ... | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
        return 141
    finally:
        # The command is done; the interpreter's collections at exit would walk every object
        # left (torch's ~200,000): 1.3 s on an idle machine, up to 8 s under load, between an
        # actor's last line after SIGTERM and its exit. Frozen objects are not walked.
        gc.freeze()
