"""The fleet of actors that write to a server: what each last said of itself (its report,
every few seconds) and how many insert streams it holds open."""

import dataclasses
import threading
import time

FORGET_S = 300.0  # an actor silent this long, with no stream open, leaves the list
RATE_WINDOW_S = 5.0  # env steps/s is measured over at least this long
MAX_ACTORS = 10_000  # names kept at most (the oldest silent ones go first)


@dataclasses.dataclass
class _Actor:
    name: str
    host: str = ""
    envs: int = 0
    env_steps: int = 0
    param_version: int = 0
    episodes: int = 0
    rate: float = 0.0
    streams: int = 0
    reconnects: int = 0
    chunks_resent: int = 0
    last_seen: float = 0.0
    mark: tuple[float, int] | None = None  # (time, env_steps) where the rate window began


def peer_host(peer: str) -> str:
    """The address of a gRPC peer string: 'ipv4:10.0.0.2:51234' -> '10.0.0.2'."""
    kind, _, rest = peer.partition(":")
    if kind == "ipv6":
        return rest.rpartition(":")[0].strip("[]").replace("%5B", "").replace("%5D", "")
    if kind == "ipv4":
        return rest.rpartition(":")[0]
    return peer


class Fleet:
    def __init__(self):
        self._lock = threading.Lock()
        self._actors: dict[str, _Actor] = {}
        self._forgot_at = 0.0  # the silent are looked for every RATE_WINDOW_S, not per report

    def _get(self, name: str, now: float) -> _Actor:
        actor = self._actors.get(name)
        if actor is None:
            if len(self._actors) >= MAX_ACTORS:
                self._forget(now, force=True)
            actor = self._actors[name] = _Actor(name, last_seen=now)
        return actor

    def report(self, status, peer: str) -> None:
        """An actor's report (a replay_pb2.ActorStatus) arrived from ``peer``."""
        now = time.monotonic()
        with self._lock:
            actor = self._get(status.name, now)
            actor.host = peer_host(peer)
            actor.envs, actor.param_version = status.envs, status.param_version
            actor.episodes, actor.env_steps = status.episodes, status.env_steps
            actor.reconnects, actor.chunks_resent = status.reconnects, status.chunks_resent
            actor.last_seen = now
            if actor.mark is None or status.env_steps < actor.mark[1]:  # new, or restarted
                actor.mark, actor.rate = (now, status.env_steps), 0.0
            elif now - actor.mark[0] >= RATE_WINDOW_S:
                actor.rate = (status.env_steps - actor.mark[1]) / (now - actor.mark[0])
                actor.mark = (now, status.env_steps)
            if now - self._forgot_at >= RATE_WINDOW_S:
                self._forget(now)
                self._forgot_at = now

    def stream_opened(self, name: str) -> None:
        with self._lock:
            self._get(name, time.monotonic()).streams += 1

    def stream_closed(self, name: str) -> None:
        with self._lock:
            actor = self._actors.get(name)
            if actor is not None:
                actor.streams -= 1

    def _forget(self, now: float, force: bool = False) -> None:
        silent = [a for a in self._actors.values() if not a.streams]
        silent.sort(key=lambda a: a.last_seen)
        for actor in silent:
            if force or now - actor.last_seen > FORGET_S:
                del self._actors[actor.name]
                force = False

    def active(self, within_s: float) -> int:
        """Actors that reported within the last ``within_s`` seconds."""
        now = time.monotonic()
        with self._lock:
            return sum(now - a.last_seen <= within_s for a in self._actors.values())

    def info(self) -> list[dict]:
        """The ActorStatus fields of each actor, by name."""
        now = time.monotonic()
        with self._lock:
            return [
                {
                    "name": a.name,
                    "host": a.host,
                    "envs": a.envs,
                    "env_steps": a.env_steps,
                    "param_version": a.param_version,
                    "episodes": a.episodes,
                    "env_steps_per_second": a.rate,
                    "last_seen_seconds": now - a.last_seen,
                    "streams": a.streams,
                    "reconnects": a.reconnects,
                    "chunks_resent": a.chunks_resent,
                }
                for a in sorted(self._actors.values(), key=lambda a: a.name)
            ]
