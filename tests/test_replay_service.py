"""The replay server as a separate process, over real gRPC, with well- and ill-behaved clients."""

import contextlib
import json
import os
import pathlib
import re
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from replay_helpers import (
    ServerProcess,
    all_items,
    flappy_dist,
    free_port,
    running,
    step_obs,
    wait_until,
    write_episode,
)

from flappy_dist.proto import replay_pb2
from flappy_dist.replay.chunk_codec import Field, encode_column
from flappy_dist.replay.client import ReplayClient, connected
from flappy_dist.replay.protocol import ReplayError
from flappy_dist.replay.sampler import Sampler
from flappy_dist.replay.writer import Writer, WriterCancelled


@pytest.fixture
def server(tmp_path):
    process = ServerProcess(tmp_path)
    yield process
    assert process.stop() == 0


def test_health_exits_0_only_for_a_serving_server(server):
    """The exit codes the Compose and Kubernetes probes act on."""
    serving = flappy_dist("health", "--server", server.address)
    assert serving.returncode == 0 and serving.stdout == f"{server.address}: SERVING\n"
    gone = f"127.0.0.1:{free_port()}"
    refused = flappy_dist("health", "--server", gone, "--timeout", "1")
    assert refused.returncode == 1 and refused.stdout == "", refused
    assert gone in refused.stderr and "Traceback" not in refused.stderr
    wrong = flappy_dist("health", "--server", "no-port-here")
    assert wrong.returncode == 2 and "Traceback" not in wrong.stderr, wrong


def test_a_taken_port_is_reported_with_what_holds_it(server):
    taken = flappy_dist("server", "--config", "tests/tiny.yaml", "--port", str(server.port))
    assert taken.returncode == 2 and "Traceback" not in taken.stderr
    assert f"cannot listen on 127.0.0.1:{server.port}: the port is taken" in taken.stderr
    assert "a flappy-dist replay server answers there" in taken.stderr
    with socket.socket() as other:  # something else holds it: no guess
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        held = flappy_dist("server", "--config", "tests/tiny.yaml", "--port", str(port))
    assert held.returncode == 2 and "the port is taken" in held.stderr
    assert "flappy-dist replay server" not in held.stderr


def table_info(client):
    (info,) = client.server_info().tables
    return info


@pytest.mark.parametrize("kind", ["thread", pytest.param("process", marks=pytest.mark.full)])
def test_items_come_back_as_the_windows_that_were_written(server, kind):
    """The sampler thread, and the CPU learner's sampler process (batches in shared memory)."""
    with ReplayClient(server.address) as client:
        client.reset("experience")  # the module's server: the other kind's run left items
        writer = Writer(client, "experience", chunk_length=5)
        write_episode(writer, 30)
        write_episode(writer, 7, start=1000)
        writer.close()
        assert writer.items_confirmed == 37
        if kind == "thread":
            sampler = Sampler(client, "experience", batch_size=64)
        else:
            from flappy_dist.replay.process_sampler import ProcessSampler

            sampler = ProcessSampler(client, "experience", 64, prefetch=2, timeout=30)
        batch = {name: np.asarray(values).copy() for name, values in sampler.next().items()}
        sampler.close()
    assert batch["obs"].shape == (64, 4, 180) and batch["next_obs"].shape == (64, 4, 180)
    for i in range(64):
        t = int(batch["reward"][i])  # reward k was written with transition k
        start = 1000 if batch["obs"][i, -1, 0] >= 1000 else 0
        window = np.maximum(np.arange(t - 3, t + 2), 0) + start
        np.testing.assert_array_equal(batch["obs"][i, :, 0], window[:-1])
        np.testing.assert_array_equal(batch["next_obs"][i, :, 0], window[1:])
        assert batch["action"][i] == t % 2
        assert batch["terminal"][i] == (t == (29 if start == 0 else 6))


def test_unknown_table_is_not_found_and_names_the_tables(server):
    with ReplayClient(server.address) as client:
        with pytest.raises(ReplayError) as caught:
            Writer(client, "nope", chunk_length=2)  # it asks for the table's signature
        assert caught.value.code == grpc.StatusCode.NOT_FOUND
        assert "no table 'nope'" in str(caught.value) and "experience" in str(caught.value)


def raw_insert(client, **fields):
    request = replay_pb2.InsertRequest(table="experience", episode_id=1, steps=2, **fields)
    return list(client.stub.InsertStream(iter([request]), timeout=5))


