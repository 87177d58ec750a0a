"""The flappy-dist command, run as a user runs it."""

import importlib
import json
import math
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest
from replay_helpers import ServerProcess, flappy_dist

from flappy_dist.cli import SHIPPED_MODEL
from flappy_dist.cli.main import EXIT_CODES


@pytest.mark.parametrize(
    "args",
    [
        ["--help"],
        ["server", "--help"],
        ["stats", "--help"],
        ["checkpoint", "--help"],
        ["bench", "--help"],
        ["bench", "env", "--help"],
        ["bench", "replay", "--help"],
        ["actor", "--help"],
        ["learner", "--help"],
        ["run", "--help"],
        ["eval", "--help"],
        ["export-model", "--help"],
        ["plot", "--help"],
        ["play", "--help"],
        ["bench", "learner", "--help"],
        ["bench", "scale", "--help"],
        ["health", "--help"],
        ["token", "--help"],
        ["certs", "--help"],
    ],
)
def test_help(args):
    result = flappy_dist(*args)
    assert result.returncode == 0 and "usage: flappy-dist" in result.stdout


def test_every_error_main_reports_names_a_class():
    """main.py names the errors it reports rather than import them (torch, grpc): a class moved
    or renamed must fail here, not turn its one-line message into a traceback."""
    for name in EXIT_CODES:
        module, _, cls = name.rpartition(".")
        assert issubclass(getattr(importlib.import_module(module), cls), Exception), name


def test_bench_env_help_explains_every_flag():
    out = flappy_dist("bench", "env", "--help").stdout
    for flag in ("--json", "--steps", "--vector-steps", "--envs", "--seed"):
        assert flag in out


def test_bench_env_json_prints_one_object_with_the_figures():
    result = flappy_dist(
        "bench", "env", "--json", "--steps", "300", "--vector-steps", "20", "--envs", "8"
    )
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)  # stdout holds the JSON object and nothing else
    for key in ("reference_steps_per_s", "single_steps_per_s", "vector_steps_per_s"):
        assert figures[key] > 0
    assert figures["num_envs"] == 8 and figures["vector_steps"] == 160
    assert figures["vector_vs_reference"] == pytest.approx(
        figures["vector_steps_per_s"] / figures["reference_steps_per_s"], rel=0.01
    )
    assert figures["single_vs_reference"] == pytest.approx(
        figures["single_steps_per_s"] / figures["reference_steps_per_s"], rel=0.01
    )
    assert "steps/s" in result.stderr  # progress goes to stderr


@pytest.mark.parametrize(
    "args",
    [
        ["bench", "env", "--envs", "0"],
        ["bench", "env", "--steps", "many"],
        ["bench", "scale", "--start-spread", "-1"],
        ["bench", "scale", "--info-every", "0"],
        ["server", "--port", "99999"],
        ["run", "--port", "-1"],
        ["eval", "--checkpoint", "paper:LIDAR_AVG_16steps", "--private-zone", "10"],
    ],
)
def test_bad_arguments_give_a_message_not_a_traceback(args):
    result = flappy_dist(*args)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "expected a" in result.stderr


@pytest.mark.parametrize(
    "command, override, message",
    [
        ("actor", "actor.private_zone=10", "actor: private_zone must be one of [None, 0, 15, 30]"),
        ("learner", "learner.batch_size=0", "learner: batch_size must be >= 1, got 0"),
        ("run", "model.reduction=mean", "reduction must be one of ['avg', 'max', 'last']"),
        ("learner", "learner.gamma=high", "learner.gamma: expected float, got 'high'"),
        ("actor", "actor.colour=red", "unknown key(s) ['colour']"),
        ("actor", "model.frames=12", "model.frames (12) must equal the stack"),
        ("server", "replay.tables=[]", "replay.tables: expected a list of tables, got []"),
        ("learner", "lerner.batch_size=64", "unknown section(s) ['lerner']"),
        ("server", "lerner.batch_size=64", "unknown section(s) ['lerner']"),
        ("server", "model.frames=99", "model.frames (99) must equal the stack"),
        ("server", "replay.tables.3.max_size=5", "replay.tables.3: expected an index below 1"),
        ("server", "replay.tables.0.max_size=0", "max_size: expected a whole number >= 1"),
        ("learner", "learner.n_step=65", "horizon must be >= 1 and at most 64, got 65"),
        ("server", "learner.n_step=0", "learner: n_step must be >= 1, got 0"),
        ("actor", "actor.exploration=eps", "exploration must be one of ['decay', 'ladder']"),
        ("learner", "learner.train_minutes=-2", "train_minutes must be > 0 or null, got -2.0"),
        ("run", "learner.advantage_learning=1", "advantage_learning must be >= 0 and < 1, got 1"),
    ],
)
def test_a_bad_config_value_is_named_at_start(command, override, message):
    result = flappy_dist(command, "--config", "configs/cpu.yaml", "--set", override, timeout=60)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert message in result.stderr


