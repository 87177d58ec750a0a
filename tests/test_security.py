"""The locked server, as a real process: tokens with roles on every RPC, TLS and mutual TLS,
requests built to hurt it, and random and mutated requests of every RPC."""

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time

import grpc
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from replay_helpers import (
    ServerProcess,
    chunk,
    flappy_dist,
    free_port,
    step_obs,
    wait_until,
    write_episode,
)

from flappy_dist.bench.proc import proc_rss_bytes
from flappy_dist.proto import replay_pb2, replay_pb2_grpc
from flappy_dist.replay.client import ReplayClient, Security
from flappy_dist.replay.protocol import ReplayError
from flappy_dist.replay.server.auth import token_hash
from flappy_dist.replay.writer import Writer

ROLES = ("actor", "learner", "viewer")
# Who may call what: the contract of the auth issue, written out (not read from the code).
ALLOWED = {
    "InsertStream": {"actor", "learner"},
    "GetParams": {"actor", "learner"},
    "ReportEpisodes": {"actor", "learner"},
    "SampleStream": {"learner"},
    "SetParams": {"learner"},
    "Checkpoint": {"learner"},
    "Reset": {"learner"},
    "ServerInfo": {"learner", "viewer"},
    "TableSignature": {"actor", "learner", "viewer"},
    "MutatePriorities": {"learner"},
    "MutatePrioritiesStream": {"learner"},
}
# What the allowed calls of call() answer: OK, but for these two (a server without
# --checkpoint-dir, a table it does not have)
ANSWERED = {
    "Checkpoint": grpc.StatusCode.FAILED_PRECONDITION,
    "Reset": grpc.StatusCode.NOT_FOUND,
}
# a line of gRPC core's own log (severity, month, day, time), or absl's note before it
GRPC_LOG_LINE = re.compile(r"^[IWEF]\d{4} \d\d:\d\d:\d\d|absl::InitializeLog", re.MULTILINE)


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    """An auth file with one token per role, and two sets of TLS files."""
    folder = tmp_path_factory.mktemp("keys")
    tokens = {}
    for role in ROLES:
        made = flappy_dist(
            "token",
            "new",
            "--role",
            role,
            "--auth-file",
            str(folder / "auth.yaml"),
            "--out",
            str(folder / f"{role}.token"),
        )
        assert made.returncode == 0, made.stderr
        assert "sha256:" in made.stdout and "Traceback" not in made.stderr
        tokens[role] = (folder / f"{role}.token").read_text().strip()
        assert tokens[role] not in made.stdout  # written to the file, not shown
    stored = (folder / "auth.yaml").read_text()  # hashes only: no token can be read back
    assert stored.count("sha256:") == len(ROLES)
    assert not any(token in stored for token in tokens.values())
    for name in ("tls", "other"):
        made = flappy_dist("certs", str(folder / name), "--hosts", "localhost,127.0.0.1")
        assert made.returncode == 0, made.stderr
    return folder, tokens


def tls_args(folder, mutual=False) -> list[str]:
    args = [
        "--tls-cert",
        str(folder / "tls/server.pem"),
        "--tls-key",
        str(folder / "tls/server.key"),
    ]
    return args + (["--tls-client-ca", str(folder / "tls/ca.pem")] if mutual else [])


@pytest.fixture(scope="module")
def locked(keys, tmp_path_factory):
    folder, tokens = keys
    server = ServerProcess(
        tmp_path_factory.mktemp("locked"),
        10_000,
        "{min_size_to_sample: 1}",
        "--auth-file",
        str(folder / "auth.yaml"),
    )
    with ReplayClient(server.address, security=Security(token=tokens["learner"])) as client:
        writer = Writer(client, "experience")
        write_episode(writer, 30)
        writer.close()
    yield server, tokens
    assert server.stop() == 0