def good_columns(obs_shape=(180,), obs_dtype=np.float32):
    values = {
        "obs": np.zeros((2, *obs_shape), obs_dtype),
        "action": np.zeros(2, np.int64),
        "reward": np.zeros(2, np.float32),
        "terminal": np.zeros(2, bool),
    }
    return [
        replay_pb2.Column(name=n, data=encode_column(Field(n, v.dtype, v.shape[1:]), v))
        for n, v in values.items()
    ]


@pytest.mark.parametrize(
    "columns, message",
    [
        (good_columns(obs_shape=(90,)), "'obs'"),
        (good_columns(obs_dtype=np.float64), "'obs'"),
        (good_columns()[1:], r"fields \['action', 'reward', 'terminal'\]"),
    ],
)
def test_an_insert_that_does_not_fit_the_signature_is_refused(server, columns, message):
    with ReplayClient(server.address) as client:
        before = table_info(client)
        with pytest.raises(grpc.RpcError) as caught:
            raw_insert(client, columns=columns, items=[0])
        assert caught.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert re.search(message, caught.value.details())
        assert table_info(client) == before


def test_a_corrupt_chunk_is_refused_and_nothing_is_stored(server):
    columns = good_columns()
    corrupt = bytearray(columns[0].data)
    corrupt[len(corrupt) // 2] ^= 0xFF
    columns[0] = replay_pb2.Column(name="obs", data=bytes(corrupt))
    with ReplayClient(server.address) as client:
        with pytest.raises(grpc.RpcError) as caught:
            raw_insert(client, columns=columns, items=[0])
        assert caught.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "checksum" in caught.value.details()
        info = table_info(client)
        assert (info.size, info.chunks, info.episodes) == (0, 0, 0)


def test_an_oversized_message_is_resource_exhausted(tmp_path):
    server = ServerProcess(tmp_path, 10_000, "{min_size_to_sample: 1}", "--max-message-mb", "1")
    try:
        with ReplayClient(server.address) as client:
            big = [replay_pb2.Column(name="obs", data=bytes(2 << 20))]
            with pytest.raises(grpc.RpcError) as caught:
                raw_insert(client, columns=big)
            assert caught.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert table_info(client).size == 0  # and the server goes on
    finally:
        assert server.stop() == 0


def test_parameters_larger_than_grpc_messages_round_trip(server):
    blob = np.random.default_rng(0).bytes(5_000_000)  # over gRPC's 4 MiB default
    with ReplayClient(server.address) as client:
        assert client.get_params(0) is None
        client.set_params(blob, version=7, metadata={"train_step": "700", "stop": "0"})
        version, got, metadata = client.get_params(newer_than=3)
        assert (version, got, metadata) == (7, blob, {"train_step": "700", "stop": "0"})
        assert client.get_params(newer_than=7) is None  # nothing newer: an empty answer
        params = client.server_info().params
        assert (params.version, params.size_bytes) == (7, 5_000_000) and params.age_seconds >= 0


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, "tests")
    from replay_helpers import step_obs
    from flappy_dist.replay.client import ReplayClient
    from flappy_dist.replay.writer import Writer, WriterCancelled
    client = ReplayClient(sys.argv[1])
    writer = Writer(client, "experience", chunk_length=4)
    writer.begin_episode(step_obs(0))
    for k in range(20):
        writer.step(0, float(k), False, step_obs(k + 1))
    writer.flush()
    print("confirmed", writer.items_confirmed, flush=True)
    time.sleep(60)  # killed here, mid-episode, stream open
    """
)


def test_the_server_survives_a_killed_writer_and_keeps_what_it_confirmed(server):
    writer = subprocess.Popen(
        [sys.executable, "-c", KILLED_WRITER, server.address], stdout=subprocess.PIPE, text=True
    )
    assert writer.stdout.readline().strip() == "confirmed 19"
    with ReplayClient(server.address) as client:
        assert client.server_info().writers == 1
        writer.send_signal(signal.SIGKILL)
        writer.wait(10)
        assert wait_until(lambda: client.server_info().writers == 0)
        info = table_info(client)
        assert info.size == 19 and info.episodes == 1  # nothing lost, nothing half-written
        writer = Writer(client, "experience")
        write_episode(writer, 10, start=500)
        writer.close()
        assert table_info(client).size == 29


BLOCKED_WRITER = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, "tests")
    from replay_helpers import write_episode
    from flappy_dist.replay.client import ReplayClient
    from flappy_dist.replay.writer import Writer, WriterCancelled
    client = ReplayClient(sys.argv[1], timeout=600)
    writer = Writer(client, "experience", chunk_length=4)
    write_episode(writer, 50)
    writer.flush()  # held back after 20 items: waits here, stream open, until killed
    """
)


