"""Actors on other hosts: a server, a learner and 3 actors, each in a network namespace of its
own, joined by veth pairs to a bridge (in a namespace of its own too), reaching the server by
its address over TLS with a token per role, for a short training on tests/tiny.yaml.

The kernel here has no netem, so the links are made bad with what there is: actor 1's link is
slow (tc tbf, 5 Mbit/s both ways), actor 3 reaches the server through tests/delay_proxy.py in
its own namespace (50 ms each way, 2% of reads stalled 200 ms as a lost segment would be), and then
actor 3's link is cut (ip link set down) for 15 s and restored. Only addresses inside the
namespaces this test made are used; they are deleted at the end, also on failure.
"""

import json
import os
import subprocess
import sys
import time

import pytest
from replay_helpers import require

from flappy_dist.lab import Hosts
from flappy_dist.lab import missing as lab_missing

HOSTS = ("server", "learner", "actor1", "actor2", "actor3")
PORT = 8000  # inside the server's own namespace nothing else listens
PROXY_PORT = 9000  # in actor 3's namespace
CONFIG = "tests/tiny.yaml"


pytestmark = pytest.mark.slow


@pytest.fixture(autouse=True)
def namespaces():
    why = lab_missing()
    require(not why, why)


@pytest.fixture
def lab():
    made = Hosts(f"fd{os.getpid() % 100000}", HOSTS, net=os.getpid() % 200 + 20)
    try:
        yield made
    finally:
        made.close()