def test_a_config_is_found_by_name_from_any_folder_and_a_missing_one_is_named(tmp_path):
    found = flappy_dist(
        "learner",
        "--config",
        "cpu",
        "--server",
        "127.0.0.1:1",
        "--timeout",
        "0.5",
        "--run-dir",
        str(tmp_path / "run"),
        cwd=tmp_path,
    )
    assert found.returncode == 1 and "no replay server answered" in found.stderr
    also = flappy_dist(
        "learner",
        "--config",
        "configs/cpu.yaml",
        "--server",
        "127.0.0.1:1",
        "--timeout",
        "0.5",
        cwd=tmp_path,
    )
    assert also.returncode == 1 and "no replay server answered" in also.stderr
    for command in (["server"], ["bench", "scale"]):
        missing = flappy_dist(*command, "--config", "cpuu", cwd=tmp_path)
        assert missing.returncode == 2 and "cannot read config cpuu" in missing.stderr
        assert "cpu, gpu, paper" in missing.stderr and "Traceback" not in missing.stderr


def test_a_built_wheel_carries_the_configs_and_the_shipped_model(tmp_path):
    """Installed from a wheel (no clone beside it), ``--config cpu`` and the default model
    are found: both are package data."""
    import zipfile

    repo = pathlib.Path(__file__).resolve().parent.parent
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
        + ["-w", str(tmp_path), str(repo)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = tmp_path.glob("flappy_dist-*.whl")
    installed = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(installed)
    code = (
        "from flappy_dist import config, cli; "
        "print(config.load('cpu').model.frames, config.load('paper').model.frames, "
        "cli.SHIPPED_MODEL.exists(), config.CONFIGS)"
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    result = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=elsewhere,
        env={"PYTHONPATH": str(installed), "PATH": "/usr/bin:/bin"},
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["4", "16", "True", str(installed / "flappy_dist/configs")]


def test_a_learner_refuses_the_run_directory_of_another_run(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "learner-000200000.pt").write_bytes(b"an earlier run")
    refused = flappy_dist("learner", "--run-dir", str(tmp_path), "--server", "127.0.0.1:1")
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert "learner-000200000.pt" in refused.stderr and "--resume" in refused.stderr


def test_run_checks_its_step_budget_against_the_config_before_starting_anything(tmp_path):
    result = flappy_dist(
        "run",
        "--config",
        "configs/cpu.yaml",
        "--train-steps",
        "500",
        "--run-dir",
        str(tmp_path),
        "--port",
        "0",
    )
    assert result.returncode == 2 and "warmup_steps (1000) must be < train_steps (500)" in (
        result.stderr
    )
    assert not any(tmp_path.iterdir())  # no child was started, nothing written


def test_a_learner_and_an_actor_name_a_missing_server():
    for command in ("actor", "learner"):
        result = flappy_dist(
            command, "--server", "127.0.0.1:1", "--timeout", "1", "--config", "tests/tiny.yaml"
        )
        assert result.returncode == 1 and "Traceback" not in result.stderr
        assert "no replay server answered at 127.0.0.1:1 within 1 s" in result.stderr


def test_eval_json_with_the_papers_weights_on_both_envs():
    for extra in ([], ["--reference"]):
        result = flappy_dist(
            "eval",
            "--checkpoint",
            "paper:LIDAR_AVG_16steps_15px",
            "--episodes",
            "3",
            "--score-limit",
            "3",
            "--seed",
            "7",
            "--json",
            *extra,
        )
        assert result.returncode == 0, result.stderr
        out = json.loads(result.stdout)
        assert out["scores"] == [3, 3, 3] and out["mean_score"] == 3 and out["max_score"] == 3
        assert out["crashes"] == {
            "upper_pipe": 0,
            "lower_pipe": 0,
            "ground": 0,
            "limit": 3,
            "budget": 0,
        }
        assert out["steps"] > 3 * 3 * 30 and out["reference_env"] == bool(extra)
        assert (out["seed"], out["score_limit"]) == (7, 3)
        assert out["private_zone"] == (30 if extra else 15)  # the released env hard-codes 30


def test_a_seeded_episode_is_the_same_on_our_env_and_the_authors():
    runs = [
        json.loads(
            flappy_dist(
                "eval",
                "--checkpoint",
                "paper:LIDAR_AVG_16steps_30px",
                "--episodes",
                "1",
                "--score-limit",
                "100",
                "--seed",
                "7002",
                "--json",
                *extra,
            ).stdout
        )["per_episode"]
        for extra in ([], ["--reference"])
    ]
    # Leaving the gap, the bird rose into the bottom end of the upper pipe (the gap is 100 px:
    # its top is at y = 50): its left 15 px overlapped the pipe's last 15 px by 1 px.
    crash = {"x": 44.5, "y": 50.5}
    assert runs[0] == runs[1]
    assert runs[0] == [
        {"episode": 0, "score": 3, "steps": 139, "cause": "upper_pipe", "contact": crash}
    ]


def test_eval_counts_crashes_by_cause(tmp_path):
    import torch

    from flappy_dist.agent import MotionTransformer
    from flappy_dist.agent.weights import model_record
    from flappy_dist.config import load

    torch.manual_seed(0)
    path = tmp_path / "untrained.pt"
    torch.save(model_record(MotionTransformer(load("tests/tiny.yaml").model)), path)
    result = flappy_dist("eval", "--checkpoint", str(path), "--episodes", "8", "--json")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert len(out["scores"]) == 8 and sum(out["crashes"].values()) == 8
    assert out["crashes"]["limit"] == 0  # untrained weights crash long before 1000 pipes
    assert [e["score"] for e in out["per_episode"]] == out["scores"]


def test_export_model_writes_keras_weights_that_play_like_the_original(tmp_path):
    from flappy_dist.agent.keras import paper_weights_path

    out = tmp_path / "paper.pt"
    source = paper_weights_path("LIDAR_MAX_12steps")
    converted = flappy_dist("export-model", str(source), str(out))
    assert converted.returncode == 0, converted.stderr
    assert "T=12, reduction max, 1,080,835 parameters" in converted.stdout
    runs = [
        json.loads(
            flappy_dist(
                "eval", "--checkpoint", spec, "--episodes", "2", "--score-limit", "4", "--json"
            ).stdout
        )
        for spec in (str(out), "paper:LIDAR_MAX_12steps")
    ]
    assert runs[0]["per_episode"] == runs[1]["per_episode"]
    bad = flappy_dist("export-model", str(tmp_path / "missing.h5"), str(out))
    assert bad.returncode == 1 and "Traceback" not in bad.stderr


def test_export_model_of_several_sources_writes_an_ensemble_that_eval_plays(tmp_path):
    import torch

    from flappy_dist.agent import MotionTransformer
    from flappy_dist.agent.weights import model_record
    from flappy_dist.config import load

    paths = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        model = MotionTransformer(load("tests/tiny.yaml").model)
        with torch.no_grad():  # gaps that the frames decide: it flaps on some steps, not all
            model.advantage.weight.normal_(0.0, 1.0)
        paths.append(tmp_path / f"m{seed}.pt")
        torch.save(model_record(model), paths[-1])
    pair, twice = tmp_path / "pair.pt", tmp_path / "twice.pt"
    made = flappy_dist("export-model", *map(str, paths), str(pair))
    assert made.returncode == 0, made.stderr
    assert "an ensemble of 2 (the mean of their Q-values)" in made.stdout
    assert flappy_dist("export-model", str(paths[0]), str(paths[0]), str(twice)).returncode == 0

    def episodes(path, processes="1"):
        played = flappy_dist(
            "eval", "--checkpoint", str(path), "--episodes", "12", "--processes", processes,
            "--json",
        )  # fmt: skip
        assert played.returncode == 0, played.stderr
        return json.loads(played.stdout)["per_episode"]

    alone = episodes(paths[0])
    assert alone != episodes(paths[1])  # the two play apart
    assert episodes(twice) == alone  # the mean of one model twice is that model
    assert episodes(pair, "2") == episodes(pair)  # its members travel to each process
    drawn = flappy_dist("analyze", "--checkpoint", str(pair), "--out", str(tmp_path / "drawn"))
    assert drawn.returncode == 2 and "is an ensemble of 2 networks" in drawn.stderr
    mixed = flappy_dist("export-model", str(paths[0]), "paper:LIDAR_MAX_12steps", str(pair))
    assert mixed.returncode == 2 and "Traceback" not in mixed.stderr
    assert "these see T = [4, 12]: give models of one T" in mixed.stderr


def test_bench_learner_json_gives_bare_served_and_their_ratio():
    result = flappy_dist(
        "bench", "learner", "--configs", "tests/tiny.yaml", "--seconds", "1", "--json"
    )
    assert result.returncode == 0, result.stderr
    (figures,) = json.loads(result.stdout).values()
    assert figures["bare_updates_per_s"] > 0 and figures["served_updates_per_s"] > 0
    assert figures["ratio"] == pytest.approx(
        figures["served_updates_per_s"] / figures["bare_updates_per_s"], abs=0.002
    )
    assert set(figures["actor_env_steps_per_s"]) == {"1", "4", "16", "64"}  # tiny.yaml: 4 envs
    # What the bare speed asks of the rest, at tiny.yaml's 8 samples per insert
    items = figures["bare_updates_per_s"] * 32
    assert figures["sampled_items_per_s_needed"] == pytest.approx(items, abs=1)
    assert figures["inserts_per_s_needed"] == pytest.approx(items / 8, abs=1)
    per_actor = figures["actor_env_steps_per_s"]["4"]
    assert figures["actors_needed"] == math.ceil(figures["inserts_per_s_needed"] / per_actor)
    assert figures["device"] == "cpu"


def test_bench_replay_json_prints_the_figures_of_three_processes():
    result = flappy_dist(
        "bench", "replay", "--json", "--games", "2", "--steps", "300", "--sample-seconds", "0.5"
    )
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    for key in (
        "inserts_per_s",
        "samples_per_s",
        "rss_bytes_per_item",
        "bytes_per_item",
        "server_cpu_us_per_insert",
        "server_cpu_us_per_sample",
        "mixed_inserts_per_s",
        "mixed_samples_per_s",
        "flush_p50_us",
        "param_push_ms",
        "param_pull_ms",
    ):
        assert figures[key] > 0, key
    assert figures["items"] == 2 * 300  # the fill (200 chunks timed one by one after it)
    missing = flappy_dist(
        "bench",
        "replay",
        "--games",
        "1",
        "--steps",
        "50",
        "--sample-seconds",
        "0.2",
        "--peer",
        "reverb",
        "--peer-python",
        "/nonexistent/python",
    )
    assert missing.returncode == 1 and "Traceback" not in missing.stderr
    assert "no Reverb venv at /nonexistent/python: `make bench-peers`" in missing.stderr


@pytest.mark.parametrize(
    "workload, form", [("pong", "lz4"), ("breakout", "lz4"), ("cheetah", "raw")]
)
def test_bench_replay_workloads_store_real_frames_in_their_form(workload, form):
    """Each real env's frames through the server: sampled in their shape (the bench checks
    it), stored in the form
    that suits them and in less than (lz4) or exactly (raw) their raw bytes."""
    result = flappy_dist(
        "bench", "replay", "--workload", workload, "--json", "--games", "1", "--steps", "5000",
        "--sample-seconds", "0.3",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert figures["workload"] == workload and figures["obs_form"].startswith(f"auto: {form}")
    assert figures["samples_per_s"] > 0 and figures["inserts_per_s"] > 0
    assert figures["bytes_per_item"] <= figures["raw_bytes_per_item"]
    if form == "lz4":
        assert figures["bytes_per_item"] < figures["raw_bytes_per_item"] / 5


def bench_sequences(workload: str, games: int) -> dict:
    """The sequences bench's figures (it checks the batches' shapes and masks itself)."""
    result = flappy_dist(
        "bench", "replay", "--workload", workload, "--json", "--games", str(games),
        "--sample-seconds", "0.3",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert figures["samples_per_s"] > 0 and figures["inserts_per_s"] > 0
    return figures


def test_bench_replay_sequences_stores_each_step_once_and_samples_whole_sequences():
    """80-step sequences every 40, batches (B, 80, 64); each step is stored once, raw (a float32
    [64], an int64, a float32, a bool: 269 bytes)."""
    figures = bench_sequences("sequences", 3)
    assert figures["bytes_per_step"] == figures["raw_bytes_per_step"] == 64 * 4 + 8 + 4 + 1
    from flappy_dist.bench.sequences import episodes

    lengths = [len(e["action"]) for e in episodes(3)]  # the bench's episodes, as it made them
    assert figures["steps"] == sum(lengths)
    assert figures["sequences"] == sum(-(-n // 40) for n in lengths)  # the last ones padded


def test_bench_replay_sequences_of_pong_frames_stores_them_lz4_and_samples_whole_sequences():
    """Batches (B, 80, 84, 84); Pong's frames, lz4 row by row, take a small part of their raw
    bytes (random play: most of the screen still)."""
    figures = bench_sequences("sequences-pong", 1)
    assert figures["steps"] == 6000 and figures["raw_bytes_per_step"] == 84 * 84 + 8 + 4 + 1
    assert figures["bytes_per_step"] < figures["raw_bytes_per_step"] / 10


def test_bench_replay_all_workloads_prints_a_table_of_each():
    result = flappy_dist(
        "bench", "replay", "--workload", "all", "--games", "1", "--steps", "100",
        "--sample-seconds", "0.2",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    for name in ("flappy", "pong", "breakout", "cheetah"):
        assert f"workload {name}:" in result.stdout, result.stdout
    lines = result.stdout.splitlines()
    assert sum(line.startswith("samples_per_s ") for line in lines) == 4


def test_bench_replay_prioritized_and_tls_run_and_report_their_figures():
    result = flappy_dist(
        "bench", "replay", "--json", "--games", "1", "--steps", "200", "--sample-seconds", "0.3",
        "--sampler", "prioritized", "--tls",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    for part in ("flappy_dist", "tls_with_token"):
        assert figures[part]["priority_updates_per_s"] > 0, part
        assert figures[part]["sampler"] == "prioritized"
    assert figures["tls_vs_plaintext"]["samples_per_s"] > 0


def test_a_bench_child_that_dies_ends_the_bench_at_once_with_its_error():
    """The sampler process killed (-9) while it samples for 60 s: the bench stops within
    seconds, exit 1, saying which process ended, with no traceback."""
    bench = subprocess.Popen(
        [sys.executable, "-m", "flappy_dist", "bench", "replay", "--games", "1", "--steps",
         "200", "--sample-seconds", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        lines = []
        while "sampling ..." not in "".join(lines):
            line = bench.stderr.readline()
            assert line, "".join(lines)
            lines.append(line)
        time.sleep(1.0)  # the sampler has started
        sampler = [
            pid
            for pid in children_of(bench.pid)
            if "spawn_main" in pathlib.Path(f"/proc/{pid}/cmdline").read_text()
        ]
        assert len(sampler) == 1, sampler
        killed = time.monotonic()
        os.kill(sampler[0], signal.SIGKILL)
        _, err = bench.communicate(timeout=30)
        assert time.monotonic() - killed < 10
    finally:
        bench.kill()
        bench.wait()
    assert bench.returncode == 1, err
    assert "the sampler process ended (exit -9)" in err and "Traceback" not in err, err


def children_of(pid: int) -> list[int]:
    tasks = pathlib.Path(f"/proc/{pid}/task")
    return [int(c) for t in tasks.iterdir() for c in (t / "children").read_text().split()]


def test_bench_replay_rounds_give_each_round_and_the_median_of_every_figure():
    result = flappy_dist(
        "bench", "replay", "--json", "--games", "1", "--steps", "100", "--sample-seconds", "0.2",
        "--rounds", "3",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    rounds = figures["rounds"]
    assert len(rounds) == 3 and "round 3 of 3" in result.stderr
    for key in ("samples_per_s", "inserts_per_s", "server_cpu_us_per_sample"):
        assert figures["median"][key] == pytest.approx(sorted(r[key] for r in rounds)[1]), key
    assert "sampler" not in figures["median"]  # a word, not a figure


def test_play_writes_a_gif_of_the_episode(tmp_path):
    from PIL import Image

    out = tmp_path / "play.gif"
    result = flappy_dist(
        "play",
        "--checkpoint",
        "paper:LIDAR_AVG_16steps_15px",
        "--out",
        str(out),
        "--max-steps",
        "40",
        "--frame-skip",
        "4",
    )
    assert result.returncode == 0, result.stderr
    assert "11 frames, 40 steps" in result.stdout  # the first frame, then every 4th
    with Image.open(out) as gif:
        assert gif.n_frames == 11 and gif.size == (288, 512)


def test_plot_renders_the_curve_and_names_a_missing_one(tmp_path):
    from flappy_dist.curve import COLUMNS

    (tmp_path / "curve.csv").write_text(
        ",".join(COLUMNS) + "\n"
        "300,1000,9000,,0.0,,0,0,0.0,0,40,learner-000001000.pt\n"
        "600,2000,18000,4.5,1.5,11.2,45,10,4.5,12,26,learner-000002000.pt\n"
        "900,3000,27000,,180.5,,680,0,,231,16,learner-000003000.pt\n"  # no crash
    )
    result = flappy_dist("plot", str(tmp_path))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    missing = flappy_dist("plot", str(tmp_path / "nowhere"))
    assert missing.returncode == 1 and "no such file" in missing.stderr
    (tmp_path / "curve.csv").write_text(  # a curve of an older version
        "wall_s,train_step,env_steps,mean_score,max_score,episodes,checkpoint\n"
        "300,1000,9000,0.0,0,10,learner-000001000.pt\n"
    )
    older = flappy_dist("plot", str(tmp_path))
    assert older.returncode == 1 and "no pipes_per_crash column" in older.stderr


def test_make_play_uses_the_shipped_model_which_flies(tmp_path):
    from PIL import Image

    dry_run = subprocess.run(["make", "-n", "-s", "play"], capture_output=True, text=True)
    words = dry_run.stdout.split()
    checkpoint = words[words.index("--checkpoint") + 1]
    assert checkpoint == "flappy_dist/assets/cpu-60min.pt"
    assert SHIPPED_MODEL.resolve() == pathlib.Path(checkpoint).resolve()  # play's, eval's default
    out = tmp_path / "play.gif"
    shown = flappy_dist("play", "--checkpoint", checkpoint, "--out", str(out), "--max-steps", "40")
    assert shown.returncode == 0, shown.stderr
    with Image.open(out) as gif:
        assert gif.size == (288, 512)
    # eval's default is the same model. Trained, it passes pipes where a random policy dies
    # at step 50 (SPEC section 1): most of 20 episodes reach the limit of 10 pipes (20 here).
    played = flappy_dist(
        "eval", "--episodes", "20", "--score-limit", "10", "--seed", "77", "--json"
    )
    assert played.returncode == 0, played.stderr
    result = json.loads(played.stdout)
    assert result["crashes"]["limit"] >= 12 and result["mean_score"] >= 7


def test_a_learner_whose_config_does_not_match_the_servers_table_names_both(tmp_path):
    server = ServerProcess(tmp_path)  # stack 4
    try:
        refused = flappy_dist(
            "learner",
            "--config",
            "cpu",
            "--server",
            server.address,
            "--run-dir",
            str(tmp_path / "run"),
            "--set",
            "model.frames=8",
            "--set",
            "replay.tables.0.signature.stack=8",
        )
    finally:
        assert server.stop() == 0
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert "stacks 4 steps of 'obs', 1 ahead" in refused.stderr
    assert "this learner's config has 8 of 'obs' (model.frames 8), 8 ahead" in refused.stderr


def test_makefile_knobs_reach_their_commands_and_make_help_lists_the_targets():
    def dry(*args: str) -> str:
        root = pathlib.Path(__file__).resolve().parent.parent
        done = subprocess.run(
            ["make", "--no-print-directory", "-n", *args], cwd=root, capture_output=True, text=True
        )
        return done.stdout.replace("\\\n", " ")

    assert "actor --server 127.0.0.1:9000 --config cpu" in dry("actor", "PORT=9000")
    assert "--envs" not in dry("actor") and "--envs 4" in dry("actor", "N=4")
    assert "--port 8000" in dry("run") and "stats --server 127.0.0.1:8000" in dry("stats")
    assert "--run-dir x" in dry("run", "RUN_DIR=x") and "--actors 3" in dry("run", "ACTORS=3")
    assert "--config paper" in dry("learner", "CONFIG=paper")
    listed = subprocess.run(
        ["make", "--no-print-directory", "-s", "help"], capture_output=True, text=True
    ).stdout
    for target in ("run", "stats", "bench-replay", "tensorboard", "k8s-render", "plot"):
        assert f"\n{target} " in "\n" + listed, target


@pytest.mark.parametrize(
    "args, message",
    [
        (["export-model", str(SHIPPED_MODEL), "no-such-dir/x.pt"], "no-such-dir"),
        (["play", "--out", "no-such-dir/x.gif", "--max-steps", "5"], "does not exist"),
        (
            ["eval", "--checkpoint", "configs/cpu.yaml", "--episodes", "1"],
            "not a flappy-dist model",
        ),
    ],
)
def test_a_wrong_path_is_a_message_not_a_traceback(args, message):
    result = flappy_dist(*args, timeout=120)
    assert result.returncode in (1, 2) and "Traceback" not in result.stderr
    assert message in result.stderr and "weights_only" not in result.stderr


def test_eval_takes_a_run_directory_and_plays_its_best_checkpoint(tmp_path):
    """best.pt (an untrained tiny model) is played, not the newest checkpoint (the shipped
    model); without best.pt, the newest checkpoint is."""
    import torch

    from flappy_dist.agent.model import MotionTransformer
    from flappy_dist.agent.weights import to_bytes
    from flappy_dist.config import load

    torch.manual_seed(0)
    untrained = to_bytes(MotionTransformer(load("tests/tiny.yaml").model))
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "learner-00000001.pt").write_bytes(SHIPPED_MODEL.read_bytes())
    (tmp_path / "best.pt").write_bytes(untrained)
    (tmp_path / "untrained.pt").write_bytes(untrained)

    def played(checkpoint):
        args = ["--checkpoint", str(checkpoint), "--episodes", "2", "--score-limit", "50"]
        shown = flappy_dist("eval", *args, "--json")
        assert shown.returncode == 0, shown.stderr
        result = json.loads(shown.stdout)
        return result["scores"], result["steps"]

    best = played(tmp_path)
    assert best == played(tmp_path / "untrained.pt")
    (tmp_path / "best.pt").unlink()
    assert played(tmp_path) == played(SHIPPED_MODEL) != best


@pytest.mark.parametrize(
    "crashes, low, high",  # Garwood's exact 95 % interval of a Poisson mean
    [(0, 0.0, 3.689), (1, 0.02532, 5.572), (10, 4.795, 18.39), (150, 126.9, 176.0)],
)
def test_pipes_per_crash_and_its_interval_from_the_count_of_crashes(crashes, low, high):
    from flappy_dist.analysis.evaluate import pipes_per_crash

    ratio, lo, hi = pipes_per_crash(1000, crashes)
    assert ratio == (None if crashes == 0 else 1000 / crashes)
    assert lo == pytest.approx(1000 / high, rel=2e-3)
    assert (hi is None) if crashes == 0 else hi == pytest.approx(1000 / low, rel=2e-3)


def test_pipes_per_crash_past_the_exact_range_stays_close_to_it():
    from flappy_dist.analysis.evaluate import _poisson_interval

    low, high = _poisson_interval(201)  # the square-root normal interval
    assert low == pytest.approx(174.2, rel=5e-3) and high == pytest.approx(230.7, rel=5e-3)


def test_eval_on_a_step_budget_counts_every_pipe_and_crash(tmp_path):
    import torch

    from flappy_dist.config import load
    from flappy_dist.learner import Learner

    # an untrained network: it crashes every ~50 steps, so the budget sees many crashes
    checkpoint = str(Learner(load("tests/tiny.yaml"), torch.device("cpu")).save(tmp_path))
    args = ["eval", "--checkpoint", checkpoint, "--steps", "3000", "--envs", "8", "--seed", "5"]
    result = flappy_dist(*args, "--json")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    records = out["per_episode"]
    assert out["steps"] == sum(r["steps"] for r in records) == 3000  # 375 steps of 8 envs
    assert [r["episode"] for r in records] == list(range(len(records)))  # 0, 1, 2, ... in order
    cut = [r for r in records if r["cause"] == "budget"]
    assert len(cut) == 8  # the envs playing when the budget ran out
    assert out["pipes"] == sum(r["score"] for r in records)
    crashes = sum(r["cause"] in ("upper_pipe", "lower_pipe", "ground") for r in records)
    assert out["crashes_total"] == crashes and out["pipes_per_crash"] == out["pipes"] / crashes
    assert out["scores"] == [r["score"] for r in records if r["cause"] != "budget"]
    assert (out["step_budget"], out["total_episodes"]) == (3000, None)
    assert crashes > 20
    # stderr is a pipe, not a terminal: progress as whole lines for a log, the last at the end
    assert "3,000 steps" in result.stderr and "steps/s" in result.stderr, result.stderr
    text = flappy_dist(*args)
    assert f"pipes per crash: {out['pipes_per_crash']:,.1f} (95 %:" in text.stdout


def test_eval_on_a_step_budget_stops_early_at_its_crashes(tmp_path):
    import torch

    from flappy_dist.config import load
    from flappy_dist.learner import Learner

    checkpoint = str(Learner(load("tests/tiny.yaml"), torch.device("cpu")).save(tmp_path))
    args = ["eval", "--checkpoint", checkpoint, "--steps", "20000", "--envs", "8", "--json"]
    result = flappy_dist(*args, "--crashes", "6")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    records = out["per_episode"]
    # stopped at the step where the 6th crash came: up to 7 more envs crash in that same step
    assert 6 <= out["crashes_total"] <= 13 and out["crash_budget"] == 6
    assert out["steps"] == sum(r["steps"] for r in records) < 2000  # an untrained bird
    assert sum(r["cause"] == "budget" for r in records) == 8  # the envs then playing
    # the log's last progress line: the crashes against their budget, which ended it
    last = result.stderr.strip().splitlines()[-1]
    assert f"{out['crashes_total']} crashes of 6" in last and "0 s left" in last, result.stderr
    # the same games as the full budget's, cut short: its first episodes end alike
    full = json.loads(flappy_dist(*args).stdout)["per_episode"]
    done = [r for r in records if r["cause"] != "budget"]
    assert done == [r for r in full if r["episode"] in {d["episode"] for d in done}]
    wrong = flappy_dist("eval", "--checkpoint", checkpoint, "--crashes", "6")
    assert wrong.returncode == 2 and "give --steps too" in wrong.stderr, wrong.stderr
