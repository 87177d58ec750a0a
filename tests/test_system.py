"""The whole system in real processes: a replay server, two actors and a learner, over gRPC."""

import csv
import json
import re
import signal
import subprocess
import sys
import time

from replay_helpers import free_port, wait_until

from flappy_dist.curve import COLUMNS
from flappy_dist.learner import load_checkpoint, newest_checkpoint
from flappy_dist.replay.client import ReplayClient
from flappy_dist.selection import FINAL_CRASHES

CONFIG = "tests/tiny.yaml"  # spi 8, min_size 100, error_buffer 400; batches of 32


def start(tmp_path, name, *args):
    log = open(tmp_path / f"{name}.log", "w")  # noqa: SIM115 (the process keeps it)
    return subprocess.Popen(
        [sys.executable, "-m", "flappy_dist", *args], stdout=log, stderr=subprocess.STDOUT
    )


def log_of(tmp_path, name) -> str:
    return (tmp_path / f"{name}.log").read_text()


def train_step(client) -> int:
    return int(client.server_info().params.metadata.get("train_step", "0"))


def test_actors_and_a_learner_train_through_a_real_server(tmp_path):
    port = free_port()
    address = f"127.0.0.1:{port}"
    run_dir = tmp_path / "run"
    server = start(tmp_path, "server", "server", "--config", CONFIG, "--port", str(port))
    actors = []
    try:
        with ReplayClient(address, timeout=30) as client:
            actors = [
                start(
                    tmp_path,
                    f"actor-{i}",
                    "actor",
                    "--server",
                    address,
                    "--config",
                    CONFIG,
                    "--seed",
                    str(100 * i),
                    "--set",
                    "actor.exploration=ladder",  # 8 rungs: 7 from 0.5 to 0.01, one greedy
                    "--fleet",
                    f"{i}/2",
                )
                for i in range(2)
            ]
            learn = [
                "learner",
                "--server",
                address,
                "--config",
                CONFIG,
                "--run-dir",
                str(run_dir),
            ]
            # a budget no machine ends before the SIGTERM below
            learner = start(tmp_path, "learner", *learn, "--set", "learner.train_steps=1000000")
            assert wait_until(lambda: train_step(client) >= 100, timeout=120), log_of(
                tmp_path, "learner"
            )

            def fleet():
                return sorted((a.envs, a.streams) for a in client.server_info().actors)

            assert wait_until(lambda: fleet() == [(4, 1), (4, 1)], timeout=10), fleet()
            assert client.server_info().writers == 2  # two actors of 4 envs: a stream each
            learner.send_signal(signal.SIGTERM)  # stopped mid-run: a checkpoint, actors go on
            assert learner.wait(60) == 0, log_of(tmp_path, "learner")
            stopped_at = load_checkpoint(newest_checkpoint(run_dir / "checkpoints"))["step"]
            assert stopped_at >= 100
            version = client.server_info().params.version
            assert all(actor.poll() is None for actor in actors)

            budget = stopped_at + 200
            learner = start(
                tmp_path,
                "learner-resumed",
                *learn,
                "--set",
                f"learner.train_steps={budget}",
                "--resume",
            )
            assert learner.wait(180) == 0, log_of(tmp_path, "learner-resumed")
            assert f"at step {stopped_at:,}" in log_of(tmp_path, "learner-resumed")
            final = load_checkpoint(newest_checkpoint(run_dir / "checkpoints"))
            assert final["step"] == budget
            # The learner's last publication says stop: the actors finish by themselves.
            for i, actor in enumerate(actors):
                assert actor.wait(60) == 0, log_of(tmp_path, f"actor-{i}")

            info = client.server_info()
            assert info.params.version > version and info.params.metadata["stop"] == "1"
            (table,) = info.tables
            # The limiter's bounds held throughout: min_diff <= inserts * spi - samples <= max_diff.
            balance = table.inserts * table.samples_per_insert - table.samples
            assert table.min_diff <= balance <= table.max_diff, (table.inserts, table.samples)
            assert table.samples >= budget * 32  # every update drew a batch of 32
            episodes = info.episodes
            assert episodes.reported > 10 and episodes.actors == 2
            played_with = {e.param_version for e in episodes.recent}
            assert len(played_with - {0}) >= 2  # the actors took newer and newer weights
            assert {e.cause for e in episodes.recent} <= {"upper_pipe", "lower_pipe", "ground"}
            # Each env kept its rung: actor 0 the even rungs, actor 1 the odd ones.
            rungs = [0.5 * 0.02 ** (k / 6) for k in range(7)] + [0.0]
            for i, mine in enumerate((rungs[0::2], rungs[1::2])):
                first = log_of(tmp_path, f"actor-{i}").splitlines()[0]  # "actor HOST:PID: ..."
                name = first.removeprefix("actor ").split(": ")[0]
                played = {e.exploration for e in episodes.recent if e.actor == name}
                assert played and all(min(abs(t - r) for r in mine) < 1e-9 for t in played)
            assert {round(r.exploration, 6) for r in episodes.rungs} <= {round(r, 6) for r in rungs}
            assert (run_dir / "tensorboard").is_dir()
            # The checkpoint plays: eval takes it as it is.
            evaluated = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "flappy_dist",
                    "eval",
                    "--checkpoint",
                    str(newest_checkpoint(run_dir / "checkpoints")),
                    "--episodes",
                    "2",
                    "--score-limit",
                    "3",
                    "--json",
                ],
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert evaluated.returncode == 0, evaluated.stderr
            assert len(json.loads(evaluated.stdout)["scores"]) == 2
    finally:
        for actor in actors:
            if actor.poll() is None:
                actor.kill()
        server.send_signal(signal.SIGTERM)
        assert server.wait(30) == 0