def stats(lab: Hosts, host: str, server: str, secure: list[str]) -> dict:
    """``flappy-dist stats --json`` run on ``host`` against ``server``."""
    shown = subprocess.run(
        [*lab.prefix(host), sys.executable, "-m", "flappy_dist", "stats", "--server", server]
        + ["--json", "--timeout", "5", *secure],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert shown.returncode == 0, shown.stderr
    return json.loads(shown.stdout)


def test_actors_on_three_hosts_ride_out_a_slow_link_a_delayed_one_and_a_cut(lab, tmp_path):
    server = f"{lab.address['server']}:{PORT}"
    processes, logs = [], {}

    def start(host: str, name: str, *args: str) -> subprocess.Popen:
        logs[name] = tmp_path / f"{name}.log"
        process = lab.run(host, list(args), open(logs[name], "w"))  # noqa: SIM115
        processes.append(process)
        return process

    def log(name: str) -> str:
        return logs[name].read_text()

    flappy = [sys.executable, "-m", "flappy_dist"]
    keys = tmp_path / "keys"  # TLS for the server's address (and the proxy's), a token per role
    hosts = f"{lab.address['server']},127.0.0.1"
    subprocess.run([*flappy, "certs", str(keys), "--hosts", hosts], check=True, timeout=60)
    for role in ("learner", "actor", "viewer"):
        made = [*flappy, "token", "new", "--role", role, "--auth-file", str(keys / "auth.yaml")]
        made += ["--out", str(keys / f"{role}.token")]
        subprocess.run(made, check=True, timeout=60, stdout=subprocess.DEVNULL)

    def secure(role: str) -> list[str]:
        return ["--tls-ca", str(keys / "ca.pem"), "--token-file", str(keys / f"{role}.token")]

    lab.slow("actor1", "5mbit")  # a slow link: actor 1's, both ways
    try:
        start(
            "server",
            "server",
            *flappy,
            "server",
            "--config",
            CONFIG,
            "--host",
            lab.address["server"],
            "--port",
            str(PORT),
            "--auth-file",
            str(keys / "auth.yaml"),
            "--tls-cert",
            str(keys / "server.pem"),
            "--tls-key",
            str(keys / "server.key"),
        )
        start(
            "actor3",
            "proxy",
            sys.executable,
            "tests/delay_proxy.py",
            f"127.0.0.1:{PROXY_PORT}",
            server,
            "--delay",
            "0.05",
            "--loss",
            "0.02",
        )
        actors = {
            "actor1": server,
            "actor2": server,
            "actor3": f"127.0.0.1:{PROXY_PORT}",  # through the delaying proxy
        }
        for i, (host, address) in enumerate(actors.items()):
            start(
                host,
                host,
                *flappy,
                "actor",
                "--server",
                address,
                "--config",
                CONFIG,
                "--seed",
                str(100 * i),
                "--timeout",
                "60",
                *secure("actor"),
            )
        learner = start(
            "learner",
            "learner",
            *flappy,
            "learner",
            "--server",
            server,
            "--config",
            CONFIG,
            "--run-dir",
            str(tmp_path / "run"),
            "--set",
            "learner.train_steps=1000000",
            "--timeout",
            "60",
            *secure("learner"),
        )

        def fleet(info) -> dict:
            return {a["host"]: a for a in info["actors"]}

        def train_step(info) -> int:
            return int(info["params"]["metadata"].get("train_step", "0"))

        deadline = time.monotonic() + 180
        while True:
            info = stats(lab, "learner", server, secure("viewer"))
            playing = [a for a in info["actors"] if a["env_steps"] > 0]
            if len(playing) == 3 and train_step(info) > 20:
                break
            assert time.monotonic() < deadline, (info, log("learner"), log("actor3"))
            time.sleep(2)
        hosts = fleet(info)
        assert set(hosts) == {lab.address[h] for h in actors}  # each seen from its own host
        assert info["writers"] == 3 and info["samplers"] == 1
        assert info["auth"]["tokens"] and info["auth"]["tls"]

        cut = lab.address["actor3"]
        before = hosts[cut]["env_steps"]
        lab.link("actor3", "down")
        cut_at, samples = time.monotonic(), []
        while time.monotonic() - cut_at < 15:
            samples.append((time.monotonic(), stats(lab, "learner", server, secure("viewer"))))
            time.sleep(1)
        lab.link("actor3", "up")
        during = samples[-1][1]
        assert fleet(during)[cut]["last_seen_seconds"] > 10  # stats shows it gone
        for host in ("actor1", "actor2"):  # the others never stalled
            seen = [fleet(info)[lab.address[host]] for _, info in samples]
            assert seen[-1]["env_steps"] > seen[0]["env_steps"], host
            assert all(s["last_seen_seconds"] < 6 for s in seen), (host, seen)
        steps = [train_step(info) for _, info in samples]
        assert steps[-1] > steps[0], steps  # the learner kept training

        deadline = time.monotonic() + 90
        while True:  # actor 3 comes back by itself
            info = stats(lab, "learner", server, secure("viewer"))
            back = fleet(info)[cut]
            if back["env_steps"] > before + 100 and back["last_seen_seconds"] < 5:
                break
            assert time.monotonic() < deadline, (back, log("actor3"))
            time.sleep(2)
        assert back["streams"] == 1 and info["writers"] == 3
        assert all(p.poll() is None for p in processes), {n: log(n)[-2000:] for n in logs}
        assert train_step(info) > steps[-1]
        assert learner.poll() is None
    finally:
        for process in processes:
            process.terminate()
        for process in processes:
            try:
                process.wait(30)
            except subprocess.TimeoutExpired:
                process.kill()


def test_insecure_lets_a_server_listen_on_a_network_address():
    """--insecure: a server on its host's network address, tokens off, reached from another
    host (the refusal without it: test_security.py)."""
    lab = Hosts(f"fi{os.getpid() % 100000}", ("server", "client"), net=os.getpid() % 200 + 20)
    server = None
    try:
        host = lab.address["server"]
        server = subprocess.Popen(
            [*lab.prefix("server"), sys.executable, "-m", "flappy_dist"]
            + ["server", "--config", CONFIG, "--host", host, "--port", str(PORT), "--insecure"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        assert f"listening on {host}:{PORT}" in server.stdout.readline()
        probe = subprocess.run(
            [*lab.prefix("client"), sys.executable, "-m", "flappy_dist"]
            + ["health", "--server", f"{host}:{PORT}", "--timeout", "10"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert probe.returncode == 0 and "SERVING" in probe.stdout, probe.stderr
        assert stats(lab, "client", f"{host}:{PORT}", [])["auth"]["tokens"] is False
    finally:
        if server is not None:
            server.terminate()
            server.wait(30)
        lab.close()
