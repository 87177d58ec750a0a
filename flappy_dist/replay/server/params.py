"""The parameter table: one versioned blob (the learner's weights) with a little metadata."""

import threading
import time


class ParamStore:
    """Holds the newest blob set; readers ask for anything newer than the version they have."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self.version = 0
        self.blob = b""
        self.metadata: dict[str, str] = {}
        self._set_at: float | None = None

    def set(self, version: int, blob: bytes, metadata: dict[str, str]) -> None:
        with self._lock:
            self.version, self.blob, self.metadata = version, blob, metadata
            self._set_at = time.monotonic()

    def newer_than(self, version: int) -> tuple[int, bytes, dict[str, str]] | None:
        with self._lock:
            if self._set_at is None or self.version <= version:
                return None
            return self.version, self.blob, dict(self.metadata)

    def info(self) -> tuple[int, int, float, dict[str, str]]:
        """Version, size in bytes, age in seconds (-1: never set) and metadata."""
        with self._lock:
            age = -1.0 if self._set_at is None else time.monotonic() - self._set_at
            return self.version, len(self.blob), age, dict(self.metadata)