def test_a_writer_killed_while_the_limiter_holds_it_frees_its_server_thread(tmp_path):
    # spi 1, min_size 10, error_buffer 10: inserts block at 20 items until something samples.
    limiter = "{samples_per_insert: 1, min_size_to_sample: 10, error_buffer: 10}"
    server = ServerProcess(tmp_path, 1000, limiter)
    writers = []
    try:
        with ReplayClient(server.address) as client:
            writers = [
                subprocess.Popen([sys.executable, "-c", BLOCKED_WRITER, server.address])
                for _ in range(3)
            ]
            assert wait_until(lambda: table_info(client).waiting_inserts == 3, timeout=30)
            for writer in writers:
                writer.send_signal(signal.SIGKILL)
                writer.wait(10)
            # Each insert waited with a 600 s timeout: it is the cancellation that ends it.
            assert wait_until(lambda: table_info(client).waiting_inserts == 0, timeout=5)
            assert wait_until(lambda: client.server_info().writers == 0, timeout=5)
            assert table_info(client).size == 20  # what was confirmed stays
    finally:
        for writer in writers:
            writer.kill()
        assert server.stop() == 0


# spi 1, min_size 1, error_buffer 10: 11 items go in, then one per item sampled.
RATIONED = "{samples_per_insert: 1, min_size_to_sample: 1, error_buffer: 10}"
ONE_ITEM = [replay_pb2.SampleRequest(table="experience", batch_size=1, credit=1)]


@contextlib.contextmanager
def rationed_writers(tmp_path, play, count=1):
    """``count`` writers (chunks of 16 steps, max_in_flight 2), one stream each, held by
    RATIONED, each running ``play(writer, steps)`` in a thread of its own until the limiter
    holds them all; yields (client, the steps each took)."""
    server = ServerProcess(tmp_path, 1000, RATIONED)
    stop, taken, players = threading.Event(), [[] for _ in range(count)], []
    client = ReplayClient(server.address, timeout=30)
    try:
        for steps in taken:
            writer = Writer(client, "experience", chunk_length=16, max_in_flight=2, cancel=stop)

            def run(writer=writer, steps=steps):
                with contextlib.suppress(WriterCancelled):
                    play(writer, steps)

            players.append(threading.Thread(target=run))
            players[-1].start()

        def held() -> bool:
            before = sum(map(len, taken))
            time.sleep(0.5)
            waiting = table_info(client).waiting_inserts
            return sum(map(len, taken)) == before and waiting == count

        assert wait_until(held, timeout=30)
        yield client, taken
    finally:
        stop.set()  # the players stop (WriterCancelled) before their channel closes
        for player in players:
            player.join(10)
        client.close()
        assert server.stop() == 0


def one_episode(writer, steps):
    writer.begin_episode(step_obs(0))
    for k in range(1000):
        writer.step(0, 0.0, False, step_obs(k + 1))
        steps.append(k)


def test_a_writer_the_limiter_rations_takes_a_step_per_admitted_item(tmp_path):
    """While a chunk waits, the server reports each admission, and each admitted item is room
    for one more step: a rationed actor moves a step at a time, never a chunk's burst."""

    with rationed_writers(tmp_path, one_episode) as (client, (steps,)):
        assert table_info(client).inserts == 11
        # room: 2 chunks of 16 steps and one of 17 for the env, kept or waiting; so 49 kept or
        # waiting (the first observation among them) and 11 admitted, and the first chunk's
        # 16 steps make 15 items (its last step's window ends in chunk 2)
        held_at = len(steps)
        assert held_at == 49 + 11 - 1 + 1
        for admitted in range(1, 41):  # a chunk is 16 items: two and a half of them
            assert len(list(client.stub.SampleStream(iter(ONE_ITEM), timeout=10))) == 1
            assert wait_until(lambda a=admitted: len(steps) == held_at + a, timeout=5), (
                admitted,
                len(steps) - held_at,
            )
        assert table_info(client).inserts == 11 + 40


