"""The commands that train: actor, learner, and run (a server, actors and a learner here)."""

import json
import pathlib
import threading

from flappy_dist import selection
from flappy_dist.children import set_on_signals
from flappy_dist.cli.options import (
    CommandError,
    add_config_arguments,
    add_server_arguments,
    client_security,
    load_config,
    nonnegative_int,
    port_number,
    positive_float,
    positive_int,
    shard,
    time_stamped_run_dir,
)


def run_actor_command(args) -> int:
    from flappy_dist.actor import run_actor

    config = load_config(args)
    security = client_security(args)
    return run_actor(args.server, config, args.envs, args.seed, args.timeout, security, args.fleet)


def add_actor_parser(roles, name: str):
    actor = roles.add_parser(
        name,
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
    return actor


def add_budget_arguments(parser, default: str = "the config's budget") -> None:
    """--train-steps N or --minutes M: the learner's budget, which its schedules span."""
    budget = parser.add_mutually_exclusive_group()
    budget.add_argument(
        "--train-steps",
        type=positive_int,
        help="train for this many learner updates, the learning rate's cosine spanning them "
        f"(sets learner.train_steps=N, learner.train_minutes=null; default: {default})",
    )
    budget.add_argument(
        "--minutes",
        type=positive_float,
        help="train for this many minutes, whatever the machine's speed: the learning rate's "
        "cosine spans them (sets learner.train_minutes=M, learner.train_steps=null; default: "
        f"{default})",
    )


def budget_overrides(args) -> list[str]:
    """The --set overrides that --train-steps or --minutes stand for."""
    if args.train_steps is not None:
        return [f"learner.train_steps={args.train_steps}", "learner.train_minutes=null"]
    if args.minutes is not None:
        return [f"learner.train_minutes={args.minutes:g}", "learner.train_steps=null"]
    return []


def run_learner_command(args) -> int:
    import torch

    from flappy_dist.learner import pick_device, train

    args.set += budget_overrides(args)
    config = load_config(args)
    try:
        device = pick_device(args.device or config.learner.device)
    except ValueError as error:
        raise CommandError(str(error), 2) from None
    torch.set_num_threads(config.learner.threads)
    stop = threading.Event()
    set_on_signals(stop)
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
    except TimeoutError as error:  # no batch from the server in time
        raise CommandError(str(error), 1) from None
    return 0


def add_learner_parser(roles, name: str):
    learner = roles.add_parser(
        name,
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
    return learner


def add_final_selection_arguments(parser) -> None:
    """--final-candidates K and --final-eval-steps N: the end-of-run choice of best.pt."""
    parser.add_argument(
        "--final-candidates",
        type=nonnegative_int,
        default=selection.DEFAULT_CANDIDATES,
        metavar="K",
        help="at the end, the K best checkpoints of the in-run evaluations (the last one "
        "always among them) play again on --final-eval-steps and the winner becomes "
        "RUN_DIR/best.pt; the table lands in RUN_DIR/final.csv and the log (default "
        f"{selection.DEFAULT_CANDIDATES}; 0: best.pt is the in-run evaluations' best)",
    )
    parser.add_argument(
        "--final-eval-steps",
        type=positive_int,
        default=selection.DEFAULT_STEPS,
        metavar="N",
        help="greedy env steps of each candidate in the final selection (fewer for one that "
        f"crashes {selection.FINAL_CRASHES} times first), no score limit, on "
        f"seeds from {selection.FINAL_SEED:,}, over every core (default "
        f"{selection.DEFAULT_STEPS:,}: ~20 crashes of a bird of 5,000 pipes per crash)",
    )


def run_local(args) -> int:
    from flappy_dist.config import DEFAULT
    from flappy_dist.launch import launch

    args.set += budget_overrides(args)
    if args.resume:
        run_dir = pathlib.Path(args.resume)
        if args.config is not None or args.run_dir is not None:
            raise CommandError(
                "give --resume RUN_DIR alone: the run's own config.yaml is its config (add "
                "--set to change a value)",
                2,
            )
        if not (run_dir / "config.yaml").is_file():
            raise CommandError(
                f"{run_dir} holds no run to resume (no config.yaml): give a directory made by "
                "`flappy-dist run`",
                2,
            )
        args.config = str(run_dir / "config.yaml")
    else:
        args.config = args.config or DEFAULT
        run_dir = pathlib.Path(args.run_dir or time_stamped_run_dir())
        if (run_dir / "config.yaml").exists() or any(
            (run_dir / "checkpoints").glob("learner-*.pt")
        ):
            raise CommandError(
                f"{run_dir} holds an earlier run (its config.yaml or checkpoints): give a fresh "
                "--run-dir, or none for runs/<date>-<time>; or continue that run with "
                f"`flappy-dist run --resume {run_dir}`",
                2,
            )
    load_config(args)  # checked here, with every override, before any child starts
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
        final_candidates=args.final_candidates,
        final_eval_steps=args.final_eval_steps,
        hosts=read_hosts(args.hosts_file) if args.hosts_file else None,
    )


def read_hosts(path: str) -> dict:
    """--hosts-file: {"server": {"netns": NAME, "address": IP}, "learner": ..., "actor-0": ...}."""
    try:
        hosts = json.loads(pathlib.Path(path).read_text())
    except (OSError, ValueError) as error:
        raise CommandError(f"--hosts-file {path}: cannot read it as JSON ({error})", 2) from None
    if not isinstance(hosts, dict) or not all(
        isinstance(h, dict) and set(h) <= {"netns", "address"} for h in hosts.values()
    ):
        raise CommandError(
            f"--hosts-file {path}: give {{process name: {{netns: NAME, address: IP}}}}, e.g. "
            '{"server": {"netns": "lab-server", "address": "10.253.1.1"}}',
            2,
        )
    return hosts


def add_run_parser(roles, name: str):
    local = roles.add_parser(
        name,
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
        "checkpoint, the learner's newest checkpoint, its curve.csv; a run stopped in its "
        "final selection does the selection alone (default: a new run)",
    )
    local.add_argument(
        "--eval-every-minutes",
        type=float,
        default=2.0,
        metavar="MINUTES",
        help="evaluate the newest checkpoint this often into RUN_DIR/curve.csv and keep the "
        "best as RUN_DIR/best.pt until the final selection (default 2; 0: never, and no final "
        "selection)",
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
    add_final_selection_arguments(local)
    local.add_argument(
        "--hosts-file",
        metavar="FILE",
        help="JSON: a network namespace and address for each process by name (server, learner, "
        "actor-0, ...): each runs in its namespace, the server listens on its address without "
        "TLS or tokens (--insecure); what `chaos --hosts netns` writes (default: all on "
        "127.0.0.1)",
    )
    return local
