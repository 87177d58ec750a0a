"""The ``flappy-dist`` command: one subcommand per role."""

import argparse
import json
import math
import pathlib
import sys

# The policy of the 60-minute configs/cpu.yaml run in docs/results.md: what play and eval use
# when no --checkpoint is given.
SHIPPED_MODEL = pathlib.Path(__file__).parent / "assets" / "cpu-60min.pt"


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value}")
    return value


def score_limit(text: str) -> int | None:
    if text.lower() in ("none", "null"):
        return None
    return positive_int(text)


def shard(text: str) -> tuple[int, int]:
    index, sep, count = text.partition("/")
    if not (sep and index.isdigit() and count.isdigit() and 0 <= int(index) < int(count)):
        raise argparse.ArgumentTypeError(
            f"expected K/N with 0 <= K < N, like 0/8 (the first of 8 parts), got {text!r}"
        )
    return int(index), int(count)


def private_zone(text: str) -> int | None:
    if text.lower() in ("none", "null"):
        return None
    if text not in ("0", "15", "30"):
        raise argparse.ArgumentTypeError(f"expected a zone of none, 0, 15 or 30, got {text!r}")
    return int(text)


# --- flags that several commands share: defined once, here ----------------------------


def port_number(text: str) -> int:
    if not text.isdigit() or not 0 <= int(text) < 65536:
        raise argparse.ArgumentTypeError(
            f"expected a port from 0 (any free one) to 65535, got {text!r}"
        )
    return int(text)


def address(text: str) -> str:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, like 127.0.0.1:8000, got {text!r}")
    return text


def add_json_argument(parser) -> None:
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object and nothing else on stdout"
    )


def add_server_arguments(parser, timeout: float) -> None:
    """How a client reaches a replay server: its address, the timeout, the token and TLS."""
    parser.add_argument(
        "--server",
        type=address,
        default="127.0.0.1:8000",
        help="HOST:PORT of the server (default 127.0.0.1:8000)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=timeout,
        help=f"seconds to wait for the server (default {timeout:g})",
    )
    parser.add_argument(
        "--token-file",
        metavar="FILE",
        help=f"a file holding this client's token (default: ${TOKEN_ENV}, else no token)",
    )
    parser.add_argument(
        "--tls-ca",
        metavar="PEM",
        help="connect with TLS, checking the server's certificate against this CA "
        "(default: plaintext)",
    )
    parser.add_argument(
        "--tls-cert", metavar="PEM", help="this client's certificate, for mutual TLS (default none)"
    )
    parser.add_argument("--tls-key", metavar="PEM", help="the key of --tls-cert (default none)")


TOKEN_ENV = "FLAPPY_DIST_TOKEN"


def client_security(args):
    """The Security of a client command's flags (the token from --token-file, else the
    environment); ReplayError names a token file that cannot be read."""
    import os

    from flappy_dist.replay.client import ReplayError, Security

    token = os.environ.get(TOKEN_ENV) or None
    if args.token_file:
        try:
            token = pathlib.Path(args.token_file).read_text().strip()
        except OSError as error:
            raise ReplayError(
                f"cannot read --token-file {args.token_file}: {error.strerror}"
            ) from None
    return Security(token, args.tls_ca, args.tls_cert, args.tls_key)


def add_config_arguments(parser) -> None:
    from flappy_dist.config import DEFAULT

    parser.add_argument(
        "--config",
        default=DEFAULT,
        help=f"a YAML config, or the name of one in configs/: cpu, paper (default {DEFAULT}: "
        "configs/cpu.yaml, the same for every command)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one config value, e.g. --set learner.batch_size=64 (repeatable)",
    )


def load_config(args):
    """The config of --config with --set overrides, or None after printing why not."""
    from flappy_dist.config import ConfigError, load

    try:
        return load(args.config, args.set)
    except ConfigError as error:
        print(f"flappy-dist {args.command}: {error}", file=sys.stderr)
        return None


def output_problem(path_text: str) -> str | None:
    """Why a file could not be written at ``path_text`` (checked before any work), or None."""
    import os

    if pathlib.Path(path_text).is_dir():
        return f"cannot write {path_text}: it is a folder (name a file in it)"
    folder = pathlib.Path(path_text).resolve().parent
    if not folder.is_dir():
        return f"cannot write {path_text}: the folder {folder} does not exist"
    if not os.access(folder, os.W_OK):
        return f"cannot write {path_text}: the folder {folder} is not writable"
    return None


# --- the commands: each one's flags beside its code ----------------------------------------


