"""The control port: ServerInfo, checkpoints and parameters answer while the replay port's event
loop is busy, clients find the port by themselves, and lose nothing when it changes or is not
reachable. Real servers over real gRPC (in this process, so that a test can hold a loop)."""

import pathlib
import re
import socket
import subprocess
import sys
import time

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from replay_helpers import flappy_dist, free_port, hold

from flappy_dist.config import replay_config
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.protocol import ReplayError
from flappy_dist.replay.server import process as server_module
from flappy_dist.replay.server.process import ReplayServer


def tables() -> list:
    return replay_config("tests/tiny.yaml", []).tables


@pytest.fixture
def server(tmp_path):
    server = ReplayServer(tables(), port=0, checkpoint_dir=tmp_path, log=lambda line: None)
    server.start()
    yield server
    server.stop(grace=0)


def test_control_calls_answer_while_the_replay_loop_is_busy(server, tmp_path):
    with ReplayClient(server.address, timeout=1.0) as client:
        assert client.server_info().control_port == server.control_port > 0
        assert client.control_address == f"127.0.0.1:{server.control_port}"
        hold(server._replay.loop, 3.0)
        started = time.monotonic()
        assert client.server_info().tables[0].name == tables()[0].name
        client.set_params(b"weights", 7, {"step": "7"})
        assert client.get_params(0) == (7, b"weights", {"step": "7"})
        assert pathlib.Path(client.checkpoint()).parent == tmp_path
        assert time.monotonic() - started < 2.0  # the replay loop is still held


def test_the_control_ports_health_says_whether_the_replay_loop_runs(tmp_path, monkeypatch):
    """A probe asks the control port: SERVING under any load, NOT_SERVING once the replay
    loop has not run for REPLAY_STALL_S (here 1 s; a hung server), SERVING again after."""
    monkeypatch.setattr(server_module, "BEAT_S", 0.1)
    monkeypatch.setattr(server_module, "REPLAY_STALL_S", 1.0)
    said = []
    server = ReplayServer(tables(), port=0, log=said.append)
    server.start()
    status = health_pb2.HealthCheckResponse

    def health() -> int:
        with grpc.insecure_channel(f"127.0.0.1:{server.control_port}") as channel:
            check = health_pb2_grpc.HealthStub(channel).Check
            return check(health_pb2.HealthCheckRequest(service=""), timeout=1.0).status

    def within(seconds: float, wanted: int) -> float:
        started = time.monotonic()
        while health() != wanted:
            assert time.monotonic() - started < seconds, f"still not {wanted}"
            time.sleep(0.05)
        return time.monotonic() - started

    try:
        time.sleep(1.5)  # longer than the stall: a loop that runs stays SERVING
        assert health() == status.SERVING
        hold(server._replay.loop, 3.0)
        assert 0.5 < within(2.5, status.NOT_SERVING)  # 1 s after the hold began, not at once
        assert within(3.5, status.SERVING) > 0.5  # once the hold ends
        assert any(re.search(r"has not run for \d+ s", line) for line in said), said
        assert any("runs again" in line for line in said), said
    finally:
        server.stop(grace=0)
    assert not any("left behind" in line for line in said), said


def test_without_a_control_port_the_same_calls_wait_behind_the_loop(tmp_path):
    """The premise of the test above: a held loop holds ServerInfo on the replay port."""
    server = ReplayServer(tables(), port=0, control_port=None, log=lambda line: None)
    server.start()
    try:
        with ReplayClient(server.address, timeout=1.0) as client:
            assert client.server_info().control_port == 0 and client.control_address is None
            hold(server._replay.loop, 3.0)
            with pytest.raises(ReplayError) as error:
                client.server_info()
            assert "DEADLINE_EXCEEDED" in str(error.value.code)
    finally:
        server.stop(grace=0)


def test_a_restarted_server_with_another_control_port_is_found_again(tmp_path):
    first = ReplayServer(tables(), port=0, log=lambda line: None)
    first.start()
    port = first.port
    client = ReplayClient(first.address, timeout=5.0)
    try:
        client.set_params(b"one", 1)
        old_control = client.control_address
        first.stop(grace=0)
        # another control port for certain: "any free one" may be the one just let go
        control = next(p for p in iter(free_port, None) if p != first.control_port)
        second = ReplayServer(tables(), port=port, control_port=control, log=lambda line: None)
        second.start()
        try:
            assert second.control_port != first.control_port
            second.params.set(2, b"two", {})
            assert client.get_params(1) == (2, b"two", {})  # no error on the way
            assert client.control_address == f"127.0.0.1:{second.control_port}" != old_control
        finally:
            second.stop(grace=0)
    finally:
        client.close()


def test_a_control_port_that_does_not_answer_leaves_the_calls_on_the_replay_port(server):
    server._control.grpc_server.stop(0).wait(5)  # as a firewall would
    with ReplayClient(server.address, timeout=5.0) as client:
        assert client.server_info().control_port == server.control_port
        assert client.control_address is None
        client.set_params(b"w", 3)
        assert client.get_params(0) == (3, b"w", {})


def test_a_taken_control_port_is_a_message_not_a_traceback(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        control = taken.getsockname()[1]
        port = free_port()
        ran = flappy_dist(
            "server", "--config", "tests/tiny.yaml", "--port", str(port),
            "--control-port", str(control),
        )  # fmt: skip
    assert ran.returncode == 2 and "Traceback" not in ran.stderr, ran
    assert f"cannot listen on 127.0.0.1:{control} (the control port)" in ran.stderr


def test_a_control_port_that_is_another_servers_is_not_used(tmp_path):
    """Through a proxy (a tunnel) to the replay port, the announced control port may be
    another server's on the proxy's host: the server ids differ, so the calls stay on the
    replay port and reach the right server."""
    near = ReplayServer(tables(), host="127.0.0.1", port=0, log=lambda line: None)
    near.start()
    other = ReplayServer(
        tables(), host="127.0.0.2", port=near.control_port, control_port=None, log=lambda line: None
    )
    other.start()
    listen = f"127.0.0.2:{free_port()}"
    link = subprocess.Popen(
        [sys.executable, "tests/delay_proxy.py", listen, near.address, "--delay", "0"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert "listening" in link.stdout.readline()
        with ReplayClient(listen, timeout=5.0) as client:
            client.set_params(b"near", 1)
            assert client.control_address is None
            assert near.params.newer_than(0)[1] == b"near" and other.params.newer_than(0) is None
    finally:
        link.kill()
        other.stop(grace=0)
        near.stop(grace=0)
