"""The episodes actors report: the newest kept for ServerInfo, and the scores of each
exploration rung (the temperature an episode's env played at)."""

import collections
import math
import threading

from flappy_dist.proto import replay_pb2

RECENT = 100  # episodes kept
RUNG_RECENT = 20  # scores kept per rung
MAX_RUNGS = 256  # temperatures tracked at most (the rarest seen go first)
MAX_TEXT = 256  # longest actor name or cause accepted


class EpisodeLog:
    def __init__(self):
        self._lock = threading.Lock()
        self._recent: collections.deque = collections.deque(maxlen=RECENT)
        self._rungs: dict[float, tuple[int, collections.deque]] = {}  # (episodes, recent scores)
        self.reported = 0

    def add(self, episodes) -> None:
        """Keep ``episodes`` (replay_pb2.Episode); ValueError names a malformed one."""
        for e in episodes:
            if len(e.actor) > MAX_TEXT or len(e.cause) > MAX_TEXT:
                raise ValueError(
                    f"an episode's actor or cause is longer than {MAX_TEXT} characters"
                )
            if not (math.isfinite(e.exploration) and e.exploration >= 0):
                raise ValueError(
                    f"an episode's exploration must be a temperature >= 0, got {e.exploration}"
                )
        with self._lock:
            self._recent.extend(episodes)
            self.reported += len(episodes)
            for e in episodes:
                self._add_to_rung(round(e.exploration, 6), e.score)

    def _add_to_rung(self, temperature: float, score: int) -> None:
        count, scores = self._rungs.get(temperature, (0, None))
        if scores is None:
            if len(self._rungs) >= MAX_RUNGS:  # a decaying temperature makes a new one often
                del self._rungs[min(self._rungs, key=lambda t: self._rungs[t][0])]
            scores = collections.deque(maxlen=RUNG_RECENT)
        scores.append(score)
        self._rungs[temperature] = (count + 1, scores)

    def info(self) -> tuple[int, list, list]:
        """(reported, recent episodes oldest first, RungScores hottest first)."""
        with self._lock:
            rungs = [
                replay_pb2.RungScores(
                    exploration=temperature,
                    episodes=count,
                    recent=len(scores),
                    recent_mean_score=sum(scores) / len(scores),
                    recent_max_score=max(scores),
                )
                for temperature, (count, scores) in sorted(self._rungs.items(), reverse=True)
            ]
            return self.reported, list(self._recent), rungs
