"""Who may call what on a replay server: bearer tokens with roles.

The server reads an auth file (``flappy-dist server --auth-file FILE``), YAML mapping each role
to the SHA-256 hashes of its tokens::

    actor:
      - sha256:9f86d08188...
    learner:
      - sha256:60303ae22b...
    viewer: []

A token may expire: ``- {hash: sha256:..., expires: 2027-01-31T00:00:00Z}`` (a date or a time;
UTC unless it names a zone). From then on it is refused, and its open calls end within the
server's auth poll (process.py). ``flappy-dist token new --role actor [--expires WHEN]``
prints a new token and the line to add. Clients send the
token as gRPC metadata ``authorization: Bearer <token>``. The server keeps hashes only, compares
them in constant time, and never logs a token. Health checks need no token (probes). The server
reads the file again on SIGHUP and when it changes (process.py): a removed token is
refused from its next call, and the calls it has open are ended.
"""

import dataclasses
import datetime
import hashlib
import hmac
import pathlib
import secrets
import time

import yaml

from flappy_dist.replay.protocol import HEALTH_SERVICE, SERVICE, TOKEN_METADATA

VIEWER = {"ServerInfo", "TableSignature"}
ACTOR = {"InsertStream", "GetParams", "ReportEpisodes", "TableSignature"}
LEARNER = (
    ACTOR
    | VIEWER
    | {
        "SampleStream",
        "SetParams",
        "Checkpoint",
        "Reset",
        "MutatePriorities",
        "MutatePrioritiesStream",
    }
)
ROLES = {"actor": ACTOR, "learner": LEARNER, "viewer": VIEWER}
PREFIX = "sha256:"


class AuthError(ValueError):
    """An auth file that cannot be read or holds something that is not a role's token hash."""


def token_hash(token: str) -> str:
    return PREFIX + hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    return secrets.token_urlsafe(32)


@dataclasses.dataclass(frozen=True)
class Verdict:
    """What the server decided about one call: ``code`` is None when it may go ahead."""

    role: str | None
    code: str | None  # "UNAUTHENTICATED" or "PERMISSION_DENIED"
    message: str
    digest: str | None = None  # the token's hash (never the token), once it is known


def expiry_time(value, where: str) -> float:
    """An ``expires:`` value (a YAML date or time, or its ISO text; UTC unless it names a
    zone) as a Unix time; AuthError naming ``where`` for anything else."""
    if isinstance(value, str):
        try:
            value = datetime.datetime.fromisoformat(value)
        except ValueError:
            value = None
    if isinstance(value, datetime.date) and not isinstance(value, datetime.datetime):
        value = datetime.datetime.combine(value, datetime.time())
    if not isinstance(value, datetime.datetime):
        raise AuthError(f"{where}: expires must be a date or time like 2027-01-31T00:00:00Z")
    if value.tzinfo is None:
        value = value.replace(tzinfo=datetime.timezone.utc)
    return value.timestamp()


