"""flappy-dist analyze and the evaluation it reads: the figures' numbers, crash contacts, shards."""

import copy
import dataclasses
import json
import math
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from replay_helpers import flappy_dist, running
from torch.nn import functional as F

from flappy_dist.agent import MotionTransformer, load_model
from flappy_dist.analysis.analyze import embedding_similarity, gap_moments, record_episode
from flappy_dist.analysis.compare import CRASH_WINDOW, compare
from flappy_dist.analysis.eval_figures import EvalFileError, load_series
from flappy_dist.analysis.evaluate import ALL_EPISODES, CRASHES, play_episodes, q_values
from flappy_dist.config import load
from flappy_dist.env.constants import LIDAR_ORIGIN_X, PIPE_WIDTH, PLAYER_X
from flappy_dist.env.game import FlappyBirdGame

PNG = b"\x89PNG\r\n\x1a\n"


def tiny_model(layers: int = 1) -> MotionTransformer:
    torch.manual_seed(0)
    config = dataclasses.replace(load("tests/tiny.yaml").model, num_layers=layers)
    return MotionTransformer(config).eval()


def test_similarity_of_embeddings_set_by_hand():
    model = tiny_model()  # 4 timesteps of 16 dims
    position = torch.zeros(1, 4, 16)
    position[0, 0, 0] = 2.0  # e0 = 2 x
    position[0, 1, :2] = 1.0  # e1 = x + y
    position[0, 2, 1] = 0.5  # e2 = y / 2
    position[0, 3, 0] = -3.0  # e3 = -3 x
    model.position.data = position
    r = 1 / math.sqrt(2)
    expected = [[1, r, 0, -1], [r, 1, r, -r], [0, r, 1, 0], [-1, -r, 0, 1]]
    np.testing.assert_allclose(embedding_similarity(model), expected, atol=1e-12)


def reference_attention(model: MotionTransformer, frames: torch.Tensor) -> list[torch.Tensor]:
    """Each layer's attention weights from the parameters, by the equations of SPEC section 2."""
    p = {name: value.detach() for name, value in model.state_dict().items()}
    heads, dim = model.config.num_heads, model.config.head_dim
    x = frames @ p["embed.weight"].T + p["embed.bias"] + p["position"]
    weights = []
    for i in range(model.config.num_layers):

        def layer(name, h, i=i):
            return h @ p[f"blocks.{i}.{name}.weight"].T + p[f"blocks.{i}.{name}.bias"]

        def norm(name, h, i=i):
            mean, var = h.mean(-1, keepdim=True), h.var(-1, unbiased=False, keepdim=True)
            scale, shift = p[f"blocks.{i}.{name}.weight"], p[f"blocks.{i}.{name}.bias"]
            return (h - mean) / torch.sqrt(var + 1e-6) * scale + shift

        h = norm("attention_norm", x)
        q, k, v = (
            layer(n, h).unflatten(-1, (heads, dim)).transpose(1, 2)
            for n in ("query", "key", "value")
        )
        w = torch.exp(q @ k.transpose(-1, -2) / math.sqrt(dim))
        w = w / w.sum(-1, keepdim=True)
        weights.append(w)
        x = x + layer("attention_output", (w @ v).transpose(1, 2).flatten(2))
        x = x + layer("mlp_out", F.gelu(layer("mlp_in", norm("mlp_norm", x))))
    return weights