def run_eval(args) -> int:
    import torch

    from flappy_dist.agent import WeightsError, load_model
    from flappy_dist.analysis.evaluate import ALL_EPISODES, Progress, evaluate, shard_ids

    torch.set_num_threads(args.threads)
    problem = args.out and output_problem(args.out)
    if problem:
        print(f"flappy-dist eval: {problem}", file=sys.stderr)
        return 2
    index, count = args.shard
    ids = shard_ids(ALL_EPISODES if args.steps else args.episodes, index, count)
    if not ids:
        print(
            f"flappy-dist eval: shard {index}/{count} of {args.episodes} episodes is empty: "
            "use fewer shards than episodes",
            file=sys.stderr,
        )
        return 2
    label = "eval" + (" (reference env)" if args.reference else "")
    try:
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
            Progress(len(ids), label, args.steps),
            args.steps,
        )
    except (WeightsError, RuntimeError) as error:
        print(f"flappy-dist eval: {error}", file=sys.stderr)
        return 1
    result = {
        "checkpoint": args.checkpoint,
        "reference_env": args.reference,
        "seed": args.seed,
        "score_limit": args.score_limit,
        "private_zone": 30 if args.reference else args.private_zone,
        "total_episodes": None if args.steps else args.episodes,
        "step_budget": args.steps,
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


MAX_SCORES_SHOWN = 200  # eval prints every score of at most this many episodes (--out: all)


def pipes_per_crash_text(result: dict) -> str:
    """'812.0 (95 %: 640 to 1,020; 4,060 pipes, 5 crashes)' from an eval result."""
    ratio, (low, high) = result["pipes_per_crash"], result["pipes_per_crash_95"]
    value = "no crash" if ratio is None else f"{ratio:,.1f}"
    top = "no bound" if high is None else f"{high:,.0f}"
    return (
        f"{value} (95 %: {low:,.0f} to {top}; {result['pipes']:,} pipes, "
        f"{result['crashes_total']:,} crashes)"
    )


def add_eval_parser(roles) -> None:
    evaluation = roles.add_parser(
        "eval",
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
    evaluation.set_defaults(run=run_eval)


def export_model(args) -> int:
    import torch

    from flappy_dist.agent import WeightsError, load_model
    from flappy_dist.agent.weights import model_record

    problem = output_problem(args.output)
    if problem:
        print(f"flappy-dist export-model: {problem}", file=sys.stderr)
        return 2
    try:
        model = load_model(args.source)
    except WeightsError as error:
        print(f"flappy-dist export-model: {error}", file=sys.stderr)
        return 1
    torch.save(model_record(model), args.output)
    c = model.config
    size = pathlib.Path(args.output).stat().st_size
    print(
        f"wrote {args.output}: T={c.frames}, reduction {c.reduction}, "
        f"{sum(p.numel() for p in model.parameters()):,} parameters, {size:,} bytes"
    )
    return 0


def add_export_model_parser(roles) -> None:
    export = roles.add_parser(
        "export-model",
        help="write the policy network of a checkpoint or of the authors' weights as a model file",
        description="Read SOURCE (a learner checkpoint, a model file, a Keras .h5 file as "
        "shipped in flappy-bird-gymnasium 0.4.0 (needs h5py), or paper:NAME) and write its "
        "policy network alone (the EMA network of a learner checkpoint, without the optimizer) "
        "as a flappy-dist model file that eval, play and actors read.",
    )
    export.add_argument(
        "source", metavar="SOURCE", help="checkpoint .pt, model .pt, .h5 or paper:NAME"
    )
    export.add_argument("output", metavar="OUT.pt", help="the model file to write")
    export.set_defaults(run=export_model)


def run_actor_command(args) -> int:
    from flappy_dist.actor import run_actor
    from flappy_dist.replay.client import ReplayError

    config = load_config(args)
    if config is None:
        return 2
    try:
        security = client_security(args)
        return run_actor(
            args.server, config, args.envs, args.seed, args.timeout, security, args.fleet
        )
    except ReplayError as error:
        print(f"flappy-dist actor: {error}", file=sys.stderr)
        return 1


def add_actor_parser(roles) -> None:
    actor = roles.add_parser(
        "actor",
        help="play the env with the newest weights and write every step to the replay server",
        description="An actor process: a vector env, batched inference, Boltzmann exploration, "
        "chunked writes, weights pulled every actor.param_pull_steps env steps. Stops on "
        "SIGTERM/SIGINT or when the learner publishes stop=1.",
    )
    add_server_arguments(actor, timeout=30.0)
    add_config_arguments(actor)
    actor.add_argument(
        "--envs", type=positive_int, help="envs in this actor (default: the config's actor.envs)"
    )
    actor.add_argument(
        "--seed",
        type=int,
        help="seed of env 0 and of exploration (default: drawn at random and printed, so "
        "that replicas started alike play different games)",
    )
    actor.add_argument(
        "--fleet",
        type=shard,
        default=(0, 1),
        metavar="K/N",
        help="this actor is K (0 to N-1) of N actors of one size: with actor.exploration "
        "ladder its envs take rungs K, K+N, ... of the fleet's ladder of N x envs "
        "temperatures (default 0/1: this actor's envs span the whole ladder)",
    )
    actor.set_defaults(run=run_actor_command)


def add_budget_arguments(parser) -> None:
    """--train-steps N or --minutes M: the learner's budget, which its schedules span."""
    budget = parser.add_mutually_exclusive_group()
    budget.add_argument(
        "--train-steps",
        type=positive_int,
        help="train for this many learner updates, the learning rate's cosine spanning them "
        "(sets learner.train_steps=N, learner.train_minutes=null; default: the config's budget)",
    )
    budget.add_argument(
        "--minutes",
        type=positive_float,
        help="train for this many minutes, whatever the machine's speed: the learning rate's "
        "cosine spans them (sets learner.train_minutes=M, learner.train_steps=null; default: "
        "the config's budget)",
    )


def budget_overrides(args) -> list[str]:
    """The --set overrides that --train-steps or --minutes stand for."""
    if args.train_steps is not None:
        return [f"learner.train_steps={args.train_steps}", "learner.train_minutes=null"]
    if args.minutes is not None:
        return [f"learner.train_minutes={args.minutes:g}", "learner.train_steps=null"]
    return []


def run_learner_command(args) -> int:
    import signal
    import threading

    import torch

    from flappy_dist.learner import RunDirInUse, TableMismatch, pick_device, train
    from flappy_dist.replay.client import ReplayError

    args.set += budget_overrides(args)
    config = load_config(args)
    if config is None:
        return 2
    try:
        device = pick_device(args.device or config.learner.device)
    except ValueError as error:
        print(f"flappy-dist learner: {error}", file=sys.stderr)
        return 2
    torch.set_num_threads(config.learner.threads)
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    try:
        train(
            args.server,
            config,
            device,
            pathlib.Path(args.run_dir),
            args.resume,
            stop,
            args.timeout,
            log=lambda line: print(line, flush=True),
            security=client_security(args),
        )
    except (RunDirInUse, TableMismatch) as error:
        print(f"flappy-dist learner: {error}", file=sys.stderr)
        return 2
    except (ReplayError, TimeoutError) as error:
        print(f"flappy-dist learner: {error}", file=sys.stderr)
        return 1
    return 0


def add_learner_parser(roles) -> None:
    learner = roles.add_parser(
        "learner",
        help="train the motion transformer from the replay server and publish its EMA weights",
        description="The learner process: samples batches, trains, publishes the EMA weights "
        "every learner.publish_every_updates, checkpoints into RUN_DIR/checkpoints and logs "
        "TensorBoard scalars into RUN_DIR/tensorboard. SIGTERM/SIGINT: checkpoint, then exit.",
    )
    add_server_arguments(learner, timeout=30.0)
    add_config_arguments(learner)
    learner.add_argument(
        "--device",
        choices=["auto", "cpu", "cuda"],
        help="where to train (default: the config's learner.device; auto: cuda if there is one)",
    )
    learner.add_argument(
        "--run-dir",
        default="runs/learner",
        help="checkpoints and TensorBoard logs go here (default runs/learner)",
    )
    learner.add_argument(
        "--resume",
        action="store_true",
        help="continue from the newest checkpoint in RUN_DIR/checkpoints",
    )
    add_budget_arguments(learner)
    learner.set_defaults(run=run_learner_command)


def run_local(args) -> int:
    from flappy_dist.config import DEFAULT
    from flappy_dist.launch import launch

    args.set += budget_overrides(args)
    if args.resume:
        run_dir = pathlib.Path(args.resume)
        problem = None
        if args.config is not None or args.run_dir is not None:
            problem = (
                "give --resume RUN_DIR alone: the run's own config.yaml is its config (add "
                "--set to change a value)"
            )
        elif not (run_dir / "config.yaml").is_file():
            problem = (
                f"{run_dir} holds no run to resume (no config.yaml): give a directory made by "
                "`flappy-dist run`"
            )
        if problem:
            print(f"flappy-dist run: {problem}", file=sys.stderr)
            return 2
        args.config = str(run_dir / "config.yaml")
    else:
        args.config = args.config or DEFAULT
        run_dir = pathlib.Path(args.run_dir or time_stamped_run_dir())
        if (run_dir / "config.yaml").exists() or any(
            (run_dir / "checkpoints").glob("learner-*.pt")
        ):
            print(
                f"flappy-dist run: {run_dir} holds an earlier run (its config.yaml or "
                "checkpoints): give a fresh --run-dir, or none for runs/<date>-<time>; or "
                f"continue that run with `flappy-dist run --resume {run_dir}`",
                file=sys.stderr,
            )
            return 2
    if load_config(args) is None:  # checked here, with every override, before any child starts
        return 2
    return launch(
        args.config,
        args.set,
        args.actors,
        args.minutes,
        run_dir,
        args.eval_every_minutes,
        args.eval_steps,
        args.port,
        resume=bool(args.resume),
        seed=args.seed,
    )


def add_run_parser(roles) -> None:
    local = roles.add_parser(
        "run",
        help="run a server, N actors and a learner on this machine, with one progress line",
        description="Start the replay server, the actors and the learner as child processes on "
        "127.0.0.1, and start again any that dies (the server from its checkpoint, the learner "
        "resuming); stop them all at the end, after --minutes, or on Ctrl-C. Checkpoints, "
        "TensorBoard logs and every process's log land in the run directory.",
    )
    add_config_arguments(local)
    local.set_defaults(config=None)  # cpu, unless --resume: then the run's config.yaml
    local.add_argument("--actors", type=positive_int, default=1, help="actor processes (default 1)")
    local.add_argument(
        "--port",
        type=port_number,
        default=8000,
        help="the server's port on 127.0.0.1, where `stats` looks by default (default 8000; "
        "0: any free port)",
    )
    add_budget_arguments(local)
    local.add_argument("--run-dir", help="where the run's files go (default runs/YYYYMMDD-HHMMSS)")
    local.add_argument(
        "--resume",
        metavar="RUN_DIR",
        help="continue the stopped run in RUN_DIR: its config.yaml, the server's replay "
        "checkpoint, the learner's newest checkpoint, its curve.csv (default: a new run)",
    )
    local.add_argument(
        "--eval-every-minutes",
        type=float,
        default=5.0,
        metavar="MINUTES",
        help="evaluate the newest checkpoint this often into RUN_DIR/curve.csv and keep the "
        "best as RUN_DIR/best.pt (default 5; 0: never)",
    )
    local.add_argument(
        "--seed",
        type=nonnegative_int,
        default=0,
        help="seeds the actors' games: actor i plays from seed 100000 x SEED + 1000 x i "
        "(default 0); the networks' seed is the config's learner.seed",
    )
    local.add_argument(
        "--eval-steps",
        type=positive_int,
        default=60_000,
        help="env steps per evaluation, over 16 greedy envs, score limit 1000: a fixed cost "
        "(20,000 such steps took ~6 s here), reported as pipes per crash (default 60000)",
    )
    local.set_defaults(run=run_local)


def run_ablate(args) -> int:
    from flappy_dist import ablate
    from flappy_dist.config import DEFAULT

    args.config = args.config or DEFAULT
    variants = {}
    try:
        if args.variants:
            variants.update(ablate.read_variants(pathlib.Path(args.variants)))
    except ValueError as error:
        print(f"flappy-dist ablate: {error}", file=sys.stderr)
        return 2
    for name, *sets in args.variant or []:
        variants[name] = sets
    common = list(args.set)  # the command's own --set: every variant's too
    variants = {name: [*common, *sets] for name, sets in variants.items()}
    if not variants:
        print(
            "flappy-dist ablate: give --variant NAME [KEY=VALUE ...] or --variants FILE",
            file=sys.stderr,
        )
        return 2
    for name, sets in variants.items():  # every variant's config checked before any run
        args.set = [*sets, "learner.seed=0"]
        if any("=" not in s for s in sets) or load_config(args) is None:
            print(f"flappy-dist ablate: variant {name!r}: bad --set in {sets}", file=sys.stderr)
            return 2
    out = pathlib.Path(args.out or time_stamped_run_dir() + "-ablate")
    taken = [n for n in variants for s in args.seeds if (out / ablate.run_dir_name(n, s)).exists()]
    if taken:
        print(
            f"flappy-dist ablate: {out} already holds runs {taken}: give a fresh --out",
            file=sys.stderr,
        )
        return 2
    rows = ablate.ablate(
        args.config,
        variants,
        args.seeds,
        args.minutes,
        out,
        args.eval_steps,
        args.eval_every_minutes,
        log=lambda line: print(line, flush=True),
    )
    print(ablate.table(rows))
    try:
        print(f"wrote {out / 'ablation.json'} and {ablate.plot(out, rows)}")
    except RuntimeError as error:  # no matplotlib: the table and the JSON are there
        print(f"wrote {out / 'ablation.json'}; no figure: {error}")
    return 1 if any("error" in r for r in rows) else 0


def add_ablate_parser(roles) -> None:
    ablation = roles.add_parser(
        "ablate",
        help="train named variants of a config x seeds for the same minutes, one after "
        "another, and compare their last checkpoints on one step budget",
        description="Each variant is a list of --set overrides of --config. Every variant x "
        "seed is a `flappy-dist run` of --minutes into OUT/VARIANT-sSEED, then its last "
        "checkpoint plays --eval-steps steps (16 envs, score limit 1000, seeds from 2,000,000). "
        "Prints a table (pipes per crash with its 95% interval, mean, median, updates/s, env "
        "steps/s, minutes to the first pipe) and writes OUT/ablation.json and OUT/ablation.png.",
    )
    add_config_arguments(ablation)
    ablation.add_argument(
        "--variant",
        nargs="+",
        action="append",
        metavar=("NAME", "KEY=VALUE"),
        help="a variant: its name, then its --set overrides (none: the config as it is); "
        "repeat for each, e.g. --variant base --variant n3 learner.n_step=3",
    )
    ablation.add_argument(
        "--variants",
        metavar="FILE.yaml",
        help="variants from a YAML mapping of names to lists of KEY=VALUE "
        "(configs/ablations/cpu.yaml), before any --variant",
    )
    ablation.add_argument(
        "--seeds",
        type=nonnegative_int,
        nargs="+",
        default=[1],
        help="seeds of every variant: learner.seed and the actors' games (default 1)",
    )
    ablation.add_argument(
        "--minutes",
        type=positive_float,
        default=10.0,
        help="training minutes of each run (default 10)",
    )
    ablation.add_argument(
        "--eval-steps",
        type=positive_int,
        default=200_000,
        help="env steps of each run's final evaluation (default 200000)",
    )
    ablation.add_argument(
        "--eval-every-minutes",
        type=positive_float,
        default=2.0,
        help="in-run evaluations (20,000 steps each) this often, for the curves and the "
        "minutes to the first pipe (default 2)",
    )
    ablation.add_argument("--out", help="where the runs go (default runs/YYYYMMDD-HHMMSS-ablate)")
    ablation.set_defaults(run=run_ablate)


def time_stamped_run_dir() -> str:
    import time

    return time.strftime("runs/%Y%m%d-%H%M%S")


def run_plot(args) -> int:
    from flappy_dist.analysis.plot import plot_curve

    try:
        out = plot_curve(pathlib.Path(args.run_dir), pathlib.Path(args.out) if args.out else None)
    except RuntimeError as error:
        print(f"flappy-dist plot: {error}", file=sys.stderr)
        return 1
    print(out)
    return 0


def add_plot_parser(roles) -> None:
    plot = roles.add_parser(
        "plot",
        help="render a run's learning curve (RUN_DIR/curve.csv) to a PNG",
        description="Pipes per crash (with its 95% interval) of the run's periodic greedy "
        "evaluations against wall time and env steps, as RUN_DIR/curve.png (needs "
        "matplotlib: the plot extra).",
    )
    plot.add_argument("run_dir", metavar="RUN_DIR", help="a directory made by flappy-dist run")
    plot.add_argument("--out", help="the PNG to write (default RUN_DIR/curve.png)")
    plot.set_defaults(run=run_plot)


def run_analyze(args) -> int:
    from flappy_dist.agent import WeightsError
    from flappy_dist.analysis.eval_figures import EvalFileError

    if not args.checkpoint and not args.eval:
        print(
            "flappy-dist analyze: give --checkpoint SPEC (the model's figures), --eval FILE.json "
            "(the crash and score figures), or both",
            file=sys.stderr,
        )
        return 2
    out = pathlib.Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        print(f"flappy-dist analyze: cannot make --out {out}: {error.strerror}", file=sys.stderr)
        return 2
    written = []
    try:
        if args.eval:
            written += analyze_eval_files(args.eval, out)
        if args.checkpoint:
            written += analyze_checkpoint(args, out)
    except (WeightsError, EvalFileError, RuntimeError) as error:
        print(f"flappy-dist analyze: {error}", file=sys.stderr)
        return 1
    except OSError as error:  # a figure that cannot be written: a full disk, a folder in its way
        where = error.filename or "a figure"
        print(f"flappy-dist analyze: cannot write {where}: {error.strerror}", file=sys.stderr)
        return 1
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
    from flappy_dist.analysis.analyze import analyze_model

    torch.set_num_threads(1)
    model = load_model(args.checkpoint)
    title = args.checkpoint.rstrip("/").split("/")[-1]
    return analyze_model(model, out, title, args.seed, args.steps, args.heads, args.private_zone)


MAX_ANALYSED_STEPS = 3000


def analysed_steps(text: str) -> int:
    steps = positive_int(text)
    if steps > MAX_ANALYSED_STEPS:
        raise argparse.ArgumentTypeError(
            f"at most {MAX_ANALYSED_STEPS:,} steps (every frame is kept in memory), got {steps:,}"
        )
    return steps


def add_analyze_parser(roles) -> None:
    analysis = roles.add_parser(
        "analyze",
        help="the paper's analysis figures: embeddings, attention, Q-values, crashes, scores",
        description="Draw what a checkpoint learned (--checkpoint: embedding-similarity.png, "
        "attention.gif, attention-{entering,in,leaving}.png, qvalues.png, from one greedy "
        "episode) and what evaluations found (--eval: crashes.png, scores.png, "
        "eval-merged.json, shards of one evaluation merged) into --out. Needs matplotlib "
        "(the plot extra).",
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
        "results (the eval Job's pod logs); the shards of one evaluation are merged, each "
        "evaluation gets its colour (default: no crash and score figures)",
    )
    analysis.add_argument(
        "--out", default="analysis", help="the folder to write into (default analysis/)"
    )
    analysis.add_argument(
        "--seed",
        type=nonnegative_int,
        default=0,
        help="seed of the analysed episode, as eval's (default 0)",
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
    analysis.set_defaults(run=run_analyze)


def run_play(args) -> int:
    import torch

    from flappy_dist.agent import WeightsError, load_model
    from flappy_dist.analysis.play import play

    torch.set_num_threads(1)
    problem = output_problem(args.out)
    if problem:
        print(f"flappy-dist play: {problem}", file=sys.stderr)
        return 2
    try:
        model = load_model(args.checkpoint)
        result = play(
            model,
            pathlib.Path(args.out),
            args.seed,
            args.max_steps,
            args.frame_skip,
            args.private_zone,
        )
    except (WeightsError, RuntimeError) as error:
        print(f"flappy-dist play: {error}", file=sys.stderr)
        return 1
    print(
        f"wrote {args.out}: {result['frames']} frames, {result['steps']} steps, "
        f"{result['score']} pipes, ended by {result['ended']}"
    )
    return 0


def add_play_parser(roles) -> None:
    show_play = roles.add_parser(
        "play",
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
    show_play.set_defaults(run=run_play)


def bench_env(args) -> int:
    from flappy_dist.bench import env

    result = env.run(args.steps, args.vector_steps, args.envs, args.seed)
    print(json.dumps(result) if args.json else env.format_table(result))
    return 0


def add_bench_env_parser(targets) -> None:
    env = targets.add_parser(
        "env",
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
    env.set_defaults(run=bench_env)


def serve(args) -> int:
    import signal
    import threading

    from flappy_dist.config import ConfigError, replay_config
    from flappy_dist.replay.auth import AuthError
    from flappy_dist.replay.server import ReplayServer, TlsFiles

    problem = server_flags_problem(args)
    if problem:
        print(f"flappy-dist server: {problem}", file=sys.stderr)
        return 2
    try:
        replay = replay_config(args.config, args.set)
        tables = replay.tables
        server = ReplayServer(
            tables,
            args.host,
            args.port,
            limits=replay.limits,
            max_message_bytes=args.max_message_mb << 20,
            checkpoint_dir=args.checkpoint_dir,
            checkpoint_every_s=args.checkpoint_every_seconds or replay.limits.checkpoint_every_s,
            auth_file=args.auth_file,
            tls=TlsFiles(args.tls_cert, args.tls_key, args.tls_client_ca)
            if args.tls_cert
            else None,
            log=lambda line: print(line, flush=True),
        )
    except (ConfigError, AuthError) as error:
        print(f"flappy-dist server: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"flappy-dist server: {error}{holder_of(args.host, args.port)}", file=sys.stderr)
        return 2
    metrics = None
    if args.metrics_port is not None:
        from flappy_dist.replay.metrics import serve_metrics

        try:
            metrics = serve_metrics(server.service.info, args.host, args.metrics_port)
        except OSError as error:
            server.stop(grace=0)
            print(
                f"flappy-dist server: cannot serve metrics on {args.host}:{args.metrics_port}: "
                f"{error.strerror or error}",
                file=sys.stderr,
            )
            return 2
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    signal.signal(signal.SIGHUP, lambda *_: server.reload_auth())  # tokens rotated: read them
    server.start()
    names = ", ".join(f"{t.name} (max_size {t.max_size})" for t in tables)
    served = f"; metrics on http://{args.host}:{metrics.server_port}/metrics" if metrics else ""
    print(f"replay server listening on {server.address}; tables: {names}{served}", flush=True)
    while not stop.wait(1.0):  # a wait with a timeout: a signal that another thread took
        pass  # still runs its handler here within a second
    print("shutting down: cancelling waiting calls", flush=True)
    if metrics is not None:
        metrics.shutdown()
    server.stop(grace=args.grace)
    return 0


def holder_of(host: str, port: int) -> str:
    """What holds a port we could not listen on, where it can be known: a flappy-dist replay
    server (it answers health there), as words to add to the error; else ""."""
    from flappy_dist.replay.client import ReplayClient, ReplayError

    address = f"{'127.0.0.1' if host in ('0.0.0.0', '::') else host}:{port}"
    try:
        with ReplayClient(address, timeout=1.0) as client:
            client.health()
    except ReplayError as error:  # health needs no token: only our TLS server refuses it
        if "uses TLS" not in str(error):
            return ""  # nothing of ours there
    return (
        f"; a flappy-dist replay server answers there (`flappy-dist stats --server {address}`"
        " shows it): stop it, or give another --port"
    )


def server_flags_problem(args) -> str | None:
    """What is wrong with a server's flags, or None."""
    import ipaddress

    if args.checkpoint_every_seconds is not None and args.checkpoint_dir is None:
        return "--checkpoint-every-seconds needs --checkpoint-dir"
    if bool(args.tls_cert) != bool(args.tls_key):
        return "give --tls-cert and --tls-key together"
    if args.tls_client_ca and not args.tls_cert:
        return "--tls-client-ca (mutual TLS) needs --tls-cert and --tls-key"
    try:
        loopback = args.host == "localhost" or ipaddress.ip_address(args.host).is_loopback
    except ValueError:
        loopback = False
    if not loopback and not args.auth_file and not args.insecure:
        return (
            f"--host {args.host} opens the server to a network, and without --auth-file anyone "
            "who reaches its port may insert, sample, publish weights and empty tables. Give "
            "--auth-file (tokens: `flappy-dist token new --role actor`) and, off a trusted "
            "network, --tls-cert/--tls-key (`flappy-dist certs`); or --insecure to accept that"
        )
    return None


def add_server_parser(roles) -> None:
    server = roles.add_parser(
        "server",
        help="run the replay server (tables from a config, a parameter table)",
        description="Run the replay server until SIGTERM or SIGINT.",
    )
    add_config_arguments(server)
    server.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface)",
    )
    server.add_argument(
        "--port",
        type=port_number,
        default=8000,
        help="port to listen on (default 8000; 0: any free port, printed at start)",
    )
    server.add_argument(
        "--max-message-mb",
        type=positive_int,
        default=64,
        help="largest gRPC message, in MiB (default 64)",
    )
    server.add_argument(
        "--grace",
        type=float,
        default=5.0,
        help="seconds calls may finish in at shutdown (default 5)",
    )
    server.add_argument(
        "--metrics-port",
        type=port_number,
        metavar="PORT",
        help="serve Prometheus metrics on http://HOST:PORT/metrics (default: none)",
    )
    server.add_argument(
        "--auth-file",
        metavar="FILE",
        help="YAML of role -> token hashes (actor, learner, viewer): every call but health "
        "needs a token whose role allows it; read again on SIGHUP and when it changes (a "
        "removed token's open calls end; a bad file keeps the tokens in force) (default: no "
        "tokens; loopback only, or --insecure)",
    )
    server.add_argument(
        "--tls-cert", metavar="PEM", help="serve TLS with this certificate (default: plaintext)"
    )
    server.add_argument("--tls-key", metavar="PEM", help="the key of --tls-cert")
    server.add_argument(
        "--tls-client-ca",
        metavar="PEM",
        help="mutual TLS: clients need a certificate signed by this CA (default: not asked)",
    )
    server.add_argument(
        "--insecure",
        action="store_true",
        help="listen on a non-loopback --host without --auth-file (anyone who reaches the port "
        "may do anything)",
    )
    server.add_argument(
        "--checkpoint-dir",
        help="folder for checkpoints: the newest valid one is loaded at start, "
        "one is written at SIGTERM/SIGINT (default: no checkpoints)",
    )
    server.add_argument(
        "--checkpoint-every-seconds",
        type=float,
        metavar="SECONDS",
        help="also write a checkpoint every SECONDS (needs --checkpoint-dir; default: the "
        "config's replay.checkpoint_every_s: 60 in cpu, 300 in paper)",
    )
    server.set_defaults(run=serve)


def stats(args) -> int:
    from flappy_dist.replay import stats as table_stats
    from flappy_dist.replay.client import ReplayClient, ReplayError

    try:
        with ReplayClient(args.server, args.timeout, client_security(args)) as client:
            return table_stats.show(client, args.json, args.watch)
    except ReplayError as error:
        print(f"flappy-dist stats: {error}", file=sys.stderr)
        return 1


def add_stats_parser(roles) -> None:
    show = roles.add_parser(
        "stats",
        help="show a replay server's tables, rate limiters and parameters",
        description="Per table: size, inserts, samples, the limiter and its blocked time, "
        "stored against raw bytes; the parameter version; writers, samplers, uptime.",
    )
    add_server_arguments(show, timeout=5.0)
    add_json_argument(show)
    show.add_argument(
        "--watch",
        type=float,
        metavar="SECONDS",
        help="refresh every SECONDS with rates per second, until Ctrl-C (default: show once)",
    )
    show.set_defaults(run=stats)


def bench_replay(args) -> int:
    from flappy_dist.bench import replay

    try:
        result = replay.run(
            args.games,
            args.steps,
            args.sample_seconds,
            args.chunk_length,
            args.tls,
            args.peer,
            args.peer_python,
        )
    except replay.PeerError as error:
        print(f"flappy-dist bench replay: {error}", file=sys.stderr)
        return 1
    print(json.dumps(result) if args.json else replay.format_table(result))
    return 0


def add_bench_replay_parser(targets) -> None:
    replay = targets.add_parser(
        "replay",
        help="replay server speed and memory: server, writer and sampler in three processes",
        description="Fill a replay server with items of real LIDAR frames, sample batches of 256, "
        "then both at once; server memory and CPU per item from /proc; 4.3 MB parameter push/pull.",
    )
    add_json_argument(replay)
    replay.add_argument(
        "--games",
        type=positive_int,
        default=64,
        help="recorded games, one episode each (default 64)",
    )
    replay.add_argument(
        "--steps",
        type=positive_int,
        default=1600,
        help="transitions per game (default 1600: 102,400 items)",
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
    replay.set_defaults(run=bench_replay)


def bench_scale(args) -> int:
    from flappy_dist.bench import scale
    from flappy_dist.config import ConfigError, load

    try:
        load(args.config)  # before any process starts
    except ConfigError as error:
        print(f"flappy-dist bench scale: {error}", file=sys.stderr)
        return 2
    result = scale.run(
        args.streams, args.seconds, args.config, args.actors, args.actor_envs, args.fleet_seconds
    )
    print(json.dumps(result) if args.json else scale.format_table(result))
    return 0


def add_bench_scale_parser(targets) -> None:
    grow = targets.add_parser(
        "scale",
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
        "--seconds", type=float, default=5.0, help="seconds per stream count (default 5)"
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
        type=float,
        default=60.0,
        help="how long the fleet is measured once every actor plays (default 60)",
    )
    grow.set_defaults(run=bench_scale)


def bench_learner(args) -> int:
    from flappy_dist.bench import learner

    try:
        result = learner.run(args.configs, args.seconds, args.device)
    except ValueError as error:  # a ConfigError, or --device cuda without a GPU
        print(f"flappy-dist bench learner: {error}", file=sys.stderr)
        return 2
    print(json.dumps(result) if args.json else learner.format_table(result))
    return 0


def add_bench_learner_parser(targets) -> None:
    learn = targets.add_parser(
        "learner",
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
    learn.set_defaults(run=bench_learner)


def health(args) -> int:
    """grpc.health.v1 Check of the replay service: exit 0 when it serves (a container probe)."""
    from flappy_dist.replay.client import ReplayClient, ReplayError

    try:
        with ReplayClient(args.server, args.timeout, client_security(args)) as client:
            status = client.health()
    except ReplayError as error:
        print(f"flappy-dist health: {error}", file=sys.stderr)
        return 1
    print(f"{args.server}: {status}")
    return 0 if status == "SERVING" else 1


def add_health_parser(roles) -> None:
    probe = roles.add_parser(
        "health",
        help="check that a replay server serves (grpc.health.v1): exit 0 if it does",
        description="One grpc.health.v1 Check of the replay service, for container probes: "
        "prints the status; exit 0 when SERVING, 1 otherwise.",
    )
    add_server_arguments(probe, timeout=5.0)
    probe.set_defaults(run=health)


def new_token(args) -> int:
    import os

    from flappy_dist.replay.auth import AuthError, add_token, new_token, token_hash

    token = new_token()
    try:
        if args.auth_file:
            add_token(args.auth_file, args.role, token_hash(token))
        if args.out:
            fd = os.open(args.out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(token + "\n")
    except (AuthError, OSError) as error:
        print(f"flappy-dist token: {getattr(error, 'strerror', None) or error}", file=sys.stderr)
        return 1
    if not args.out:
        print(
            f"token for the {args.role} role (give it to the client with --token-file or "
            f"${TOKEN_ENV}; it is stored nowhere else):\n{token}"
        )
    else:
        print(f"wrote the {args.role} token to {args.out} (mode 600)")
    line = f"  - {token_hash(token)}"
    if args.auth_file:
        print(f"added under {args.role}: in {args.auth_file}:\n{line}")
    else:
        print(f"add this line under `{args.role}:` in the server's --auth-file:\n{line}")
    return 0


def add_new_token_parser(roles) -> None:
    token = roles.add_parser(
        "token",
        help="make a client token for a role, and the line of the server's auth file",
        description="`token new --role ROLE` prints a new random token and the SHA-256 line "
        "to add under ROLE in the server's --auth-file (the server keeps hashes only). Roles: "
        "actor (insert, get params, report episodes), learner (also sample, set params, "
        "checkpoint, reset, server info), viewer (server info).",
    )
    token.add_argument("action", choices=["new"], help="new: make a token")
    token.add_argument("--role", required=True, choices=["actor", "learner", "viewer"])
    token.add_argument("--out", metavar="FILE", help="write the token to FILE (mode 600)")
    token.add_argument(
        "--auth-file", metavar="FILE", help="also add its hash to this auth file (made if new)"
    )
    token.set_defaults(run=new_token)


def make_certs(args) -> int:
    from flappy_dist.replay.tls import make_certs as write_certs

    hosts = [h.strip() for h in args.hosts.split(",") if h.strip()]
    if not hosts:
        print("flappy-dist certs: --hosts needs at least one name or address", file=sys.stderr)
        return 2
    try:
        written = write_certs(args.dir, hosts, args.days)
    except OSError as error:
        print(f"flappy-dist certs: cannot write to {args.dir}: {error.strerror}", file=sys.stderr)
        return 1
    print(f"wrote {', '.join(p.name for p in written.values())} to {args.dir}")
    print(
        f"server: --tls-cert {written['server.pem']} --tls-key {written['server.key']} "
        f"[--tls-client-ca {written['ca.pem']}]\n"
        f"clients: --tls-ca {written['ca.pem']} "
        f"[--tls-cert {written['client.pem']} --tls-key {written['client.key']}]"
    )
    return 0


def add_make_certs_parser(roles) -> None:
    certs = roles.add_parser(
        "certs",
        help="make a CA, a server certificate for --hosts and a client certificate (PEM)",
        description="Write ca.pem (the CA; its key is not kept), server.pem/server.key (valid "
        "for every name and IP address of --hosts) and client.pem/client.key (for mutual TLS) "
        "into DIR.",
    )
    certs.add_argument("dir", metavar="DIR", help="folder to write the files into (made if new)")
    certs.add_argument(
        "--hosts",
        required=True,
        metavar="NAME,IP,...",
        help="the names and addresses clients reach the server by, comma-separated",
    )
    certs.add_argument(
        "--days", type=positive_int, default=365, help="days the certificates are valid (365)"
    )
    certs.set_defaults(run=make_certs)


def take_checkpoint(args) -> int:
    from flappy_dist.replay.client import ReplayClient, ReplayError

    try:
        with ReplayClient(args.server, args.timeout, client_security(args)) as client:
            print(client.checkpoint())
    except ReplayError as error:
        print(f"flappy-dist checkpoint: {error}", file=sys.stderr)
        return 1
    return 0


def run_chaos_command(args) -> int:
    from flappy_dist import chaos
    from flappy_dist.replay.client import ReplayError

    if load_config(args) is None:
        return 2
    run_dir = pathlib.Path(args.run_dir or time_stamped_run_dir() + "-chaos")
    if run_dir.exists() and any(run_dir.iterdir()):
        print(f"flappy-dist chaos: {run_dir} is not empty: give a fresh --run-dir", file=sys.stderr)
        return 2
    kinds = tuple(args.kinds.split(","))
    unknown = set(kinds) - set(chaos.KINDS)
    if unknown:
        print(
            f"flappy-dist chaos: unknown fault kinds {sorted(unknown)}; known: "
            f"{','.join(chaos.KINDS)}",
            file=sys.stderr,
        )
        return 2
    try:
        report = chaos.run_chaos(
            args.config,
            args.set,
            args.actors,
            args.faults,
            args.seed,
            run_dir,
            (args.min_gap_seconds, args.max_gap_seconds),
            args.stall_seconds,
            kinds,
            60 * args.finish_minutes,
            args.minutes,
        )
    except (RuntimeError, ReplayError) as error:
        print(f"flappy-dist chaos: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"flappy-dist chaos: interrupted; the run stopped, its files: {run_dir}")
        return 130
    chaos.print_report(report)
    if args.json:
        chaos.to_json(report, args.json)
    run = report["run"]
    good = report["all_survived"] and run["exit_code"] == 0 and run["finished"]
    return 0 if good and not run["errors"] else 1


def add_chaos_parser(roles) -> None:
    chaos = roles.add_parser(
        "chaos",
        help="a training run hit by seeded faults (kill -9 of each process, a stalled server); "
        "checks what survived",
        description="Start `flappy-dist run`, then at random moments (seeded: --seed replays a "
        "failure) kill -9 the server, the learner or an actor, or stall the server; after each "
        "fault check that every item checkpointed before it is back unchanged, none twice, the "
        "table's counters add up, the learner did not go back past its checkpoint, and how "
        "long training took to resume. Then let the run finish its train steps. Samples every "
        "process's memory each minute (with --faults 0: a soak). Exit 0 if all held.",
    )
    add_config_arguments(chaos)
    chaos.add_argument("--actors", type=positive_int, default=2, help="actors (default 2)")
    chaos.add_argument(
        "--faults", type=int, default=8, help="faults to inject (default 8; 0: a soak)"
    )
    chaos.add_argument("--seed", type=int, default=0, help="seeds the faults' order and moments")
    chaos.add_argument(
        "--kinds",
        default="server,learner,actor,stall",
        help="fault kinds, in turn in a seeded order (default server,learner,actor,stall)",
    )
    chaos.add_argument(
        "--min-gap-seconds", type=float, default=5.0, help="least time between faults (default 5)"
    )
    chaos.add_argument(
        "--max-gap-seconds", type=float, default=15.0, help="most time between faults (default 15)"
    )
    chaos.add_argument(
        "--stall-seconds", type=float, default=15.0, help="how long a stall lasts (default 15)"
    )
    chaos.add_argument(
        "--finish-minutes",
        type=float,
        default=30.0,
        help="after the faults, how long the run may take to finish its train steps (default 30)",
    )
    chaos.add_argument(
        "--minutes",
        type=float,
        help="end the run after this many minutes (a soak) rather than at its train steps",
    )
    chaos.add_argument("--run-dir", help="the run's directory (default runs/DATE-TIME-chaos)")
    chaos.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    chaos.set_defaults(run=run_chaos_command)


def add_checkpoint_parser(roles) -> None:
    ckpt = roles.add_parser(
        "checkpoint",
        help="ask a replay server to write a checkpoint now; prints its path",
        description="Ask a replay server (started with --checkpoint-dir) to write a checkpoint.",
    )
    add_server_arguments(ckpt, timeout=600.0)
    ckpt.set_defaults(run=take_checkpoint)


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
    add_server_parser(roles)
    add_checkpoint_parser(roles)
    add_chaos_parser(roles)
    add_health_parser(roles)
    add_stats_parser(roles)
    add_actor_parser(roles)
    add_learner_parser(roles)
    add_run_parser(roles)
    add_ablate_parser(roles)
    add_plot_parser(roles)
    add_play_parser(roles)
    add_eval_parser(roles)
    add_analyze_parser(roles)
    add_export_model_parser(roles)
    add_new_token_parser(roles)
    add_make_certs_parser(roles)
    bench = roles.add_parser("bench", help="measure speed (prints figures, checks nothing)")
    targets = bench.add_subparsers(dest="target", metavar="TARGET", required=True)
    add_bench_env_parser(targets)
    add_bench_replay_parser(targets)
    add_bench_scale_parser(targets)
    add_bench_learner_parser(targets)
    return parser


def main(argv=None) -> int:
    import os

    from flappy_dist.children import end_with_parent

    end_with_parent()
    # gRPC's C core logs every failed TLS handshake of a peer at INFO: the commands say it.
    os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
    try:
        args = build_parser().parse_args(argv)
        return args.run(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `flappy-dist ... | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
        return 141
