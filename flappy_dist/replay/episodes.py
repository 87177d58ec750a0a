"""The episodes actors report: the newest kept for ServerInfo, and who reported lately."""

import collections
import threading
import time

RECENT = 100  # episodes kept
ACTIVE_SECONDS = 60.0  # an actor that reported within this long counts as active
MAX_TEXT = 256  # longest actor name or cause accepted


class EpisodeLog:
    def __init__(self):
        self._lock = threading.Lock()
        self._recent: collections.deque = collections.deque(maxlen=RECENT)
        self._last_seen: dict[str, float] = {}
        self.reported = 0

    def add(self, episodes) -> None:
        """Keep ``episodes`` (replay_pb2.Episode); ValueError names a malformed one."""
        for e in episodes:
            if len(e.actor) > MAX_TEXT or len(e.cause) > MAX_TEXT:
                raise ValueError(
                    f"an episode's actor or cause is longer than {MAX_TEXT} characters"
                )
        now = time.monotonic()
        with self._lock:
            for e in episodes:
                self._recent.append(e)
                self._last_seen[e.actor] = now
            self.reported += len(episodes)
            stale = [a for a, seen in self._last_seen.items() if now - seen > ACTIVE_SECONDS]
            for actor in stale:
                del self._last_seen[actor]

    def info(self) -> tuple[int, int, list]:
        """(reported, active actors, recent episodes oldest first)."""
        now = time.monotonic()
        with self._lock:
            active = sum(now - seen <= ACTIVE_SECONDS for seen in self._last_seen.values())
            return self.reported, active, list(self._recent)