def call(channel, method: str, token: str | None):
    """One call of ``method`` with a small valid request; returns its status code."""
    stub = replay_pb2_grpc.ReplayStub(channel)
    metadata = [("authorization", f"Bearer {token}")] if token else []
    requests = {
        "InsertStream": lambda: list(
            stub.InsertStream(iter([chunk(77)]), metadata=metadata, timeout=10)
        ),
        "GetParams": lambda: list(
            stub.GetParams(replay_pb2.GetParamsRequest(), metadata=metadata, timeout=10)
        ),
        "ReportEpisodes": lambda: stub.ReportEpisodes(
            replay_pb2.ReportEpisodesRequest(), metadata=metadata, timeout=10
        ),
        "SampleStream": lambda: list(
            stub.SampleStream(
                iter([replay_pb2.SampleRequest(table="experience", batch_size=2, credit=2)]),
                metadata=metadata,
                timeout=10,
            )
        ),
        "SetParams": lambda: stub.SetParams(
            iter([replay_pb2.ParamsPiece(version=1, total_bytes=1, data=b"x")]),
            metadata=metadata,
            timeout=10,
        ),
        "Checkpoint": lambda: stub.Checkpoint(
            replay_pb2.CheckpointRequest(), metadata=metadata, timeout=10
        ),
        "Reset": lambda: stub.Reset(
            replay_pb2.ResetRequest(table="no-such-table"), metadata=metadata, timeout=10
        ),
        "ServerInfo": lambda: stub.ServerInfo(
            replay_pb2.ServerInfoRequest(), metadata=metadata, timeout=10
        ),
        "TableSignature": lambda: stub.TableSignature(
            replay_pb2.TableSignatureRequest(table="experience"), metadata=metadata, timeout=10
        ),
        "MutatePriorities": lambda: stub.MutatePriorities(
            replay_pb2.MutatePrioritiesRequest(table="experience", keys=[1 << 60], priorities=[1]),
            metadata=metadata,
            timeout=10,
        ),
        "MutatePrioritiesStream": lambda: list(
            stub.MutatePrioritiesStream(
                iter(
                    [
                        replay_pb2.MutatePrioritiesRequest(
                            table="experience", keys=[1 << 60], priorities=[1]
                        )
                    ]
                ),
                metadata=metadata,
                timeout=10,
            )
        ),
    }
    try:
        requests[method]()
    except grpc.RpcError as error:
        return error.code(), error.details()
    return grpc.StatusCode.OK, ""


def test_each_role_may_make_exactly_its_calls(locked):
    server, tokens = locked
    viewer = Security(token=tokens["viewer"])
    with ReplayClient(server.address, security=viewer) as client:
        before = client.server_info().auth  # the module's server: other tests' refusals too
    with grpc.insecure_channel(server.address) as channel:
        for method, allowed in ALLOWED.items():
            for role in ROLES:
                code, details = call(channel, method, tokens[role])
                if role in allowed:  # past the check, each call answers as it would unlocked
                    assert code == ANSWERED.get(method, grpc.StatusCode.OK), (method, details)
                else:
                    assert code == grpc.StatusCode.PERMISSION_DENIED, (method, role, code)
                    assert f"{method}: the {role} role may not call it" in details
            code, details = call(channel, method, None)
            assert code == grpc.StatusCode.UNAUTHENTICATED and "no token" in details, method
            code, details = call(channel, method, "not-a-token")
            assert code == grpc.StatusCode.UNAUTHENTICATED and "unknown token" in details
    with ReplayClient(server.address, security=viewer) as client:
        assert client.health() == "SERVING"
        info = client.server_info()
        auth = info.auth
    shown = flappy_dist(
        "stats",
        "--server",
        server.address,
        env={**os.environ, "FLAPPY_DIST_TOKEN": tokens["viewer"]},
    )
    assert "security: tokens with roles, plaintext; refused: " in shown.stdout, shown.stderr
    denied = sum(len(ROLES) - len(allowed) for allowed in ALLOWED.values())
    assert auth.tokens and not auth.tls
    refused = (
        auth.unauthenticated - before.unauthenticated,
        auth.permission_denied - before.permission_denied,
    )
    assert refused == (2 * len(ALLOWED), denied)
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    for address in (server.address, f"127.0.0.1:{info.control_port}"):  # probes need no token
        with grpc.insecure_channel(address) as channel:
            answer = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(), timeout=5
            )
            assert answer.status == health_pb2.HealthCheckResponse.SERVING, address


