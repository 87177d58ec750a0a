"""The replay server's commands: server, checkpoint, health, stats, token and certs."""

import ipaddress
import os
import signal
import threading

from flappy_dist.children import set_on_signals
from flappy_dist.cli.options import (
    TOKEN_ENV,
    CommandError,
    add_config_arguments,
    add_json_argument,
    add_server_arguments,
    client_security,
    expiry,
    port_number,
    positive_int,
)


def serve(args) -> int:
    from flappy_dist.config import replay_config
    from flappy_dist.replay.server.process import PortTaken, ReplayServer, TlsFiles

    problem = server_flags_problem(args)
    if problem:
        raise CommandError(problem, 2)
    try:
        replay = replay_config(args.config, args.set)
        server = ReplayServer(
            replay.tables,
            args.host,
            args.port,
            limits=replay.limits,
            max_message_bytes=args.max_message_mb << 20,
            checkpoint_dir=args.checkpoint_dir,
            checkpoint_every_s=args.checkpoint_every_seconds or replay.limits.checkpoint_every_s,
            auth_file=args.auth_file,
            tls=TlsFiles(args.tls_cert, args.tls_key, args.tls_client_ca)
            if args.tls_cert
            else None,
            control_port=args.control_port,
            log=lambda line: print(line, flush=True),
        )
    except PortTaken as error:
        flag = "--port" if error.port == args.port else "--control-port"
        raise CommandError(f"{error}{holder_of(args.host, error.port, flag)}", 2) from None
    except OSError as error:
        raise CommandError(str(error), 2) from None
    metrics = None
    if args.metrics_port is not None:
        from flappy_dist.replay.server.metrics import serve_metrics

        try:
            metrics = serve_metrics(server.service.info, args.host, args.metrics_port)
        except OSError as error:
            server.stop(grace=0)
            raise CommandError(
                f"cannot serve metrics on {args.host}:{args.metrics_port}: "
                f"{error.strerror or error}",
                2,
            ) from None
    stop = threading.Event()
    set_on_signals(stop)
    signal.signal(signal.SIGHUP, lambda *_: server.reload_auth())  # tokens rotated: read them
    server.start()
    names = ", ".join(f"{t.name} (max_size {t.max_size})" for t in replay.tables)
    served = f"; metrics on http://{args.host}:{metrics.server_port}/metrics" if metrics else ""
    print(
        f"replay server listening on {server.address} (control port {server.control_port}); "
        f"tables: {names}{served}",
        flush=True,
    )
    while not stop.wait(1.0):  # a wait with a timeout: a signal that another thread took
        pass  # still runs its handler here within a second
    print("shutting down: cancelling waiting calls", flush=True)
    if metrics is not None:
        metrics.shutdown()
    server.stop(grace=args.grace)
    return 0


def holder_of(host: str, port: int, flag: str) -> str:
    """What holds a port we could not listen on, where it can be known: a flappy-dist replay
    server (it answers health there), as words to add to the error; else ""."""
    from flappy_dist.replay.client import ReplayClient
    from flappy_dist.replay.protocol import ReplayError

    address = f"{'127.0.0.1' if host in ('0.0.0.0', '::') else host}:{port}"
    try:
        with ReplayClient(address, timeout=1.0) as client:
            client.health()
    except ReplayError as error:  # health needs no token: only our TLS server refuses it
        if "uses TLS" not in str(error):
            return ""  # nothing of ours there
    return (
        f"; a flappy-dist replay server answers there (`flappy-dist stats --server {address}`"
        f" shows it): stop it, or give another {flag}"
    )


def server_flags_problem(args) -> str | None:
    """What is wrong with a server's flags, or None."""
    if args.checkpoint_every_seconds is not None and args.checkpoint_dir is None:
        return "--checkpoint-every-seconds needs --checkpoint-dir"
    if bool(args.tls_cert) != bool(args.tls_key):
        return "give --tls-cert and --tls-key together"
    if args.tls_client_ca and not args.tls_cert:
        return "--tls-client-ca (mutual TLS) needs --tls-cert and --tls-key"
    try:
        loopback = args.host == "localhost" or ipaddress.ip_address(args.host).is_loopback
    except ValueError:
        loopback = False
    if not loopback and not args.auth_file and not args.insecure:
        return (
            f"--host {args.host} opens the server to a network, and without --auth-file anyone "
            "who reaches its port may insert, sample, publish weights and empty tables. Give "
            "--auth-file (tokens: `flappy-dist token new --role actor`) and, off a trusted "
            "network, --tls-cert/--tls-key (`flappy-dist certs`); or --insecure to accept that"
        )
    return None