@pytest.mark.parametrize("layers", [1, 2])
def test_attention_weights_equal_a_reference_computation(layers):
    model = tiny_model(layers)
    for parameter in model.parameters():  # weights large enough that attention is not uniform
        parameter.data.normal_(0, 0.5)
    frames = torch.rand(3, model.config.frames, 180)
    attention: list = []
    with torch.no_grad():
        q = model(frames, attention)
        assert torch.equal(q, model(frames))  # asking for the weights does not change Q
    expected = reference_attention(model, frames)
    assert [a.shape for a in attention] == [(3, 2, 4, 4)] * layers
    for got, want in zip(attention, expected, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
        assert got.std() > 0.05  # far from uniform: the test can tell a wrong computation
    torch.testing.assert_close(attention[0].sum(-1), torch.ones(3, 2, 4))


@pytest.mark.parametrize("spec", ["paper:LIDAR_AVG_16steps_15px", "cpu-60min", "tiny"])
def test_a_rows_q_values_are_the_same_bits_in_any_batch(spec, one_torch_thread):
    if spec == "tiny":
        model = tiny_model()
    else:
        model = load_model(spec if ":" in spec else f"flappy_dist/assets/{spec}.pt")
    frames = np.random.default_rng(0).random((70, model.config.frames, 180), dtype=np.float32)
    batch = q_values(model, frames)
    for rows in (slice(0, 1), slice(5, 7), slice(10, 43), slice(1, 70)):
        assert np.array_equal(q_values(model, frames[rows]), batch[rows]), rows


def test_a_crash_contact_is_the_middle_of_the_overlap_relative_to_the_gap():
    game = FlappyBirdGame(1, None, None)
    game.pipe_x[0] = [40.0, 200.0, 350.0]
    game.lower_y[0] = [200, 250, 250]  # the gap of the first pipe: y 100 to 200
    game.upper_y[0] = game.lower_y[0] - 100 - 320
    game.player_y[0] = 95.7  # the bird's rectangle: x 57 to 91, y 95 to 119
    assert game.crashes()[0] == 1  # the upper pipe's bottom end, at y 100
    # overlap x 57..91 (the pipe spans 40..92), y 95..100: centre (74, 97.5); gap centre 150
    assert game.contact(0, 1) == {"x": 74 - 40, "y": 150 - 97.5}
    game.player_y[0] = 180.2  # bird y 180 to 204: into the lower pipe, whose top is y 200
    assert game.crashes()[0] == 2
    assert game.contact(0, 2) == {"x": 34.0, "y": 150 - 202.0}
    game.player_y[0] = 381.0  # the ground (y 404.48): the bird's bottom centre
    assert game.crashes()[0] == 3
    assert game.contact(0, 3) == {"x": 57 + 17 - 40, "y": 150 - 405.0}


def test_the_still_moments_are_when_the_bird_enters_crosses_and_leaves_the_gap():
    model = load_model("paper:LIDAR_AVG_16steps_15px")
    episode = record_episode(model, seed=0, steps=120)
    moments = gap_moments(episode, model.config.frames)

    def pipe(step):  # left edge of the pipe scored at moments["in"], at that step
        xs = episode.pipe_x[moments["in"]]
        left = xs[np.argmax(xs + PIPE_WIDTH > PLAYER_X)]
        return left + 4 * (moments["in"] - step)

    assert episode.scores[moments["in"]] == episode.scores[moments["in"] - 1] + 1
    assert moments["in"] >= model.config.frames  # the memory holds no padding by then
    assert pipe(moments["entering"]) <= LIDAR_ORIGIN_X < pipe(moments["entering"] - 1)
    leaving = moments["leaving"]
    assert pipe(leaving) + PIPE_WIDTH < PLAYER_X <= pipe(leaving - 1) + PIPE_WIDTH
    assert episode.attention.shape == (len(episode.actions), 2, 6, 16, 16)


def test_sharded_and_parallel_evaluations_equal_one_process(tmp_path):
    # seed 33: the model shipped on 2026-12-17 (kept in tests/data: the shipped one now rarely
    # crashes within 25 pipes) crashes in episodes 1, 8, 9 and 10 and plays the rest to 25
    # (shard 1/8, played on the authors' env too, holds episodes 1 and 9)
    common = ("eval", "--checkpoint", "tests/data/cpu-60min-2026-12-17.pt", "--episodes", "16")
    common += ("--score-limit", "25", "--seed", "33", "--json")
    runs = {}
    for name, extra in {"one": [], "reference": ["--reference", "--shard", "1/8"]}.items():
        result = flappy_dist(*common, *extra)
        assert result.returncode == 0, result.stderr
        runs[name] = json.loads(result.stdout)
    records = runs["one"]["per_episode"]
    assert [r["episode"] for r in records] == list(range(16))
    assert {r["cause"] for r in records} >= {"upper_pipe", "limit"}  # crashes and full games
    assert runs["reference"]["per_episode"] == records[1::8]  # the authors' env: the same games

    files = [str(tmp_path / f"shard-{k}.json") for k in range(3)]
    for k, path in enumerate(files):  # the first in 2 processes of 5 episodes side by side
        spread = ["--processes", "2", "--envs", "5"] if k == 0 else []
        shard = flappy_dist(*common, "--shard", f"{k}/3", "--out", path, *spread)
        assert shard.returncode == 0, shard.stderr
    merged = flappy_dist("analyze", "--eval", *files, "--out", str(tmp_path / "figures"))
    assert merged.returncode == 0, merged.stderr
    assert "(3 shards): 16 episodes" in merged.stdout  # shards of 6, 5 and 5
    (series,) = json.loads((tmp_path / "figures" / "eval-merged.json").read_text())
    assert series["per_episode"] == records
    assert series["scores"] == runs["one"]["scores"]

    lines = tmp_path / "shards.jsonl"  # as `kubectl logs` of the eval Job's pods gives them
    lines.write_text("".join(open(path).read() for path in reversed(files)))
    (series,) = load_series([str(lines)])
    assert series.records == records and series.shards == ["2/3", "1/3", "0/3"]
    with pytest.raises(EvalFileError, match="missing episodes 2, 5, 8, 11, 14$"):
        load_series(files[:2])
    with pytest.raises(EvalFileError, match="given twice episodes 1, 4, 7, 10, 13$"):
        load_series([*files, files[1]])

    # shards of two splits: 1/6 and 4/6 hold 1/3's episodes (1, 7, 13 and 4, 10)
    sixths = [str(tmp_path / f"sixth-{k}.json") for k in (1, 4)]
    for k, path in zip((1, 4), sixths, strict=True):
        shard = flappy_dist(*common, "--shard", f"{k}/6", "--out", path)
        assert shard.returncode == 0, shard.stderr
    (series,) = load_series([files[0], *sixths, files[2]])
    assert series.records == records and series.shards == ["0/3", "1/6", "4/6", "2/3"]
    with pytest.raises(
        EvalFileError, match="missing episodes 4, 10; given twice episodes 1, 7, 13$"
    ):
        load_series([files[0], sixths[0], files[2], sixths[0]])


def test_compare_rates_the_players_own_steps_and_the_last_ones_before_its_crashes():
    torch.manual_seed(0)
    player = MotionTransformer(load("tests/tiny.yaml").model)  # untrained: it crashes soon
    swapped = copy.deepcopy(player)  # the advantages negated: the other action, every step
    swapped.advantage.weight.data.neg_()
    swapped.advantage.bias.data.neg_()
    result = compare({"player": player, "swapped": swapped}, steps=1600, seed=40)

    records = play_episodes(player, range(ALL_EPISODES), None, 40, envs=16, steps=1600)
    crashed = [r for r in records if r["cause"] in CRASHES]
    assert result["steps"] == sum(r["steps"] for r in records)  # each step's stack, rated once
    assert result["crashes"] == len(crashed) > 16  # eval's games, crashed as eval counts them
    windows = sum(min(r["steps"], CRASH_WINDOW) for r in crashed)
    assert result["stacks_before_crashes"] == windows
    mine, theirs = result["checkpoints"]
    assert (mine["agreement"], mine["agreement_before_crashes"]) == (1.0, 1.0)
    assert mine["gap_median_where_apart"] is None
    assert (theirs["agreement"], theirs["agreement_before_crashes"]) == (0.0, 0.0)
    assert theirs["flap_share"] == pytest.approx(1 - mine["flap_share"])
    assert theirs["gap_median"] == pytest.approx(mine["gap_median"], rel=1e-5)
    assert theirs["gap_median_where_apart"] == pytest.approx(mine["gap_median"], rel=1e-5)

    wider = MotionTransformer(dataclasses.replace(load("tests/tiny.yaml").model, frames=8))
    with pytest.raises(ValueError, match="wider sees T = 8 frames, player T = 4"):
        compare({"player": player, "wider": wider}, steps=100, seed=0)


def test_analyze_compare_prints_a_row_per_checkpoint_and_writes_compare_json(tmp_path):
    old = "tests/data/cpu-60min-2026-12-17.pt"
    done = flappy_dist(
        "analyze", "--compare", "flappy_dist/assets/cpu-60min.pt", old,
        "--compare-steps", "320", "--out", str(tmp_path),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "played 320 steps" in done.stdout and f"| {old} |" in done.stdout
    result = json.loads((tmp_path / "compare.json").read_text())
    assert [r["checkpoint"] for r in result["checkpoints"]] == [
        "flappy_dist/assets/cpu-60min.pt",
        old,
    ]
    twice = flappy_dist("analyze", "--compare", old, old, "--out", str(tmp_path))
    assert twice.returncode == 2 and "give each checkpoint once" in twice.stderr
    assert "Traceback" not in twice.stderr


def image_size(path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        return image.size


def test_analyze_writes_every_figure_at_its_size(tmp_path):
    evaluated = tmp_path / "eval.json"
    played = flappy_dist("eval", "--episodes", "6", "--score-limit", "20", "--out", str(evaluated))
    assert played.returncode == 0, played.stderr
    result = flappy_dist(
        "analyze",
        "--checkpoint",
        "paper:LIDAR_AVG_16steps_15px",
        "--steps",
        "80",
        "--eval",
        str(evaluated),
        "--out",
        str(tmp_path),
    )
    assert result.returncode == 0, result.stderr
    sizes = {  # figure inches x dpi
        "embedding-similarity.png": (880, 840),  # (1.6 + 0.45 T) x (1.2 + 0.45 T), T = 16
        "attention-entering.png": (504, 592),  # 2 layers, heads averaged: 6.3 x 7.4 at 80 dpi
        "attention-in.png": (504, 592),
        "attention-leaving.png": (504, 592),
        "qvalues.png": (1100, 400),
        "crashes.png": (1100, 900),
        "scores.png": (900, 450),
        "attention.gif": (288 + 8 + 232, 512),  # the game, then 2 tiles of 16 x 14 px
    }
    for name, size in sizes.items():
        assert f"wrote {tmp_path / name}" in result.stdout
        assert image_size(tmp_path / name) == size, name
    assert (tmp_path / "qvalues.png").read_bytes()[:8] == PNG
    from PIL import Image

    with Image.open(tmp_path / "attention.gif") as gif:
        assert gif.n_frames == 40  # every second one of 80 steps


def test_analyze_names_what_is_wrong(tmp_path):
    nothing = flappy_dist("analyze", "--out", str(tmp_path))
    assert nothing.returncode == 2 and "give --checkpoint SPEC" in nothing.stderr
    (tmp_path / "bad.json").write_text("{not json")
    bad = flappy_dist("analyze", "--eval", str(tmp_path / "bad.json"), "--out", str(tmp_path))
    assert bad.returncode == 1 and "bad.json: not JSON" in bad.stderr
    (tmp_path / "other.json").write_text('{"scores": [1]}')
    other = flappy_dist("analyze", "--eval", str(tmp_path / "other.json"), "--out", str(tmp_path))
    assert other.returncode == 1 and "not a `flappy-dist eval --out` result: no" in other.stderr
    shard = flappy_dist("eval", "--shard", "3/3")
    assert shard.returncode == 2 and "expected K/N with 0 <= K < N" in shard.stderr
    for result in (nothing, bad, other, shard):
        assert "Traceback" not in result.stderr


def test_the_analysed_and_the_played_episode_are_the_one_eval_plays(tmp_path):
    model = load_model("paper:LIDAR_AVG_16steps_30px")
    episode = record_episode(model, seed=7002, steps=600)
    # eval's pinned record of this seed (test_cli): 3 pipes, 139 steps, then the upper pipe
    assert (episode.ended, len(episode.actions), int(episode.scores[-1])) == ("upper_pipe", 139, 3)
    assert len(episode.passed) == 3 and episode.q.shape == (139, 2)
    args = ("--checkpoint", "paper:LIDAR_AVG_16steps_30px", "--seed", "7002")
    played = flappy_dist("play", *args, "--out", str(tmp_path / "play.gif"))
    assert "139 steps, 3 pipes, ended by upper_pipe" in played.stdout, played.stderr


def test_the_gif_grows_to_hold_many_layers_and_long_memories(tmp_path):
    from PIL import Image

    from flappy_dist.analysis.analyze import write_gif

    torch.manual_seed(0)
    config = dataclasses.replace(load("tests/tiny.yaml").model, num_layers=12, frames=64)
    episode = record_episode(MotionTransformer(config), seed=0, steps=6)
    with Image.open(write_gif(episode, True, tmp_path / "deep.gif")) as gif:
        # 12 rows of 64 x 1 px tiles, 18 px apart: taller than the game's 512; 3 tiles a row
        assert gif.size == (288 + 8 + 3 * (64 + 8), 18 + 12 * (64 + 18))
        assert gif.n_frames == 3


def eval_workers(parent: int) -> list[int]:
    """The eval processes a `flappy-dist eval --processes` parent spawned (not its helpers)."""
    found = []
    for status in pathlib.Path("/proc").glob("[0-9]*/status"):
        try:
            ppid = int(status.read_text().split("PPid:")[1].split()[0])
            cmdline = (status.parent / "cmdline").read_bytes()
        except (OSError, IndexError):
            continue
        if ppid == parent and b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
            found.append(int(status.parent.name))
    return found


def wait_for(condition, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError("timed out")


def uncapped_eval(processes: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "flappy_dist", "eval", "--episodes", "400"]
        + ["--score-limit", "none", "--processes", str(processes)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_a_killed_eval_process_is_named_and_a_killed_parent_takes_its_processes_along():
    parent = uncapped_eval(2)
    try:
        workers = wait_for(lambda: len(eval_workers(parent.pid)) == 2 and eval_workers(parent.pid))
        os.kill(workers[0], signal.SIGKILL)
        _, stderr = parent.communicate(timeout=30)  # named within a second or two, not at the end
        assert parent.returncode == 1 and "Traceback" not in stderr
        assert "ended (exit code -9) before its episodes were done" in stderr
    finally:
        parent.kill()
        parent.wait()
    orphaned = uncapped_eval(2)
    workers = wait_for(lambda: len(eval_workers(orphaned.pid)) == 2 and eval_workers(orphaned.pid))
    orphaned.kill()  # SIGKILL: no clean-up runs in the parent
    orphaned.wait()
    wait_for(lambda: not any(map(running, workers)), 10.0)