def test_a_removed_token_is_refused_and_its_open_stream_ended_without_a_restart(keys, tmp_path):
    folder, tokens = keys
    auth = tmp_path / "auth.yaml"
    full = (folder / "auth.yaml").read_text()
    auth.write_text(full)
    server = ServerProcess(tmp_path, 100, "{min_size_to_sample: 1}", "--auth-file", str(auth))
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(server.process.stdout), daemon=True)
    reader.start()
    learner = ReplayClient(server.address, security=Security(token=tokens["learner"]))
    try:
        actor = [("authorization", f"Bearer {tokens['actor']}")]
        channel = grpc.insecure_channel(server.address)
        stub = replay_pb2_grpc.ReplayStub(channel)
        held = queue.Queue()  # an actor's stream, open and idle after one chunk
        held.put(chunk(1))
        stream = stub.InsertStream(iter(held.get, None), metadata=actor, timeout=60)
        assert next(stream).items_inserted == 2
        assert learner.server_info().tables[0].size == 2

        without_actor = yaml.safe_dump({**yaml.safe_load(full), "actor": []})
        auth.write_text(without_actor)
        revoked = time.monotonic()
        with pytest.raises(grpc.RpcError) as ended:
            next(stream)  # the open stream is ended, not left to the next chunk
        assert ended.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert "token revoked" in ended.value.details()
        assert time.monotonic() - revoked < 5
        code, details = call(channel, "GetParams", tokens["actor"])
        assert code == grpc.StatusCode.UNAUTHENTICATED and "unknown token" in details
        assert learner.server_info().tables[0].size == 2  # the table untouched

        auth.write_text("actor: [not-a-hash]\n")  # a bad file: the tokens before stay
        assert wait_until(lambda: any("stay in force" in line for line in lines), timeout=5)
        assert call(channel, "ServerInfo", tokens["learner"])[0] == grpc.StatusCode.OK

        # SIGHUP reads a change that the file's size and time do not show
        auth.write_text(without_actor)
        assert wait_until(lambda: sum("read again" in line for line in lines) == 2, timeout=5)
        assert call(channel, "ServerInfo", tokens["viewer"])[0] == grpc.StatusCode.OK
        shown = auth.stat()  # the viewer's token replaced in place: same size, same time
        auth.write_text(without_actor.replace(token_hash(tokens["viewer"]), token_hash("x")))
        os.utime(auth, ns=(shown.st_atime_ns, shown.st_mtime_ns))
        time.sleep(2.0)  # the poll (every 1 s) sees nothing new
        assert sum("read again" in line for line in lines) == 2
        server.process.send_signal(signal.SIGHUP)
        assert wait_until(lambda: sum("read again" in line for line in lines) == 3, timeout=5)
        code, details = call(channel, "ServerInfo", tokens["viewer"])
        assert code == grpc.StatusCode.UNAUTHENTICATED and "unknown token" in details
        channel.close()
    finally:
        learner.close()
        assert server.stop() == 0
    log = "".join(lines)
    assert "tokens actor 0, learner 1, viewer 1 (before: actor 1, learner 1, viewer 1)" in log
    assert "1 removed or moved, 1 of their open calls ended" in log
    assert not any(token in log for token in tokens.values())


