"""Many clients against one real server process: one stream per actor, a thousand open streams
that cost no thread, the limits that remain, the fleet in stats, and Prometheus metrics."""

import asyncio
import json
import pathlib
import re
import subprocess
import sys
import time
import urllib.request

import grpc
import numpy as np
import pytest
from replay_helpers import ServerProcess, chunk, flappy_dist, free_port, step_obs, wait_until

from flappy_dist.proto import replay_pb2, replay_pb2_grpc
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.sampler import Sampler
from flappy_dist.replay.writer import Writer

ROOT = pathlib.Path(__file__).resolve().parent.parent
# spi 1, min_size 10, error_buffer 2: with nothing sampling, inserts block at 12 items.
BLOCKING = "{samples_per_insert: 1, min_size_to_sample: 10, error_buffer: 2}"


async def open_streams(address: str, count: int):
    """``count`` insert streams on one channel, each with one chunk sent; returns the channel
    and the calls (their answers come when the limiter lets the chunk in)."""
    channel = grpc.aio.insecure_channel(address)
    stub = replay_pb2_grpc.ReplayStub(channel)
    calls = []
    for i in range(count):
        call = stub.InsertStream()
        await call.write(chunk(i + 1))
        calls.append(call)
    return channel, calls


def server_threads(server: ServerProcess) -> int:
    return len(list(pathlib.Path(f"/proc/{server.process.pid}/task").iterdir()))


async def info_of(address: str) -> tuple[replay_pb2.ServerInfoResponse, float]:
    """ServerInfo and how long it took to answer, in seconds."""
    async with grpc.aio.insecure_channel(address) as channel:
        start = time.monotonic()
        info = await replay_pb2_grpc.ReplayStub(channel).ServerInfo(
            replay_pb2.ServerInfoRequest(), timeout=5
        )
        return info, time.monotonic() - start


def test_a_thousand_open_streams_hold_no_thread_and_stats_answers(tmp_path):
    server = ServerProcess(tmp_path, 10_000, BLOCKING)

    async def scenario():
        await info_of(server.address)
        idle = server_threads(server)
        channel, calls = await open_streams(server.address, 1000)
        try:
            seen = None
            for _ in range(100):  # every stream reached the server: two readings alike
                info, _ = await info_of(server.address)
                reading = (info.writers, info.tables[0].size, info.tables[0].waiting_inserts)
                if reading == seen and info.writers == 1000:
                    break
                seen = reading
                await asyncio.sleep(0.2)
            latencies = [(await info_of(server.address))[1] for _ in range(20)]
            return info, latencies, idle, server_threads(server)
        finally:
            await channel.close()

    try:
        info, latencies, idle, threads = asyncio.run(scenario())
        (table,) = info.tables
        assert info.writers == 1000
        assert table.size == 12 and table.waiting_inserts == 1000 - 6  # 6 chunks of 2 went in
        assert max(latencies) < 1.0, latencies
        print(f"server threads: {idle} idle, {threads} with 1000 streams")
        assert threads == idle, f"{idle} threads idle, {threads} for 1000 streams"
        with ReplayClient(server.address) as client:  # the streams' close freed everything
            assert wait_until(lambda: client.server_info().writers == 0, timeout=10)
            assert client.server_info().tables[0].waiting_inserts == 0
    finally:
        assert server.stop() == 0


def test_past_max_streams_a_stream_is_refused_and_names_the_limit(tmp_path):
    server = ServerProcess(tmp_path, 10_000, BLOCKING, "--set", "replay.max_streams=20")

    async def scenario():
        channel, calls = await open_streams(server.address, 20)
        try:
            for _ in range(100):
                info, _ = await info_of(server.address)
                if info.writers == 20:
                    break
                await asyncio.sleep(0.05)
            extra = replay_pb2_grpc.ReplayStub(channel).InsertStream()
            with pytest.raises(grpc.aio.AioRpcError) as refused:
                # The server refuses on opening, before any message: a write here would race
                # the refusal and fail on the client's side (INTERNAL, "Failed execute_batch").
                await extra.read()
            return refused.value, (await info_of(server.address))[0]
        finally:
            await channel.close()

    try:
        error, info = asyncio.run(scenario())
        assert error.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "limit of 20 open streams (replay.max_streams" in error.details()
        assert (info.limits.max_streams, info.limits.refused_streams) == (20, 1)
        assert info.writers == 20  # the ones already open go on
    finally:
        assert server.stop() == 0


def test_an_insert_past_the_pending_bytes_limit_is_refused(tmp_path):
    server = ServerProcess(
        tmp_path, 10_000, BLOCKING, "--set", "replay.max_pending_insert_bytes=5000"
    )
    try:
        with grpc.insecure_channel(server.address) as channel:
            stub = replay_pb2_grpc.ReplayStub(channel)
            with pytest.raises(grpc.RpcError) as refused:
                list(stub.InsertStream(iter([chunk(1, steps=20)]), timeout=10))
            assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "limit of 5,000 (replay.max_pending_insert_bytes)" in refused.value.details()
            (answer,) = list(stub.InsertStream(iter([chunk(2, steps=3)]), timeout=10))
            assert answer.items_inserted == 2  # a small one still goes in
        with ReplayClient(server.address) as client:
            info = client.server_info()
            assert info.limits.refused_inserts == 1 and info.limits.pending_insert_bytes == 0
            assert info.tables[0].size == 2  # the refused chunk left nothing behind
    finally:
        assert server.stop() == 0


