"""Who may call what on a replay server: bearer tokens with roles.

The server reads an auth file (``flappy-dist server --auth-file FILE``), YAML mapping each role
to the SHA-256 hashes of its tokens::

    actor:
      - sha256:9f86d08188...
    learner:
      - sha256:60303ae22b...
    viewer: []

``flappy-dist token new --role actor`` prints a new token and the line to add. Clients send the
token as gRPC metadata ``authorization: Bearer <token>``. The server keeps hashes only, compares
them in constant time, and never logs a token. Health checks need no token (probes). The server
reads the file again on SIGHUP and when it changes (replay/server.py): a removed token is
refused from its next call, and the calls it has open are ended.
"""

import dataclasses
import hashlib
import hmac
import pathlib
import secrets

import yaml

from flappy_dist.replay.protocol import HEALTH_SERVICE, SERVICE, TOKEN_METADATA

VIEWER = {"ServerInfo"}
ACTOR = {"InsertStream", "GetParams", "ReportEpisodes"}
LEARNER = ACTOR | VIEWER | {"SampleStream", "SetParams", "Checkpoint", "Reset", "MutatePriorities"}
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


class Roles:
    """The tokens' hashes of each role, and the check of one call."""

    def __init__(self, hashes: dict[str, list[str]]):
        self._hashes = [(role, h.encode()) for role, found in hashes.items() for h in found]
        self.role_of_digest = {h: role for role, found in hashes.items() for h in found}

    def counts(self) -> str:
        """Tokens per role, as words for a log line (never a token or a hash)."""
        per_role = {role: 0 for role in ROLES}
        for role in self.role_of_digest.values():
            per_role[role] += 1
        return ", ".join(f"{role} {n}" for role, n in per_role.items())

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
        hashes = {}
        for role, found in data.items():
            if role not in ROLES:
                raise AuthError(f"auth file {path}: unknown role {role!r}; roles: {sorted(ROLES)}")
            found = found or []
            if not isinstance(found, list) or not all(_is_hash(h) for h in found):
                raise AuthError(
                    f"auth file {path}: {role} must list token hashes like 'sha256:<64 hex>' "
                    "(from `flappy-dist token new --role ROLE`)"
                )
            hashes[role] = found
        return cls(hashes)

    def role_of(self, token: str) -> str | None:
        """The token's role, or None; every hash is compared, in constant time."""
        presented = token_hash(token).encode()
        role = None
        for candidate, stored in self._hashes:
            if hmac.compare_digest(presented, stored) and role is None:
                role = candidate
        return role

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
        role = self.role_of(token)
        if role is None:
            return Verdict(None, "UNAUTHENTICATED", f"{name}: unknown token")
        if service != SERVICE or name not in ROLES[role]:
            return Verdict(role, "PERMISSION_DENIED", f"{name}: the {role} role may not call it")
        return Verdict(role, None, "", token_hash(token))


def _is_hash(value) -> bool:
    if not isinstance(value, str) or not value.startswith(PREFIX):
        return False
    digest = value[len(PREFIX) :]
    return len(digest) == 64 and all(c in "0123456789abcdef" for c in digest)


def add_token(path, role: str, digest: str) -> None:
    """Add a token's hash under ``role`` in the auth file at ``path`` (made if it is new)."""
    path = pathlib.Path(path)
    data = {}
    if path.exists():
        Roles.load(path)  # refuses a malformed file before it is rewritten
        data = yaml.safe_load(path.read_text()) or {}
    data.setdefault(role, [])
    data[role] = [*(data[role] or []), digest]
    path.write_text(yaml.safe_dump(data, sort_keys=True))