class Roles:
    """The tokens' hashes of each role and when each expires (None: never), and the check of
    one call."""

    def __init__(self, tokens: list[tuple[str, str, float | None]]):
        self._tokens = [(role, digest.encode(), expires) for role, digest, expires in tokens]
        self._expiry = {digest: expires for _, digest, expires in tokens}
        self.role_of_digest = {digest: role for role, digest, _ in tokens}

    def holds(self, digest: str, role: str) -> bool:
        """Is the token of ``digest`` one of ``role``'s, and not expired?"""
        expires = self._expiry.get(digest)
        return self.role_of_digest.get(digest) == role and not _past(expires)

    def counts(self) -> str:
        """Tokens per role, as words for a log line (never a token or a hash); expired
        ones apart."""
        per_role = {role: 0 for role in ROLES}
        expired = 0
        for digest, role in self.role_of_digest.items():
            if _past(self._expiry[digest]):
                expired += 1
            else:
                per_role[role] += 1
        words = ", ".join(f"{role} {n}" for role, n in per_role.items())
        return words + (f", {expired} expired" if expired else "")

    @classmethod
    def load(cls, path) -> "Roles":
        path = pathlib.Path(path)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except OSError as error:
            raise AuthError(f"cannot read auth file {path}: {error.strerror}") from None
        except yaml.YAMLError as error:
            raise AuthError(f"auth file {path} is not valid YAML: {error}") from None
        if not isinstance(data, dict):
            raise AuthError(f"auth file {path}: expected a mapping of roles, got {data!r}")
        tokens = []
        for role, found in data.items():
            if role not in ROLES:
                raise AuthError(f"auth file {path}: unknown role {role!r}; roles: {sorted(ROLES)}")
            found = found or []
            entries = [_entry(e) for e in found] if isinstance(found, list) else [None]
            if None in entries:
                raise AuthError(
                    f"auth file {path}: {role} must list token hashes like 'sha256:<64 hex>', "
                    "or {hash: 'sha256:<64 hex>', expires: DATE} (from `flappy-dist token new "
                    "--role ROLE`)"
                )
            for digest, expires in entries:
                where = f"auth file {path}: a token of {role}"
                tokens.append((role, digest, expiry_time(expires, where) if expires else None))
        return cls(tokens)

    def role_of(self, token: str) -> tuple[str | None, float | None]:
        """The token's role (None if unknown) and when it expires (None: never); every hash
        is compared, in constant time."""
        presented = token_hash(token).encode()
        found = (None, None)
        for role, stored, expires in self._tokens:
            if hmac.compare_digest(presented, stored) and found[0] is None:
                found = (role, expires)
        return found

    def check(self, method: str, metadata) -> Verdict:
        """May a call of ``method`` ('/flappy_dist.v1.Replay/InsertStream') with these
        metadata go ahead?"""
        service, _, name = method.strip("/").partition("/")
        if service == HEALTH_SERVICE:
            return Verdict(None, None, "health checks are open")
        values = [v for k, v in metadata if k == TOKEN_METADATA]
        if not values or not str(values[0]).startswith("Bearer "):
            return Verdict(
                None,
                "UNAUTHENTICATED",
                f"{name}: no token (metadata "
                f"'{TOKEN_METADATA}: Bearer <token>'): give --token-file or FLAPPY_DIST_TOKEN",
            )
        token = str(values[0])[len("Bearer ") :]
        role, expires = self.role_of(token)
        if role is None:
            return Verdict(None, "UNAUTHENTICATED", f"{name}: unknown token")
        if _past(expires):
            when = datetime.datetime.fromtimestamp(expires, datetime.timezone.utc)
            return Verdict(
                None,
                "UNAUTHENTICATED",
                f"{name}: the token expired at {when:%Y-%m-%d %H:%M:%S} UTC: ask for a new one",
            )
        if service != SERVICE or name not in ROLES[role]:
            return Verdict(role, "PERMISSION_DENIED", f"{name}: the {role} role may not call it")
        return Verdict(role, None, "", token_hash(token))


def _past(expires: float | None) -> bool:
    return expires is not None and time.time() >= expires


def _entry(value) -> tuple[str, object] | None:
    """(hash, its expires value or None) of an auth file's entry; None if malformed."""
    if isinstance(value, dict) and set(value) <= {"hash", "expires"} and "expires" in value:
        return (value.get("hash"), value["expires"]) if _is_hash(value.get("hash")) else None
    return (value, None) if _is_hash(value) else None


def _is_hash(value) -> bool:
    if not isinstance(value, str) or not value.startswith(PREFIX):
        return False
    digest = value[len(PREFIX) :]
    return len(digest) == 64 and all(c in "0123456789abcdef" for c in digest)


def auth_entry(digest: str, expires: datetime.datetime | None = None):
    """A token's entry in the auth file: its hash, or its hash and expiry."""
    if expires is None:
        return digest
    return {"hash": digest, "expires": expires.astimezone(datetime.timezone.utc)}


def add_token(path, role: str, entry) -> None:
    """Add a token's ``entry`` (``auth_entry``) under ``role`` in the auth file at ``path``
    (made if it is new)."""
    path = pathlib.Path(path)
    data = {}
    if path.exists():
        Roles.load(path)  # refuses a malformed file before it is rewritten
        data = yaml.safe_load(path.read_text()) or {}
    data.setdefault(role, [])
    data[role] = [*(data[role] or []), entry]
    path.write_text(yaml.safe_dump(data, sort_keys=True))