def test_one_writer_carries_the_episodes_of_many_envs_over_one_stream(tmp_path):
    server = ServerProcess(tmp_path)
    try:
        with ReplayClient(server.address) as client:
            writer = Writer(client, "experience", chunk_length=3, name="test-actor:1")
            lengths = {0: 11, 1: 4, 2: 8}  # env e writes obs 1000 * e + step
            for env in lengths:
                writer.begin_episode(step_obs(1000 * env), env=env)
            for k in range(max(lengths.values())):
                for env, length in lengths.items():
                    if k < length:
                        writer.step(
                            k % 2, float(k), k == length - 1, step_obs(1000 * env + k + 1), env=env
                        )
                        if k == length - 1:
                            writer.end_episode(env=env)
                if k == 2:
                    info = client.server_info()
                    assert info.writers == 1  # three envs, one stream
                    assert [(a.name, a.streams) for a in info.actors] == [("test-actor:1", 1)]
            writer.close()
            assert writer.items_confirmed == sum(lengths.values())
            sampler = Sampler(client, "experience", batch_size=200)
            batch = sampler.next()
            sampler.close()
            (table,) = client.server_info().tables
            assert table.episodes_started == 3 and table.size == 23
    finally:
        assert server.stop() == 0
    for i in range(200):
        t = int(batch["reward"][i])
        env = int(batch["next_obs"][i, -1, 0]) // 1000
        window = 1000 * env + np.maximum(np.arange(t - 3, t + 2), 0)
        np.testing.assert_array_equal(batch["obs"][i, :, 0], window[:-1])  # one env's steps
        np.testing.assert_array_equal(batch["next_obs"][i, :, 0], window[1:])
        assert batch["terminal"][i] == (t == lengths[env] - 1)


def test_stats_shows_each_actor_and_metrics_serve_the_counters(tmp_path):
    metrics_port = free_port()
    server = ServerProcess(
        tmp_path, 10_000, "{min_size_to_sample: 1}", "--metrics-port", str(metrics_port)
    )
    actor = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "flappy_dist",
            "actor",
            "--server",
            server.address,
            "--config",
            "tests/tiny.yaml",
            "--set",
            "model.frames=4",
            "--envs",
            "6",
        ],
        stdout=subprocess.DEVNULL,
    )
    run = [sys.executable, "-m", "flappy_dist", "stats", "--server", server.address]
    try:
        with ReplayClient(server.address) as client:
            assert wait_until(
                lambda: any(a.env_steps > 0 for a in client.server_info().actors), timeout=60
            )
        shown = subprocess.run(run + ["--json"], capture_output=True, text=True, timeout=30)
        info = json.loads(shown.stdout)
        assert info["writers"] == 1  # six envs, one stream
        (fleet,) = info["actors"]
        assert fleet["name"].endswith(f":{actor.pid}") and fleet["host"] == "127.0.0.1"
        assert (fleet["envs"], fleet["streams"]) == (6, 1)
        assert fleet["env_steps"] > 0 and fleet["last_seen_seconds"] < 5
        text = subprocess.run(run, capture_output=True, text=True, timeout=30).stdout
        assert "actors: 1 (0 silent" in text and f":{actor.pid}" in text
        assert re.search(r"streams 1 of 4,096 \(refused 0\)", text)
        with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10) as r:
            metrics = r.read().decode()
        size = re.search(r'^flappy_dist_table_size\{table="experience"\} (\S+)$', metrics, re.M)
        assert size and float(size.group(1)) > 0
        assert 'flappy_dist_streams{kind="insert"} 1.0' in metrics
        assert "flappy_dist_table_inserts_total" in metrics and "flappy_dist_actors 1.0" in metrics
        served = set(re.findall(r"^(flappy_dist_\w+)", metrics, re.M))
        dashboard = (ROOT / "deploy/grafana/replay-dashboard.json").read_text()
        assert set(re.findall(r"flappy_dist_\w+", dashboard)) <= served  # every panel has data
    finally:
        actor.terminate()
        assert actor.wait(30) == 0
        assert server.stop() == 0


def checkout_of_this_build(tmp_path) -> pathlib.Path:
    """A folder holding flappy_dist as another checkout would (a link to this one's)."""
    other = tmp_path / "other"
    other.mkdir()
    (other / "flappy_dist").symlink_to(ROOT / "flappy_dist")
    return other


def test_bench_scale_measures_streams_started_over_the_spread(tmp_path):
    """The JSON row of a stream count: streams started at random moments over the spread,
    inserts counted in the measured second after it, ServerInfo timed meanwhile; the server
    from another checkout."""
    result = flappy_dist(
        "bench", "scale", "--streams", "3", "--seconds", "1", "--start-spread", "0.5",
        "--info-every", "0.05", "--actors", "0", "--json",
        "--server-from", str(checkout_of_this_build(tmp_path)),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    (row,) = json.loads(result.stdout)["streams"]
    assert row["streams"] == 3 and row["processes"] == 3 and row["start_spread_s"] == 0.5
    assert row["inserts_per_s"] > 0 and row["insert_rtt_p50_ms"] > 0
    assert 0 < row["server_info_p50_ms"] <= row["server_info_p99_ms"] <= row["server_info_max_ms"]


def test_a_bench_server_from_another_checkout_runs_that_checkouts_code(tmp_path):
    from flappy_dist.bench.replay import server_process

    other = checkout_of_this_build(tmp_path)
    with server_process(tmp_path, max_size=10, checkout=str(other)) as (server, _):
        assert pathlib.Path(f"/proc/{server.pid}/cwd").resolve() == other  # python -m: first
        environ = pathlib.Path(f"/proc/{server.pid}/environ").read_bytes().split(b"\0")
        assert f"PYTHONPATH={other}".encode() in environ
    bad = flappy_dist("bench", "scale", "--server-from", str(tmp_path / "nowhere"))
    assert bad.returncode == 2 and "no flappy_dist package there" in bad.stderr