def test_a_rationed_writer_keeps_its_room_while_its_envs_begin_episodes_anew(tmp_path):
    """Four envs whose episodes end every few steps, played as an actor plays them (an env
    that ended begins anew at the next step of all): an env between two episodes keeps its
    room, so the steps still follow the admitted items closely."""

    def play(writer, steps):
        starting = [True] * 4
        for k in range(1000):
            for env in range(4):
                if starting[env]:
                    writer.begin_episode(step_obs(0), env=env)
                    starting[env] = False
                    continue
                ends = (k + env) % 7 == 6
                writer.step(0, 0.0, ends, step_obs(k + 1), env=env)
                steps.append(k)
                if ends:
                    writer.end_episode(env)
                    starting[env] = True

    with rationed_writers(tmp_path, play) as (client, (steps,)):
        idle = longest = 0  # admitted items in a row that gave no step
        for _ in range(60):
            before = len(steps)
            assert len(list(client.stub.SampleStream(iter(ONE_ITEM), timeout=10))) == 1
            moved = wait_until(lambda b=before: len(steps) > b, timeout=0.5)
            idle = 0 if moved else idle + 1
            longest = max(longest, idle)
        assert longest <= 2, longest  # an episode's end: its last items, and its new first


def test_rationed_writers_take_turns_at_what_the_limiter_admits(tmp_path):
    """Inserts waiting for the limiter are admitted in the order they came to wait: three
    streams held at once share the admitted items evenly, none starved by a busier one."""
    with rationed_writers(tmp_path, one_episode, count=3) as (client, taken):
        before = [len(steps) for steps in taken]
        for _ in range(60):
            assert len(list(client.stub.SampleStream(iter(ONE_ITEM), timeout=10))) == 1
        assert wait_until(lambda: sum(map(len, taken)) - sum(before) == 60, timeout=5)
        moved = [len(steps) - b for steps, b in zip(taken, before, strict=True)]
        assert all(17 <= m <= 23 for m in moved), moved


def test_a_server_that_is_not_there_is_named_after_the_timeout():
    address = f"127.0.0.1:{free_port()}"
    start = time.monotonic()
    with pytest.raises(ReplayError, match=f"no replay server answered at {address} within 0.5 s"):
        ReplayClient(address, timeout=0.5)
    assert 0.5 <= time.monotonic() - start < 3


def test_a_wait_for_a_server_that_is_not_there_leaves_no_thread_behind():
    """A thread left polling the channel raised 'Channel closed!' as a traceback in an actor that
    gave up on a lost server and closed its channel."""
    with grpc.insecure_channel(f"127.0.0.1:{free_port()}") as channel:
        threads = threading.active_count()
        assert not connected(channel, 0.3)
        assert threading.active_count() == threads


def test_health_check_serves(server):
    with grpc.insecure_channel(server.address) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        for service in ("", "flappy_dist.v1.Replay"):
            response = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
            assert response.status == health_pb2.HealthCheckResponse.SERVING


def test_sigterm_cancels_a_waiting_sampler_and_exits_cleanly(tmp_path):
    server = ServerProcess(tmp_path, 10_000, "{min_size_to_sample: 100}")
    client = ReplayClient(server.address)
    sampler = Sampler(client, "experience", batch_size=8, timeout=30)
    assert wait_until(lambda: table_info(client).waiting_samples == 1)
    start = time.monotonic()
    assert server.stop() == 0
    assert time.monotonic() - start < 10
    with pytest.raises(ReplayError) as caught:
        sampler.next()
    assert caught.value.code in (grpc.StatusCode.CANCELLED, grpc.StatusCode.UNAVAILABLE)
    client.close()


def test_a_sample_the_limiter_holds_past_its_deadline_ends_as_deadline_exceeded(tmp_path):
    """Over real gRPC: the client's deadline ends the call held in the limiter, and the
    server lets go of it (waiting_samples back to 0)."""
    from flappy_dist.proto import replay_pb2_grpc

    server = ServerProcess(tmp_path, 10_000, "{min_size_to_sample: 100}")
    try:
        with ReplayClient(server.address) as client:
            stub = replay_pb2_grpc.ReplayStub(client.channel)
            request = replay_pb2.SampleRequest(table="experience", batch_size=8, credit=8)
            start = time.monotonic()
            with pytest.raises(grpc.RpcError) as caught:
                list(stub.SampleStream(iter([request]), timeout=1.0))
            waited = time.monotonic() - start
            assert caught.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            assert 1.0 <= waited < 5.0, waited
            assert wait_until(lambda: table_info(client).waiting_samples == 0, timeout=5)
            assert table_info(client).blocked_sample_seconds >= 0.9
    finally:
        assert server.stop() == 0


