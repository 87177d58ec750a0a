"""The flappy-dist command, run as a user runs it."""

import json
import subprocess
import sys

import pytest


def flappy_dist(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "flappy_dist", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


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
    ],
)
def test_help(args):
    result = flappy_dist(*args)
    assert result.returncode == 0 and "usage: flappy-dist" in result.stdout


def test_bench_env_help_explains_every_flag():
    out = flappy_dist("bench", "env", "--help").stdout
    for flag in ("--json", "--steps", "--vector-steps", "--num-envs", "--seed"):
        assert flag in out


def test_bench_env_json_prints_one_object_with_the_figures():
    result = flappy_dist(
        "bench", "env", "--json", "--steps", "300", "--vector-steps", "20", "--num-envs", "8"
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
    "args", [["bench", "env", "--num-envs", "0"], ["bench", "env", "--steps", "many"]]
)
def test_bad_arguments_give_a_message_not_a_traceback(args):
    result = flappy_dist(*args)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "expected a" in result.stderr


def test_bench_replay_json_prints_the_figures_of_three_processes():
    result = flappy_dist(
        "bench", "replay", "--json", "--envs", "2", "--steps", "300", "--sample-seconds", "0.5"
    )
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    for key in (
        "inserts_per_s",
        "samples_per_s",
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
    assert figures["items"] == 2 * 300 + 200 * 64  # the fill, then 200 chunks timed one by one