def test_an_expired_token_is_refused_and_its_open_stream_ended(keys, tmp_path):
    folder, tokens = keys
    made = flappy_dist(
        "token",
        "new",
        "--role",
        "actor",
        "--expires",
        "2999-01-01T00:00:00+00:00",
        "--auth-file",
        str(tmp_path / "auth.yaml"),
        "--out",
        str(tmp_path / "actor.token"),
    )
    assert made.returncode == 0, made.stderr
    assert re.search(r"- \{hash: sha256:[0-9a-f]{64}, expires: \d{4}-\d\d-\d\dT", made.stdout)
    actor = (tmp_path / "actor.token").read_text().strip()
    auth = yaml.safe_load((tmp_path / "auth.yaml").read_text())
    auth["viewer"] = [token_hash(tokens["viewer"])]  # never expires
    (tmp_path / "auth.yaml").write_text(yaml.safe_dump(auth))
    server = ServerProcess(
        tmp_path, 100, "{min_size_to_sample: 1}", "--auth-file", str(tmp_path / "auth.yaml")
    )
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(server.process.stdout), daemon=True)
    reader.start()
    try:
        channel = grpc.insecure_channel(server.address)
        stub = replay_pb2_grpc.ReplayStub(channel)
        held = queue.Queue()  # the actor's stream, open and idle after one chunk
        held.put(chunk(1))
        metadata = [("authorization", f"Bearer {actor}")]
        stream = stub.InsertStream(iter(held.get, None), metadata=metadata, timeout=60)
        assert next(stream).items_inserted == 2
        # Now the token gets an expiry a few seconds on (the server reads the changed file
        # within its auth poll), however long the server took to start.
        expires = int(time.time()) + 4
        auth["actor"][0]["expires"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(expires))
        changed = tmp_path / "auth.yaml.new"
        changed.write_text(yaml.safe_dump(auth))
        changed.replace(tmp_path / "auth.yaml")
        with pytest.raises(grpc.RpcError) as ended:
            next(stream)  # ended by the server once the token expired
        assert ended.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert "token revoked" in ended.value.details()
        assert expires <= time.time() < expires + 5
        code, details = call(channel, "GetParams", actor)
        assert code == grpc.StatusCode.UNAUTHENTICATED and "the token expired at" in details
        assert call(channel, "ServerInfo", tokens["viewer"])[0] == grpc.StatusCode.OK
        channel.close()
    finally:
        assert server.stop() == 0
    log = "".join(lines)
    assert "tokens expired: 1 of their open calls ended" in log and actor not in log
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"actor:\n  - {{hash: {token_hash(actor)}, expires: soon}}\n")
    refused = flappy_dist("server", "--config", "tests/tiny.yaml", "--auth-file", str(bad))
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert "expires must be a date or time like 2027-01-31T00:00:00Z" in refused.stderr


def test_refusals_are_logged_with_the_peer_and_never_the_token(keys, tmp_path):
    folder, tokens = keys
    server = ServerProcess(
        tmp_path, 100, "{min_size_to_sample: 1}", "--auth-file", str(folder / "auth.yaml")
    )
    with grpc.insecure_channel(server.address) as channel:
        assert call(channel, "Reset", tokens["actor"])[0] == grpc.StatusCode.PERMISSION_DENIED
        assert call(channel, "Reset", tokens["actor"] + "x")[0] == grpc.StatusCode.UNAUTHENTICATED
    assert server.stop() == 0
    log = server.process.stdout.read()
    assert (
        "refused PERMISSION_DENIED from ipv4:127.0.0.1:" in log and "Reset: the actor role" in log
    )
    assert "refused UNAUTHENTICATED from ipv4:127.0.0.1:" in log
    assert tokens["actor"] not in log


@pytest.mark.full
def test_actors_and_a_learner_train_with_tokens_over_tls(keys, tmp_path):
    folder, tokens = keys
    port = free_port()
    server_args = ["--config", "tests/tiny.yaml", "--port", str(port)]
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "flappy_dist",
            "server",
            *server_args,
            "--auth-file",
            str(folder / "auth.yaml"),
            *tls_args(folder),
        ],
        stdout=subprocess.DEVNULL,
    )
    client_args = [
        "--server",
        f"127.0.0.1:{port}",
        "--tls-ca",
        str(folder / "tls/ca.pem"),
        "--config",
        "tests/tiny.yaml",
    ]
    actor = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "flappy_dist",
            "actor",
            *client_args,
            "--token-file",
            str(folder / "actor.token"),
        ],
        stdout=subprocess.DEVNULL,
    )
    try:
        learned = flappy_dist(
            "learner",
            *client_args,
            "--run-dir",
            str(tmp_path / "run"),
            "--set",
            "learner.train_steps=60",
            env={**os.environ, "FLAPPY_DIST_TOKEN": tokens["learner"]},
        )
        assert learned.returncode == 0, learned.stdout[-2000:] + learned.stderr
        assert "finished at step 60" in learned.stdout
        assert actor.wait(60) == 0  # the learner's last publication told it to stop
    finally:
        for process in (actor, server):
            if process.poll() is None:
                process.terminate()
                process.wait(30)


