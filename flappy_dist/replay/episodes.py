"""The episodes actors report: the newest kept for ServerInfo."""

import collections
import threading

RECENT = 100  # episodes kept
MAX_TEXT = 256  # longest actor name or cause accepted


class EpisodeLog:
    def __init__(self):
        self._lock = threading.Lock()
        self._recent: collections.deque = collections.deque(maxlen=RECENT)
        self.reported = 0

    def add(self, episodes) -> None:
        """Keep ``episodes`` (replay_pb2.Episode); ValueError names a malformed one."""
        for e in episodes:
            if len(e.actor) > MAX_TEXT or len(e.cause) > MAX_TEXT:
                raise ValueError(
                    f"an episode's actor or cause is longer than {MAX_TEXT} characters"
                )
        with self._lock:
            self._recent.extend(episodes)
            self.reported += len(episodes)

    def info(self) -> tuple[int, list]:
        """(reported, recent episodes oldest first)."""
        with self._lock:
            return self.reported, list(self._recent)