def test_an_actor_says_what_holds_it_back_and_stops_at_sigterm_whatever_it_waits_for(tmp_path):
    """Held by the rate limiter it says so; with its server gone it says that (its writer
    reconnects for actor.reconnect_timeout_s); SIGTERM ends it at once. (Riding out a server
    restart: the chaos suite, tests/test_faults.py.)"""
    port = free_port()
    address = f"127.0.0.1:{port}"
    server = start(tmp_path, "server", "server", "--config", CONFIG, "--port", str(port))
    actor = start(tmp_path, "actor", "actor", "--server", address, "--config", CONFIG)
    try:
        with ReplayClient(address, timeout=30) as client:
            # No learner: the limiter lets 150 items in (8 x 150 = max_diff 1200), then holds.
            assert wait_until(lambda: client.server_info().tables[0].size == 150, timeout=60)
        held = "waiting for the table's rate limiter for"  # said every 5 s, not silent
        assert wait_until(lambda: held in log_of(tmp_path, "actor"), timeout=30)
        server.send_signal(signal.SIGKILL)
        server.wait(10)
        lost = "waiting for the lost server for"
        assert wait_until(lambda: lost in log_of(tmp_path, "actor"), timeout=30)
        actor.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        assert wait_until(lambda: "stopped after" in log_of(tmp_path, "actor"), timeout=30)
        # Its writer cancelled mid-reconnect, it stops at once; the interpreter's exit after
        # its last line is bounded apart (6.6 s once under CI's load, 0.4-2 s here).
        assert time.monotonic() - signalled < 3, log_of(tmp_path, "actor")
        assert actor.wait(30) == 0, log_of(tmp_path, "actor")
    finally:
        for process in (actor, server):
            if process.poll() is None:
                process.kill()


