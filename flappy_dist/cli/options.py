"""What the commands share: argument types, the flags of a replay client and of a config, and
the error that ends a command."""

import argparse
import datetime
import math
import os
import pathlib
import time

TOKEN_ENV = "FLAPPY_DIST_TOKEN"


class CommandError(Exception):
    """Ends a command: main prints ``flappy-dist COMMAND: MESSAGE`` and exits with ``code``
    (2: what was asked cannot be done; 1: doing it failed)."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1, got {value}")
    return value


def _finite_float(text: str, allowed, bound: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and allowed(value)):
        raise argparse.ArgumentTypeError(f"expected a number {bound}, got {text!r}")
    return value


def positive_float(text: str) -> float:
    return _finite_float(text, lambda value: value > 0, "> 0")


def nonnegative_float(text: str) -> float:
    return _finite_float(text, lambda value: value >= 0, ">= 0")


def nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value}")
    return value


def expiry(text: str) -> datetime.datetime:
    """A time to come, from an ISO date or time (UTC unless it names a zone)."""
    try:
        value = datetime.datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected an ISO date or time like 2027-01-31 or 2027-01-31T12:00:00+01:00, "
            f"got {text!r}"
        ) from None
    if value.tzinfo is None:
        value = value.replace(tzinfo=datetime.timezone.utc)
    if value.timestamp() <= time.time():
        raise argparse.ArgumentTypeError(f"{text} is past: give a time to come")
    return value


def score_limit(text: str) -> int | None:
    if text.lower() in ("none", "null"):
        return None
    return positive_int(text)


def shard(text: str) -> tuple[int, int]:
    index, sep, count = text.partition("/")
    if not (sep and index.isdigit() and count.isdigit() and 0 <= int(index) < int(count)):
        raise argparse.ArgumentTypeError(
            f"expected K/N with 0 <= K < N, like 0/8 (the first of 8 parts), got {text!r}"
        )
    return int(index), int(count)


def private_zone(text: str) -> int | None:
    if text.lower() in ("none", "null"):
        return None
    if text not in ("0", "15", "30"):
        raise argparse.ArgumentTypeError(f"expected a zone of none, 0, 15 or 30, got {text!r}")
    return int(text)


def port_number(text: str) -> int:
    if not text.isdigit() or not 0 <= int(text) < 65536:
        raise argparse.ArgumentTypeError(
            f"expected a port from 0 (any free one) to 65535, got {text!r}"
        )
    return int(text)


def address(text: str) -> str:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, like 127.0.0.1:8000, got {text!r}")
    return text


def add_json_argument(parser) -> None:
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object and nothing else on stdout"
    )


def add_server_arguments(parser, timeout: float) -> None:
    """How a client reaches a replay server: its address, the timeout, the token and TLS."""
    parser.add_argument(
        "--server",
        type=address,
        default="127.0.0.1:8000",
        help="HOST:PORT of the server (default 127.0.0.1:8000)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=timeout,
        help=f"seconds to wait for the server (default {timeout:g})",
    )
    parser.add_argument(
        "--token-file",
        metavar="FILE",
        help=f"a file holding this client's token (default: ${TOKEN_ENV}, else no token)",
    )
    parser.add_argument(
        "--tls-ca",
        metavar="PEM",
        help="connect with TLS, checking the server's certificate against this CA "
        "(default: plaintext)",
    )
    parser.add_argument(
        "--tls-cert", metavar="PEM", help="this client's certificate, for mutual TLS (default none)"
    )
    parser.add_argument("--tls-key", metavar="PEM", help="the key of --tls-cert (default none)")


def client_security(args):
    """The Security of a client command's flags (the token from --token-file, else the
    environment); ReplayError names a token file that cannot be read."""
    from flappy_dist.replay.client import Security
    from flappy_dist.replay.protocol import ReplayError

    token = os.environ.get(TOKEN_ENV) or None
    if args.token_file:
        try:
            token = pathlib.Path(args.token_file).read_text().strip()
        except OSError as error:
            raise ReplayError(
                f"cannot read --token-file {args.token_file}: {error.strerror}"
            ) from None
    return Security(token, args.tls_ca, args.tls_cert, args.tls_key)


def add_config_arguments(parser) -> None:
    from flappy_dist.config import DEFAULT

    parser.add_argument(
        "--config",
        default=DEFAULT,
        help=f"a YAML config, or the name of one in configs/: cpu, paper (default {DEFAULT}: "
        "configs/cpu.yaml, the same for every command)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one config value, e.g. --set learner.batch_size=64 (repeatable)",
    )


def load_config(args):
    """The config of --config with --set overrides; ConfigError says why not."""
    from flappy_dist.config import load

    return load(args.config, args.set)


def check_output(path_text: str) -> None:
    """Before any work: CommandError (exit 2) if no file can be written at ``path_text``."""
    folder = pathlib.Path(path_text).resolve().parent
    if pathlib.Path(path_text).is_dir():
        problem = "it is a folder (name a file in it)"
    elif not folder.is_dir():
        problem = f"the folder {folder} does not exist"
    elif not os.access(folder, os.W_OK):
        problem = f"the folder {folder} is not writable"
    else:
        return
    raise CommandError(f"cannot write {path_text}: {problem}", 2)


def time_stamped_run_dir() -> str:
    """The default run directory: runs/YYYYMMDD-HHMMSS."""
    return time.strftime("runs/%Y%m%d-%H%M%S")