def test_tls_and_mutual_tls_say_what_is_wrong(keys, tmp_path):
    folder, tokens = keys
    ca, other = str(folder / "tls/ca.pem"), str(folder / "other/ca.pem")
    client_cert = {
        "tls_cert": str(folder / "tls/client.pem"),
        "tls_key": str(folder / "tls/client.key"),
    }
    for name in ("plain", "tls", "mutual"):
        (tmp_path / name).mkdir()
    plain = ServerProcess(tmp_path / "plain", 100, "{min_size_to_sample: 1}")
    tls = ServerProcess(tmp_path / "tls", 100, "{min_size_to_sample: 1}", *tls_args(folder))
    mutual = ServerProcess(
        tmp_path / "mutual", 100, "{min_size_to_sample: 1}", *tls_args(folder, mutual=True)
    )
    try:

        def connect(server, **security):
            return ReplayClient(server.address, timeout=3, security=Security(**security))

        with connect(tls, tls_ca=ca) as client:
            assert client.server_info().auth.tls
        with pytest.raises(ReplayError, match="uses TLS and this client does not: give --tls-ca"):
            connect(tls)
        with pytest.raises(ReplayError, match="does not check against --tls-ca"):
            connect(tls, tls_ca=other)
        with pytest.raises(ReplayError, match="speaks plaintext, not TLS: drop --tls-ca"):
            connect(plain, tls_ca=ca)
        with pytest.raises(ReplayError, match="requires a client certificate"):
            connect(mutual, tls_ca=ca)
        with connect(mutual, tls_ca=ca, **client_cert) as client:
            assert client.server_info().auth.mutual_tls
        foreign = {"tls_cert": f"{other[:-6]}client.pem", "tls_key": f"{other[:-6]}client.key"}
        with pytest.raises(ReplayError, match="refused this client's certificate"):
            connect(mutual, tls_ca=ca, **foreign)  # a client certificate of another CA
        signed = flappy_dist(  # the CLI's flags: the same client certificate
            "stats",
            "--server",
            mutual.address,
            "--tls-ca",
            ca,
            "--tls-cert",
            client_cert["tls_cert"],
            "--tls-key",
            client_cert["tls_key"],
        )
        assert signed.returncode == 0 and "table experience" in signed.stdout, signed.stderr
        shown = flappy_dist("stats", "--server", tls.address, "--timeout", "2")
        assert shown.returncode == 1 and "Traceback" not in shown.stderr
        assert not GRPC_LOG_LINE.search(shown.stderr), shown.stderr  # e.g. "E1217 13:05:01.2"
        assert "uses TLS" in shown.stderr
    finally:
        for server in (plain, tls, mutual):
            assert server.stop() == 0


def test_a_certificate_for_other_names_than_the_address_is_refused(tmp_path):
    made = flappy_dist("certs", str(tmp_path / "elsewhere"), "--hosts", "example.invalid")
    assert made.returncode == 0, made.stderr
    keys = [f"--tls-{kind}" for kind in ("cert", "key")]
    files = [str(tmp_path / "elsewhere" / name) for name in ("server.pem", "server.key")]
    server = ServerProcess(
        tmp_path, 100, "{min_size_to_sample: 1}", keys[0], files[0], keys[1], files[1]
    )
    try:
        security = Security(tls_ca=str(tmp_path / "elsewhere/ca.pem"))
        with pytest.raises(ReplayError, match="not valid for '127.0.0.1'.*made for other --hosts"):
            ReplayClient(server.address, timeout=3, security=security)
    finally:
        assert server.stop() == 0


def test_a_server_on_a_network_address_wants_tokens_or_insecure(tmp_path):
    refused = flappy_dist(
        "server", "--config", "tests/tiny.yaml", "--host", "0.0.0.0", "--port", "0"
    )
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert "--auth-file" in refused.stderr and "--insecure" in refused.stderr
    odd = flappy_dist("server", "--config", "tests/tiny.yaml", "--tls-cert", "x.pem")
    assert odd.returncode == 2 and "give --tls-cert and --tls-key together" in odd.stderr