def test_a_batch_that_could_outgrow_the_message_limit_is_refused_and_the_largest_allowed_arrives(
    tmp_path,
):
    server = ServerProcess(tmp_path, 10_000, "{min_size_to_sample: 1}", "--max-message-mb", "1")
    try:
        with ReplayClient(server.address) as client:
            rng = np.random.default_rng(0)  # random frames: lz4 cannot shrink them
            writer = Writer(client, "experience")
            writer.begin_episode(rng.random(180, dtype=np.float32))
            for _ in range(400):
                writer.step(0, 0.0, False, rng.random(180, dtype=np.float32))
            writer.close()
            with pytest.raises(ReplayError) as refused:
                Sampler(client, "experience", batch_size=1000, timeout=10).next()
            assert refused.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
            most = int(re.search(r"ask for at most (\d+) items", str(refused.value))[1])
            assert 100 < most < 1000, most
            sampler = Sampler(client, "experience", batch_size=most, timeout=10)
            assert sampler.next()["obs"].shape == (most, 4, 180)  # fits in 1 MiB, bytes and all
            sampler.close()
    finally:
        assert server.stop() == 0


def test_stats_command(server):
    with ReplayClient(server.address) as client:
        writer = Writer(client, "experience")
        write_episode(writer, 12)
        writer.close()
    run = [sys.executable, "-m", "flappy_dist", "stats", "--server", server.address]
    shown = subprocess.run(run + ["--json"], capture_output=True, text=True, timeout=30)
    assert shown.returncode == 0, shown.stderr
    info = json.loads(shown.stdout)
    (table,) = info["tables"]
    assert (table["name"], table["size"], table["inserts"]) == ("experience", 12, 12)
    assert table["min_diff"] is None  # a MinSize limiter's bound is -inf: null in JSON
    assert table["stored_bytes"] > 0 and table["raw_bytes"] > table["stored_bytes"]
    text = subprocess.run(run, capture_output=True, text=True, timeout=30).stdout
    assert "table experience: 12 / 10,000 items" in text and "samples/insert" in text
    assert "an item stacks 4 steps and looks 1 ahead" in text
    assert "episodes: none reported yet" in text
    assert "security: no tokens, plaintext; refused: 0 unauthenticated" in text
    assert "checkpoints: none (no --checkpoint-dir)" in text


def test_stats_of_a_server_that_is_not_there(tmp_path):
    address = f"127.0.0.1:{free_port()}"
    run = [sys.executable, "-m", "flappy_dist", "stats", "--server", address, "--timeout", "0.5"]
    shown = subprocess.run(run, capture_output=True, text=True, timeout=30)
    assert shown.returncode == 1 and "Traceback" not in shown.stderr
    assert f"no replay server answered at {address}" in shown.stderr