def add_server_parser(roles, name: str):
    server = roles.add_parser(
        name,
        help="run the replay server (tables from a config, a parameter table)",
        description="Run the replay server until SIGTERM or SIGINT.",
    )
    add_config_arguments(server)
    server.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface)",
    )
    server.add_argument(
        "--port",
        type=port_number,
        default=8000,
        help="port to listen on (default 8000; 0: any free port, printed at start)",
    )
    server.add_argument(
        "--control-port",
        type=port_number,
        default=0,
        metavar="PORT",
        help="port of the control plane: ServerInfo, checkpoints, parameters and health on a "
        "server of their own, never behind insert traffic; clients find it by themselves "
        "through --port (default 0: any free port, printed at start; publish a fixed one where "
        "a container or firewall stands between, or clients keep those calls on --port)",
    )
    server.add_argument(
        "--max-message-mb",
        type=positive_int,
        default=64,
        help="largest gRPC message, in MiB (default 64)",
    )
    server.add_argument(
        "--grace",
        type=float,
        default=5.0,
        help="seconds calls may finish in at shutdown (default 5)",
    )
    server.add_argument(
        "--metrics-port",
        type=port_number,
        metavar="PORT",
        help="serve Prometheus metrics on http://HOST:PORT/metrics (default: none)",
    )
    server.add_argument(
        "--auth-file",
        metavar="FILE",
        help="YAML of role -> token hashes (actor, learner, viewer): every call but health "
        "needs a token whose role allows it; read again on SIGHUP and when it changes (a "
        "removed token's open calls end; a bad file keeps the tokens in force) (default: no "
        "tokens; loopback only, or --insecure)",
    )
    server.add_argument(
        "--tls-cert", metavar="PEM", help="serve TLS with this certificate (default: plaintext)"
    )
    server.add_argument("--tls-key", metavar="PEM", help="the key of --tls-cert")
    server.add_argument(
        "--tls-client-ca",
        metavar="PEM",
        help="mutual TLS: clients need a certificate signed by this CA (default: not asked)",
    )
    server.add_argument(
        "--insecure",
        action="store_true",
        help="listen on a non-loopback --host without --auth-file (anyone who reaches the port "
        "may do anything)",
    )
    server.add_argument(
        "--checkpoint-dir",
        help="folder for checkpoints: the newest valid one is loaded at start, "
        "one is written at SIGTERM/SIGINT (default: no checkpoints)",
    )
    server.add_argument(
        "--checkpoint-every-seconds",
        type=float,
        metavar="SECONDS",
        help="also write a checkpoint every SECONDS (needs --checkpoint-dir; default: the "
        "config's replay.checkpoint_every_s: 60 in cpu, 300 in paper)",
    )
    return server


def take_checkpoint(args) -> int:
    from flappy_dist.replay.client import ReplayClient

    with ReplayClient(args.server, args.timeout, client_security(args)) as client:
        print(client.checkpoint())
    return 0


def add_checkpoint_parser(roles, name: str):
    ckpt = roles.add_parser(
        name,
        help="ask a replay server to write a checkpoint now; prints its path",
        description="Ask a replay server (started with --checkpoint-dir) to write a checkpoint.",
    )
    add_server_arguments(ckpt, timeout=600.0)
    return ckpt


def health(args) -> int:
    """grpc.health.v1 Check of the replay service: exit 0 when it serves (a container probe)."""
    from flappy_dist.replay.client import ReplayClient

    with ReplayClient(args.server, args.timeout, client_security(args)) as client:
        status = client.health()
    print(f"{args.server}: {status}")
    return 0 if status == "SERVING" else 1


def add_health_parser(roles, name: str):
    probe = roles.add_parser(
        name,
        help="check that a replay server serves (grpc.health.v1): exit 0 if it does",
        description="One grpc.health.v1 Check of the replay service, for container probes: "
        "prints the status; exit 0 when SERVING, 1 otherwise.",
    )
    add_server_arguments(probe, timeout=5.0)
    return probe


def stats(args) -> int:
    from flappy_dist.replay import stats as table_stats
    from flappy_dist.replay.client import ReplayClient

    with ReplayClient(args.server, args.timeout, client_security(args)) as client:
        stop = threading.Event()
        set_on_signals(stop)
        return table_stats.show(client, args.json, args.watch, stop)