def test_requests_built_to_hurt_are_refused_at_once_and_change_nothing(locked):
    server, tokens = locked
    metadata = [("authorization", f"Bearer {tokens['learner']}")]
    with ReplayClient(server.address, security=Security(token=tokens["learner"])) as client:
        before = client.server_info()
        client.set_params(b"weights", version=5)
    rss = proc_rss_bytes(server.process.pid)
    hostile = [
        (
            "SampleStream",
            [replay_pb2.SampleRequest(table="experience", batch_size=2**31 - 1, credit=1)],
            grpc.StatusCode.INVALID_ARGUMENT,
            "replay.max_batch_size",
        ),
        (
            "SampleStream",
            [
                replay_pb2.SampleRequest(
                    table="experience", batch_size=256, timeout_s=float("nan"), credit=256
                )
            ],
            None,
            None,
        ),
        (
            "SetParams",
            [replay_pb2.ParamsPiece(version=9, total_bytes=2**62, data=b"x")],
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            "over this server's limit",
        ),
        (
            "SetParams",
            [
                replay_pb2.ParamsPiece(version=7, total_bytes=20, data=b"a" * 10),
                replay_pb2.ParamsPiece(version=8, data=b"b" * 10),
            ],
            grpc.StatusCode.INVALID_ARGUMENT,
            "one SetParams stream carries one version",
        ),
        (
            "SetParams",
            [
                replay_pb2.ParamsPiece(
                    version=9, total_bytes=1, data=b"x", metadata={str(i): "v" for i in range(100)}
                )
            ],
            grpc.StatusCode.INVALID_ARGUMENT,
            "metadata may hold 64 entries",
        ),
        (
            "ReportEpisodes",
            replay_pb2.ReportEpisodesRequest(episodes=[replay_pb2.Episode()] * 20_000),
            grpc.StatusCode.INVALID_ARGUMENT,
            "at most 10000 episodes",
        ),
        (
            "ReportEpisodes",
            replay_pb2.ReportEpisodesRequest(status=replay_pb2.ActorStatus(name="x" * 10_000)),
            grpc.StatusCode.INVALID_ARGUMENT,
            "actor name",
        ),
        (
            "InsertStream",
            [replay_pb2.InsertRequest(table="experience", episode_id=1, steps=2**30)],
            grpc.StatusCode.INVALID_ARGUMENT,
            "at most 65536 steps",
        ),
        (
            "InsertStream",
            [
                replay_pb2.InsertRequest(
                    table="experience", episode_id=1, steps=1, items=list(range(100_000))
                )
            ],
            grpc.StatusCode.INVALID_ARGUMENT,
            "100000 items",
        ),
        (
            "Reset",
            replay_pb2.ResetRequest(table="x" * 1_000_000),
            grpc.StatusCode.NOT_FOUND,
            "no table",
        ),
    ]
    with grpc.insecure_channel(
        server.address, options=[("grpc.max_send_message_length", -1)]
    ) as channel:
        stub = replay_pb2_grpc.ReplayStub(channel)
        for method, request, code, message in hostile:
            start = time.monotonic()
            try:
                answer = getattr(stub, method)(
                    iter(request) if isinstance(request, list) else request,
                    metadata=metadata,
                    timeout=10,
                )
                if method in ("SampleStream", "InsertStream"):
                    answer = next(iter(answer))
                got, details = grpc.StatusCode.OK, ""
            except grpc.RpcError as error:
                got, details = error.code(), error.details()
            assert time.monotonic() - start < 1.0, method
            if code is None:  # a NaN timeout is taken as none: the batch comes
                assert got == grpc.StatusCode.OK, details
                continue
            assert got == code and message in details, (method, got, details)
            assert len(details) < 1000
    with ReplayClient(server.address, security=Security(token=tokens["learner"])) as client:
        after = client.server_info()
        assert client.get_params(0)[:2] == (5, b"weights")  # the params as they were
    assert (after.tables[0].size, after.tables[0].inserts) == (
        before.tables[0].size,
        before.tables[0].inserts,
    )
    assert proc_rss_bytes(server.process.pid) - rss < 50 << 20