@pytest.mark.parametrize(
    "config, message",
    [
        ("replay: {tables: []}", "replay.tables: expected a list of tables"),
        ("replay:\n  tables:\n    - {name: x, max_size: 0}", "missing key"),
        (
            "replay:\n  tables:\n    - name: x\n      max_size: -1\n      rate_limiter: "
            "{min_size_to_sample: 1}\n      signature: {fields: {obs: {dtype: float32}}}",
            "max_size: expected a whole number >= 1, got -1",
        ),
        ("[1, 2", "not valid YAML"),
        (
            "replay:\n  tables:\n    - name: x\n      max_size: 5\n      max_times_sampled: -1\n"
            "      rate_limiter: {min_size_to_sample: 1}\n"
            "      signature: {fields: {obs: {dtype: float32}}}",
            "max_times_sampled: expected a whole number >= 0, got -1",
        ),
    ],
)
def test_a_bad_config_is_a_message_not_a_traceback(tmp_path, config, message):
    path = tmp_path / "bad.yaml"
    path.write_text(config)
    run = [sys.executable, "-m", "flappy_dist", "server", "--config", str(path), "--port", "0"]
    result = subprocess.run(run, capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert message in result.stderr


def test_a_taken_metrics_port_is_a_message_not_a_traceback():
    """The server stops again cleanly (it had not started its timers yet)."""
    with socket.socket() as other:
        other.bind(("127.0.0.1", 0))
        other.listen()
        taken = str(other.getsockname()[1])
        args = ("--port", str(free_port()), "--metrics-port", taken)
        result = flappy_dist("server", "--config", "tests/tiny.yaml", *args, timeout=60)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert f"cannot serve metrics on 127.0.0.1:{taken}" in result.stderr


def test_a_taken_port_is_a_message_not_a_traceback(server, tmp_path):
    path = tmp_path / "replay.yaml"
    run = [
        sys.executable,
        "-m",
        "flappy_dist",
        "server",
        "--config",
        str(path),
        "--port",
        str(server.port),
    ]
    result = subprocess.run(run, capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert f"cannot listen on 127.0.0.1:{server.port}" in result.stderr


@pytest.mark.full
def test_committed_stubs_match_the_proto(tmp_path):
    subprocess.run([sys.executable, "protos/generate.py", "--out", str(tmp_path)], check=True)
    for name in ("replay_pb2.py", "replay_pb2.pyi", "replay_pb2_grpc.py"):
        generated = (tmp_path / "flappy_dist/proto" / name).read_text()
        committed = open(f"flappy_dist/proto/{name}").read()
        assert generated == committed, f"{name} is stale: run `make proto` and commit"


def test_a_writer_reconnects_when_the_server_comes_back(tmp_path):
    server = ServerProcess(tmp_path)
    port = server.port
    client = ReplayClient(server.address, timeout=20)
    writer = Writer(client, "experience", chunk_length=4)
    writer.begin_episode(step_obs(0))
    for k in range(10):
        writer.step(0, float(k), False, step_obs(k + 1))
    writer.flush()
    server.process.kill()
    server.process.wait()
    restarted = ServerProcess(tmp_path, port=port)
    try:
        for k in range(10, 30):
            writer.step(0, float(k), False, step_obs(k + 1))
        writer.close()
        assert writer.reconnects == 1
        (info,) = client.server_info().tables
        # The episode went on in the new server as a new one from the first chunk it got
        # (steps 8 to 11 of chunk_length 4): its windows padded with step 8's frame, none
        # reaching back into the old server's steps.
        assert info.size == 22 and info.episodes_started == 1 and writer.episodes_lost == 1
        assert all_items(client) == {
            (float(k), tuple(float(max(8, k - 3 + j)) for j in range(4))) for k in range(8, 30)
        }
    finally:
        client.close()
        assert restarted.stop() == 0


def test_stats_watch_refreshes_with_rates_until_interrupted(server):
    run = [
        sys.executable,
        "-m",
        "flappy_dist",
        "stats",
        "--server",
        server.address,
        "--watch",
        "0.2",
    ]
    watcher = subprocess.Popen(run, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(watcher.stdout), daemon=True)
    reader.start()

    def screens() -> int:
        return sum("table experience" in line for line in list(lines))

    try:
        assert wait_until(lambda: screens() >= 1, timeout=30), "no first screen"
        with ReplayClient(server.address) as client:
            writer = Writer(client, "experience")
            write_episode(writer, 50)
            writer.close()
        assert wait_until(lambda: screens() >= 3, timeout=10), "the screen was not refreshed"
    finally:
        watcher.send_signal(signal.SIGINT)
        watcher.wait(10)
        reader.join(10)
        err = watcher.stderr.read()
    assert watcher.returncode == 0 and "Traceback" not in err
    assert "inserts/s" in "".join(lines)


SAMPLING_LEARNER = """
import sys, time
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.process_sampler import ProcessSampler
with ReplayClient(sys.argv[1]) as client:
    sampler = ProcessSampler(client, "experience", 8, prefetch=2, timeout=30)
    sampler.next()  # then holds it: the child fills every other slot and waits for one back
    print(sampler._process.pid, flush=True)
    time.sleep(600)
"""


def cpu_seconds(pid: int) -> float:
    """User and system CPU time a process has used so far."""
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.full
def test_the_sampler_process_of_a_learner_killed_with_9_ends(server):
    with ReplayClient(server.address) as client:
        client.reset("experience")
        writer = Writer(client, "experience", chunk_length=5)
        write_episode(writer, 30)
        writer.close()
        sampled_before = client.server_info().tables[0].samples
        learner = subprocess.Popen(
            [sys.executable, "-c", SAMPLING_LEARNER, server.address],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            child = int(learner.stdout.readline())
            readings = []  # the child fills the free slots and then waits: sampling stops

            def settled() -> bool:
                readings.append(client.server_info().tables[0].samples - sampled_before)
                return len(readings) > 10 and len(set(readings[-10:])) == 1

            assert wait_until(settled, timeout=20), readings
            busy = cpu_seconds(child)
            time.sleep(1.0)
            assert running(child) and cpu_seconds(child) - busy < 0.1  # it waits, not spins
        finally:
            learner.kill()  # SIGKILL: the learner sets no stop and closes nothing
            learner.wait()
    assert wait_until(lambda: not running(child), timeout=10)