def test_an_actor_and_a_learner_give_up_on_a_lost_server_after_their_timeout(tmp_path):
    """reconnect_timeout_s: past it each says which server it lost and exits 1 (the learner
    with a checkpoint)."""
    port = free_port()
    address = f"127.0.0.1:{port}"
    server = start(tmp_path, "server", "server", "--config", CONFIG, "--port", str(port))
    common = ["--server", address, "--config", CONFIG]
    learner = start(
        tmp_path,
        "learner",
        "learner",
        *common,
        "--run-dir",
        str(tmp_path / "run"),
        "--set",
        "learner.reconnect_timeout_s=3",
        "--set",
        "learner.train_steps=1000000",
        "--set",  # checkpoints by time only: the first 10 s after the first batch
        "learner.checkpoint_every_updates=1000000",
    )
    # Two actors without --seed, each its own; the writer's timeout also bounds a wait for the
    # rate limiter: 20 s, for a learner that takes its time to start.
    actors = [
        start(tmp_path, f"actor-{i}", "actor", *common, "--set", "actor.reconnect_timeout_s=20")
        for i in range(2)
    ]
    try:
        with ReplayClient(address, timeout=30) as client:
            assert wait_until(lambda: train_step(client) >= 100, timeout=120), log_of(
                tmp_path, "learner"
            )
        checkpoints = tmp_path / "run" / "checkpoints"
        by_time = wait_until(lambda: list(checkpoints.glob("learner-*.pt")), timeout=30)
        assert by_time, log_of(tmp_path, "learner")
        server.send_signal(signal.SIGKILL)
        server.wait(10)
        lost_at = time.monotonic()
        actor_gave_up = f"lost replay server {address} and could not reconnect within 20 s"
        gave_up = {"actor-0": actor_gave_up, "actor-1": actor_gave_up}
        gave_up["learner"] = f"replay server {address} has been away for 3 s"
        for name, process in zip(gave_up, [*actors, learner], strict=True):
            assert process.wait(60) == 1, log_of(tmp_path, name)
            assert time.monotonic() - lost_at < 45
            said = log_of(tmp_path, name)
            assert gave_up[name] in said and "Traceback" not in said, said
        assert "before giving up" in log_of(tmp_path, "learner")
        seeds = {re.search(r"envs, seed (\d+),", log_of(tmp_path, f"actor-{i}"))[1] for i in (0, 1)}
        assert len(seeds) == 2  # drawn by each actor: other games
        assert list((tmp_path / "run" / "checkpoints").glob("learner-*.pt"))
    finally:
        for process in (*actors, learner, server):
            if process.poll() is None:
                process.kill()


def run_argv(run_dir, *args) -> list[str]:
    return [
        sys.executable,
        "-m",
        "flappy_dist",
        "run",
        "--config",
        CONFIG,
        "--run-dir",
        str(run_dir),
        "--port",
        "0",  # never 8000 in tests
        *args,
    ]


def run_command(tmp_path, *args, timeout=240):
    return subprocess.run(
        run_argv(tmp_path / "run", *args), capture_output=True, text=True, timeout=timeout
    )