RPCS = {
    "InsertStream": (True, True),
    "SampleStream": (True, True),
    "ServerInfo": (False, False),
    "Reset": (False, False),
    "Checkpoint": (False, False),
    "SetParams": (True, False),
    "GetParams": (False, True),
    "ReportEpisodes": (False, False),
}
VALID = {
    "InsertStream": chunk(5).SerializeToString(),
    "SampleStream": replay_pb2.SampleRequest(
        table="experience", batch_size=4, batches=2, credit=8
    ).SerializeToString(),
    "ServerInfo": b"",
    "Reset": replay_pb2.ResetRequest(table="nope").SerializeToString(),
    "Checkpoint": b"",
    "SetParams": replay_pb2.ParamsPiece(version=3, total_bytes=2, data=b"ab").SerializeToString(),
    "GetParams": replay_pb2.GetParamsRequest(newer_than=1).SerializeToString(),
    "ReportEpisodes": replay_pb2.ReportEpisodesRequest(
        episodes=[replay_pb2.Episode(actor="a", score=3)]
    ).SerializeToString(),
}


def mutated(data: st.DataObject, method: str) -> bytes:
    valid = bytearray(VALID[method])
    if not valid or data.draw(st.booleans()):
        return data.draw(st.binary(max_size=512))
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(valid) - 1))
        valid[i] = data.draw(st.integers(0, 255))
    return bytes(valid)


# make test: the same 300 examples every run; `make fuzz`: FUZZ_EXAMPLES new random ones
FUZZ_RANDOM = os.environ.get("FLAPPY_DIST_FUZZ") == "random"
FUZZ_EXAMPLES = int(os.environ.get("FLAPPY_DIST_FUZZ_EXAMPLES", "300"))


@pytest.mark.slow
@settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=not FUZZ_RANDOM, database=None)
@given(data=st.data())
def test_random_and_mutated_requests_always_get_a_status_and_the_server_stays_up(locked, data):
    server, tokens = locked
    method = data.draw(st.sampled_from(sorted(RPCS)))
    streaming_in, streaming_out = RPCS[method]
    messages = [
        mutated(data, method) for _ in range(data.draw(st.integers(1, 3)) if streaming_in else 1)
    ]
    metadata = [("authorization", f"Bearer {tokens['learner']}")]
    channel = _fuzz_channel(server.address)
    path = f"/flappy_dist.v1.Replay/{method}"
    kind = {
        (False, False): channel.unary_unary,
        (False, True): channel.unary_stream,
        (True, False): channel.stream_unary,
        (True, True): channel.stream_stream,
    }[RPCS[method]]
    rpc = kind(path, request_serializer=None, response_deserializer=None)
    try:
        answer = rpc(iter(messages) if streaming_in else messages[0], metadata=metadata, timeout=15)
        if streaming_out:
            for _, _ in zip(range(3), answer, strict=False):
                pass
            answer.cancel()
    except grpc.RpcError as error:
        assert error.code() not in (
            grpc.StatusCode.UNAVAILABLE,
            grpc.StatusCode.DEADLINE_EXCEEDED,
        ), (method, error.code(), error.details())
    assert server.process.poll() is None


_CHANNELS = {}


def _fuzz_channel(address: str) -> grpc.Channel:
    if address not in _CHANNELS:
        _CHANNELS[address] = grpc.insecure_channel(address)
    return _CHANNELS[address]


def test_the_fuzzed_server_still_serves(locked):
    """After everything above (in this module's order), the server answers as before."""
    server, tokens = locked
    with ReplayClient(server.address, security=Security(token=tokens["learner"])) as client:
        assert client.health() == "SERVING"
        assert client.server_info().tables[0].name == "experience"
        writer = Writer(client, "experience")
        writer.begin_episode(step_obs(0))
        writer.step(0, 0.0, True, step_obs(1))
        writer.close()
        assert writer.items_confirmed == 1


@pytest.mark.full
def test_an_actor_with_an_unknown_token_stops_with_the_reason(locked):
    server, tokens = locked
    actor = flappy_dist(
        "actor",
        "--server",
        server.address,
        "--config",
        "tests/tiny.yaml",
        env={**os.environ, "FLAPPY_DIST_TOKEN": tokens["actor"] + "-not-mine"},
    )
    assert actor.returncode == 1 and "Traceback" not in actor.stderr
    assert "UNAUTHENTICATED: TableSignature: unknown token" in actor.stderr  # its first call