def add_stats_parser(roles, name: str):
    show = roles.add_parser(
        name,
        help="show a replay server's tables, rate limiters and parameters",
        description="Per table: size, inserts, samples, the limiter and its blocked time, "
        "stored against raw bytes; the parameter version; writers, samplers, uptime.",
    )
    add_server_arguments(show, timeout=5.0)
    add_json_argument(show)
    show.add_argument(
        "--watch",
        type=float,
        metavar="SECONDS",
        help="refresh every SECONDS with rates per second, until Ctrl-C (default: show once)",
    )
    return show


def new_token(args) -> int:
    from flappy_dist.replay.server.auth import (
        AuthError,
        add_token,
        auth_entry,
        new_token,
        token_hash,
    )

    token = new_token()
    entry = auth_entry(token_hash(token), args.expires)
    try:
        if args.auth_file:
            add_token(args.auth_file, args.role, entry)
        if args.out:
            fd = os.open(args.out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(token + "\n")
    except (AuthError, OSError) as error:  # exit 1 here, where the server's AuthError gives 2
        raise CommandError(f"{getattr(error, 'strerror', None) or error}", 1) from None
    if not args.out:
        print(
            f"token for the {args.role} role (give it to the client with --token-file or "
            f"${TOKEN_ENV}; it is stored nowhere else):\n{token}"
        )
    else:
        print(f"wrote the {args.role} token to {args.out} (mode 600)")
    line = f"  - {token_hash(token)}"
    if args.expires:
        line = f"  - {{hash: {token_hash(token)}, expires: {entry['expires']:%Y-%m-%dT%H:%M:%SZ}}}"
    if args.auth_file:
        print(f"added under {args.role}: in {args.auth_file}:\n{line}")
    else:
        print(f"add this line under `{args.role}:` in the server's --auth-file:\n{line}")
    return 0


def add_token_parser(roles, name: str):
    token = roles.add_parser(
        name,
        help="make a client token for a role, and the line of the server's auth file",
        description="`token new --role ROLE` prints a new random token and the SHA-256 line "
        "to add under ROLE in the server's --auth-file (the server keeps hashes only). Roles: "
        "actor (insert, get params, report episodes), learner (also sample, set params, "
        "checkpoint, reset, server info), viewer (server info).",
    )
    token.add_argument("action", choices=["new"], help="new: make a token")
    token.add_argument("--role", required=True, choices=["actor", "learner", "viewer"])
    token.add_argument("--out", metavar="FILE", help="write the token to FILE (mode 600)")
    token.add_argument(
        "--auth-file", metavar="FILE", help="also add its hash to this auth file (made if new)"
    )
    token.add_argument(
        "--expires",
        metavar="WHEN",
        type=expiry,
        help="the token is refused from WHEN on, an ISO date or time (2027-01-31, "
        "2027-01-31T12:00:00+01:00; UTC unless it names a zone), and its open calls end "
        "(default: it never expires)",
    )
    return token


def make_certs(args) -> int:
    from flappy_dist.replay.tls import make_certs as write_certs

    hosts = [h.strip() for h in args.hosts.split(",") if h.strip()]
    if not hosts:
        raise CommandError("--hosts needs at least one name or address", 2)
    try:
        written = write_certs(args.dir, hosts, args.days)
    except OSError as error:
        raise CommandError(f"cannot write to {args.dir}: {error.strerror}", 1) from None
    print(f"wrote {', '.join(p.name for p in written.values())} to {args.dir}")
    print(
        f"server: --tls-cert {written['server.pem']} --tls-key {written['server.key']} "
        f"[--tls-client-ca {written['ca.pem']}]\n"
        f"clients: --tls-ca {written['ca.pem']} "
        f"[--tls-cert {written['client.pem']} --tls-key {written['client.key']}]"
    )
    return 0


def add_certs_parser(roles, name: str):
    certs = roles.add_parser(
        name,
        help="make a CA, a server certificate for --hosts and a client certificate (PEM)",
        description="Write ca.pem (the CA; its key is not kept), server.pem/server.key (valid "
        "for every name and IP address of --hosts) and client.pem/client.key (for mutual TLS) "
        "into DIR.",
    )
    certs.add_argument("dir", metavar="DIR", help="folder to write the files into (made if new)")
    certs.add_argument(
        "--hosts",
        required=True,
        metavar="NAME,IP,...",
        help="the names and addresses clients reach the server by, comma-separated",
    )
    certs.add_argument(
        "--days", type=positive_int, default=365, help="days the certificates are valid (365)"
    )
    return certs