def test_run_trains_to_its_step_budget_evaluates_and_stops_every_child(tmp_path):
    done = run_command(
        tmp_path,
        "--actors",
        "2",
        "--train-steps",
        "600",
        "--eval-every-minutes",
        "0.05",
        "--eval-steps",
        "400",
        "--final-eval-steps",
        "2000",
    )
    assert done.returncode == 0, done.stdout + done.stderr
    run = tmp_path / "run"
    assert "exit codes" not in done.stdout  # every child exited 0
    assert sorted(p.name for p in (run / "logs").iterdir()) == [
        "actor-0.log",
        "actor-1.log",
        "learner.log",
        "run.log",
        "server.log",
    ]
    assert "finished at step 600" in (run / "logs" / "learner.log").read_text()
    assert load_checkpoint(newest_checkpoint(run / "checkpoints"))["step"] == 600
    assert any((run / "tensorboard").iterdir())
    rows = (run / "curve.csv").read_text().splitlines()
    assert rows[0] == ",".join(COLUMNS)
    assert len(rows) >= 2 and (run / "best.pt").is_file()
    assert rows[-1].endswith(",learner-000000600.pt")  # the last checkpoint is evaluated too
    assert not (run / "evaluating.pt").exists()
    # the final selection: the last checkpoint and the in-run evaluations' best play again,
    # and the winner is best.pt
    final = list(csv.DictReader(open(run / "final.csv")))
    assert len(final) >= 2 and final[-1]["checkpoint"] == "learner-000000600.pt"
    (chosen,) = [r for r in final if r["chosen"] == "1"]
    assert load_checkpoint(run / "best.pt")["step"] == int(chosen["train_step"])
    # each played its budget, or stopped at the crashes that rank it
    assert all(int(r["steps"]) >= 2000 or int(r["crashes"]) >= FINAL_CRASHES for r in final)
    assert f"best.pt: {chosen['checkpoint']}" in (run / "logs" / "run.log").read_text()
    # stopped in its final selection (no final.csv yet): --resume does the selection alone
    (run / "final.csv").unlink()
    learner_log = (run / "logs" / "learner.log").read_text()
    resumed = subprocess.run(
        [sys.executable, "-m", "flappy_dist", "run", "--resume", str(run), "--port", "0"]
        + ["--final-eval-steps", "2000"],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "the final selection did not" in resumed.stdout
    assert (run / "logs" / "learner.log").read_text() == learner_log  # no learner started
    again = list(csv.DictReader(open(run / "final.csv")))
    assert [r["checkpoint"] for r in again] == [r["checkpoint"] for r in final]
    # finished and chosen: --resume starts nothing and says how to train on
    finished = subprocess.run(
        [sys.executable, "-m", "flappy_dist", "run", "--resume", str(run), "--port", "0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert finished.returncode == 0, finished.stdout + finished.stderr
    assert "nothing to continue; give a longer --minutes or --train-steps" in finished.stdout
    assert (run / "logs" / "learner.log").read_text() == learner_log
    assert list(csv.DictReader(open(run / "final.csv"))) == again


def test_run_trains_for_its_minutes_then_resumes_to_a_longer_budget(tmp_path):
    # Far more updates than 18 s allow: the minutes are the budget, whatever the steps.
    done = run_command(
        tmp_path,
        "--minutes",
        "0.3",
        "--eval-every-minutes",
        "0",
        "--set",
        "learner.train_steps=100000",  # --minutes replaces the step budget
        "--set",
        "replay.tables.0.max_size=12345",  # a list item's value; it reaches the server too
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "run stopped" not in done.stdout  # the learner finished: nothing cut it short
    assert "experience (max_size 12345)" in (tmp_path / "run" / "logs" / "server.log").read_text()
    kept = (tmp_path / "run" / "config.yaml").read_text()  # the run's config, as resolved
    assert "max_size: 12345" in kept and "train_minutes: 0.3" in kept
    assert "train_steps: null" in kept
    again = run_command(tmp_path, "--minutes", "0.1")  # the directory belongs to that run
    assert again.returncode == 2 and "holds an earlier run" in again.stderr
    assert "Traceback" not in again.stderr
    logs = tmp_path / "run" / "logs"
    learner_log = (logs / "learner.log").read_text()
    assert "finished at step" in learner_log and "after 0.3 minutes of training" in learner_log
    state = load_checkpoint(newest_checkpoint(tmp_path / "run" / "checkpoints"))
    stopped_at = state["step"]
    assert 18.0 <= state["trained_s"] < 20.0  # its last update ends the 18 s
    assert "the learner asked to stop" in (logs / "actor-0.log").read_text()
    assert "checkpoint written to" in (logs / "server.log").read_text()  # at its SIGTERM
    # the whole run goes on: the server's table from its checkpoint, the learner from its own,
    # to a budget of 0.5 minutes of training in all
    resumed = subprocess.run(
        [sys.executable, "-m", "flappy_dist", "run", "--resume", str(tmp_path / "run")]
        + ["--port", "0", "--minutes", "0.5", "--eval-every-minutes", "0"],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert (
        f"resumed from {newest_checkpoint(tmp_path / 'run' / 'checkpoints').parent}"
        in (logs / "learner.log").read_text()
    )
    assert f"at step {stopped_at:,}" in (logs / "learner.log").read_text()
    assert "after 0.5 minutes of training" in (logs / "learner.log").read_text()
    assert (
        30.0
        <= load_checkpoint(newest_checkpoint(tmp_path / "run" / "checkpoints"))["trained_s"]
        < 32.0
    )
    assert "restored checkpoint" in (logs / "server.log").read_text()
    assert "max_size: 12345" in (tmp_path / "run" / "config.yaml").read_text()  # its config


def test_ctrl_c_stops_a_run_in_order_with_a_checkpoint(tmp_path):
    run = tmp_path / "run"
    launcher = subprocess.Popen(
        run_argv(run, "--eval-every-minutes", "0", "--set", "learner.train_steps=100000"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    learner_log = run / "logs" / "learner.log"
    assert wait_until(
        lambda: learner_log.exists() and "step 10 (" in learner_log.read_text(), timeout=120
    )
    launcher.send_signal(signal.SIGINT)  # what Ctrl-C sends (the children are not in its group)
    out, _ = launcher.communicate(timeout=120)
    assert launcher.returncode == 0, out
    assert "run stopped: interrupted" in out and "exit codes" not in out
    assert "stopped at step" in learner_log.read_text()
    assert newest_checkpoint(run / "checkpoints") is not None


def test_an_in_run_evaluation_of_a_weak_bird_ends_and_is_recorded(tmp_path):
    """A weak bird plays hundreds of episodes in its step budget: its eval's JSON (every
    record) is far larger than a pipe's buffer, and must not block the eval child."""
    import torch

    from flappy_dist.config import load
    from flappy_dist.curve import Curve
    from flappy_dist.learner import Learner

    Learner(load(CONFIG), torch.device("cpu")).save(tmp_path / "checkpoints")  # untrained
    lines = []
    curve = Curve(tmp_path, every_s=0.0, steps=20_000, log=lines.append)
    curve.poll(env_steps=123)  # starts the evaluation

    def recorded() -> bool:
        curve.poll(env_steps=123)
        return curve._running is None

    assert wait_until(recorded, timeout=120), "the evaluation did not end"
    curve.close()
    (row,) = list(csv.DictReader(open(tmp_path / "curve.csv")))
    assert int(row["crashes"]) > 300 and int(row["episodes"]) > 300, row
    assert row["env_steps"] == "123" and (tmp_path / "best.pt").is_file()
    assert not (tmp_path / "evaluating.json").exists() and "pipes per crash" in lines[-1]


def test_a_run_with_a_crash_table_and_a_weight_average_trains_and_chooses_among_them(tmp_path):
    """learner.crashes: the actors write the steps before each crash into a table of their own
    (made from the learner's: none declared), the learner draws a quarter of each batch from
    it; learner.average_from: the final selection plays the weight average too."""
    from flappy_dist.replay.server import checkpoint

    crashes = "learner.crashes={table: crashes, share: 0.25, steps: 16, max_size: 2000}"
    run = tmp_path / "run"
    argv = run_argv(run, "--train-steps", "300", "--final-eval-steps", "2000")
    argv += ["--set", crashes, "--set", "learner.average_from=0.5"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout + done.stderr
    learner_log = (run / "logs" / "learner.log").read_text()
    assert "finished at step 300" in learner_log
    newest = sorted((run / "replay").glob("*.fdckpt"))[-1]
    tables = {s["name"]: s for s in checkpoint.read(newest)[0]}
    episodes = tables["crashes"]["episodes"]  # one a crash
    # each crash's last 16 transitions (and the 3 frames before, and the last observation)
    assert len(episodes) >= 5 and all(e["next_step"] <= 16 + 3 + 1 for e in episodes)
    assert len(episodes) <= tables["crashes"]["items"][0].size <= 16 * len(episodes)
    # (the learner finished: its sampler drew each batch from both tables)
    final = list(csv.DictReader(open(run / "final.csv")))
    assert final[-1]["checkpoint"] == "average-000000300.pt"
    assert load_checkpoint(run / "best.pt")["step"] in {int(r["train_step"]) for r in final}
