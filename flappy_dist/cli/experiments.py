"""Runs made to compare or to break: ablate (variants x seeds) and chaos (seeded faults)."""

import pathlib
import signal
import sys

from flappy_dist.cli.options import (
    CommandError,
    add_config_arguments,
    load_config,
    nonnegative_int,
    positive_float,
    positive_int,
    time_stamped_run_dir,
)
from flappy_dist.cli.training import add_budget_arguments, add_final_selection_arguments

DEFAULT_ABLATE_MINUTES = 10.0


def run_ablate(args) -> int:
    from flappy_dist import ablate
    from flappy_dist.config import DEFAULT, ConfigError

    args.config = args.config or DEFAULT
    variants = {}
    try:
        if args.variants:
            variants.update(ablate.read_variants(pathlib.Path(args.variants)))
    except ValueError as error:
        raise CommandError(str(error), 2) from None
    for name, *sets in args.variant or []:
        variants[name] = sets
    common = list(args.set)  # the command's own --set: every variant's too
    variants = {name: [*common, *sets] for name, sets in variants.items()}
    if not variants:
        raise CommandError("give --variant NAME [KEY=VALUE ...] or --variants FILE", 2)
    for name, sets in variants.items():  # every variant's config checked before any run
        bad = CommandError(f"variant {name!r}: bad --set in {sets}", 2)
        if any("=" not in s for s in sets):
            raise bad
        args.set = [*sets, "learner.seed=0"]
        try:
            load_config(args)
        except ConfigError as error:  # what is wrong, then (from main) which variant has it
            print(f"flappy-dist ablate: {error}", file=sys.stderr)
            raise bad from None
    if args.train_steps is None and args.minutes is None:
        args.minutes = DEFAULT_ABLATE_MINUTES
    budget, test = ablate.Budget(args.minutes, args.train_steps), ablate_test(args)
    if args.resume and not args.out:
        raise CommandError("--resume continues the ablation in --out: give --out OUT", 2)
    out = pathlib.Path(args.out or time_stamped_run_dir() + "-ablate")
    done = []
    if args.resume:
        try:
            done = ablate.finished_runs(out, args.config, budget, test, variants)
        except ValueError as error:
            raise CommandError(str(error), 2) from None
    else:
        taken = [
            n for n in variants for s in args.seeds if (out / ablate.run_dir_name(n, s)).exists()
        ]
        if taken:
            raise CommandError(
                f"{out} already holds runs {taken}: give a fresh --out, or --resume to keep its "
                "finished runs and continue the one that stopped",
                2,
            )
    rows = ablate.ablate(
        args.config,
        variants,
        args.seeds,
        budget,
        out,
        test,
        args.eval_every_minutes,
        (args.final_candidates, args.final_eval_steps),
        log=lambda line: print(line, flush=True),
        done=done,
    )
    print(ablate.table(rows))
    print(ablate.distribution_table(rows))
    try:
        print(f"wrote {out / ablate.ABLATION} and {ablate.plot(out, rows)}")
    except RuntimeError as error:  # no matplotlib: the table and the JSON are there
        print(f"wrote {out / ablate.ABLATION}; no figure: {error}")
    return 1 if any("error" in r for r in rows) else 0


def ablate_test(args):
    """The test of each run's best.pt: --eval-steps, or --test-episodes with its limit and seed."""
    from flappy_dist.ablate import Test

    if args.test_episodes is None:
        if args.test_score_limit is not None or args.test_seed is not None:
            raise CommandError("--test-score-limit and --test-seed go with --test-episodes", 2)
        return Test(steps=args.eval_steps or Test.steps)
    if args.eval_steps is not None:
        raise CommandError("give --eval-steps or --test-episodes, not both", 2)
    return Test(
        episodes=args.test_episodes,
        score_limit=Test.score_limit if args.test_score_limit is None else args.test_score_limit,
        seed=Test.seed if args.test_seed is None else args.test_seed,
    )


def add_ablate_parser(roles, name: str):
    ablation = roles.add_parser(
        name,
        help="train named variants of a config x seeds for the same budget, one after "
        "another, and compare their best.pt (each run's final selection) on one step budget or "
        "the same episodes",
        description="Each variant is a list of --set overrides of --config. Every variant x "
        "seed is a `flappy-dist run` of --minutes (or --train-steps) into OUT/VARIANT-sSEED, "
        "ending with its final selection of best.pt (--final-candidates, --final-eval-steps); "
        "then best.pt "
        "plays --eval-steps steps (16 envs, score limit 1000, seeds from 2,000,000), or "
        "--test-episodes episodes (the README's tests: the same games for every run). "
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
    add_budget_arguments(ablation, default=f"{DEFAULT_ABLATE_MINUTES:g} minutes")
    ablation.add_argument(
        "--eval-steps",
        type=positive_int,
        help="env steps of each run's evaluation of its best.pt (default 200000)",
    )
    ablation.add_argument(
        "--test-episodes",
        type=positive_int,
        metavar="N",
        help="instead of --eval-steps: each best.pt plays episodes 0..N-1, capped at "
        "--test-score-limit, from --test-seed, over every core; docs/results.md's tests are "
        "20 capped at 3,000 from 80000000 and 100 capped at 10,000 from 90000000",
    )
    ablation.add_argument(
        "--test-score-limit",
        type=positive_int,
        help="with --test-episodes: where an episode ends uncrashed (default 3000)",
    )
    ablation.add_argument(
        "--test-seed",
        type=nonnegative_int,
        help="with --test-episodes: the seed of episode 0, as eval's --seed (default 80000000)",
    )
    add_final_selection_arguments(ablation)
    ablation.add_argument(
        "--eval-every-minutes",
        type=positive_float,
        default=2.0,
        help="in-run evaluations (20,000 steps each) this often, for the curves and the "
        "minutes to the first pipe (default 2)",
    )
    ablation.add_argument("--out", help="where the runs go (default runs/YYYYMMDD-HHMMSS-ablate)")
    ablation.add_argument(
        "--resume",
        action="store_true",
        help="continue the ablation in --out (one that stopped, or one to add variants or "
        "seeds to): the runs OUT/ablation.json holds are kept, a run that stopped goes on from "
        "its checkpoints (`run --resume`), the rest run; give the config, budget and test it "
        "was made with",
    )
    return ablation


def run_chaos_command(args) -> int:
    from flappy_dist import chaos, lab

    load_config(args)
    run_dir = pathlib.Path(args.run_dir or time_stamped_run_dir() + "-chaos")
    if run_dir.exists() and any(run_dir.iterdir()):
        raise CommandError(f"{run_dir} is not empty: give a fresh --run-dir", 2)
    default = chaos.KINDS if args.hosts == "netns" else chaos.LOCAL_KINDS
    kinds = tuple(args.kinds.split(",")) if args.kinds else default
    unknown = set(kinds) - set(chaos.KINDS)
    if unknown:
        raise CommandError(
            f"unknown fault kinds {sorted(unknown)}; known: {','.join(chaos.KINDS)}", 2
        )
    # SIGTERM (and SIGINT, which a shell's background job ignores) end it as Ctrl-C does:
    # the run stopped, the namespaces and the small disk removed
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.default_int_handler)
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
            hosts=args.hosts,
        )
    except lab.LabError as error:
        raise CommandError(f"chaos --hosts {args.hosts}: {error}", 2) from None
    except KeyboardInterrupt:  # on stdout, with where the stopped run's files are
        print(f"flappy-dist chaos: interrupted; the run stopped, its files: {run_dir}")
        return 130
    chaos.print_report(report)
    if args.json:
        chaos.to_json(report, args.json)
    run = report["run"]
    ended = (run["exit_code"] == 0 and run["finished"]) or (run["stopped"] and run["finish_steps"])
    return 0 if report["all_survived"] and ended and not run["errors"] else 1


def add_chaos_parser(roles, name: str):
    chaos = roles.add_parser(
        name,
        help="a training run hit by seeded faults (kill -9 of each process, a stalled server, a "
        "full disk, a torn checkpoint; with --hosts netns cut, slow and partitioned links); "
        "checks what survived",
        description="Start `flappy-dist run`, then at random moments (seeded: --seed replays a "
        "failure) kill -9 the server, the learner or an actor, or stall the server, fill the "
        "server's checkpoint disk, tear its newest checkpoint before a kill -9; with --hosts "
        "netns (each process on a network namespace of its own) also cut a link, slow one to "
        "1 Mbit/s or partition the server. After each fault check that every item "
        "checkpointed before it is back unchanged, none twice, the table's counters add up, "
        "every episode's chunks follow each other, the learner did not go back past its "
        "checkpoint, and how long training took to resume. A fault whose process is not "
        "running, or whose table cannot be read first, is recorded as skipped. After the last "
        "fault the run trains on for --finish-minutes, then is stopped. Samples every "
        "process's memory each minute (with --faults 0: a soak). Exit 0 "
        "if all held.",
    )
    add_config_arguments(chaos)
    chaos.add_argument("--actors", type=positive_int, default=2, help="actors (default 2)")
    chaos.add_argument(
        "--faults", type=int, default=8, help="faults to inject (default 8; 0: a soak)"
    )
    chaos.add_argument("--seed", type=int, default=0, help="seeds the faults' order and moments")
    chaos.add_argument(
        "--hosts",
        choices=("local", "netns"),
        default="local",
        help="local: every process on 127.0.0.1; netns: each on a network namespace of its own, "
        "joined by one bridge (needs root and iproute2; all removed at the end, also on "
        "failure or Ctrl-C) (default local)",
    )
    chaos.add_argument(
        "--kinds",
        help="fault kinds, in turn in a seeded order, of server, learner, actor, stall, "
        "disk-full (needs root: a small tmpfs), torn-checkpoint, and with --hosts netns link, "
        "slow, partition (default: server,learner,actor,stall; with --hosts netns all nine)",
    )
    chaos.add_argument(
        "--min-gap-seconds", type=float, default=5.0, help="least time between faults (default 5)"
    )
    chaos.add_argument(
        "--max-gap-seconds", type=float, default=15.0, help="most time between faults (default 15)"
    )
    chaos.add_argument(
        "--stall-seconds",
        type=float,
        default=15.0,
        help="how long a stall, a cut or slow link, a partition or a full disk lasts (default 15)",
    )
    chaos.add_argument(
        "--finish-minutes",
        type=float,
        default=5.0,
        help="after the last fault, how long the run trains on (it must move on) before it is "
        "stopped, unless its budget ends it first; --minutes runs last their minutes "
        "(default 5)",
    )
    chaos.add_argument(
        "--minutes",
        type=float,
        help="end the run after this many minutes (a soak) rather than at its train steps",
    )
    chaos.add_argument("--run-dir", help="the run's directory (default runs/DATE-TIME-chaos)")
    chaos.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    return chaos
