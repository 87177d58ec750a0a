"""The steps before each crash, for the crash table (``learner.crashes``).

An actor's envs crash more and more rarely as the bird improves, and the learner's FIFO table
soon forgets the crashes it had: a table of 200,000 items holds ~12,000 steps of each of 16
envs. ``CrashRecorder`` keeps each env's last ``steps`` transitions and the ``frames - 1``
before them; when an env crashes (a terminal step, not a score limit) it writes them to the
crash table as an episode of their own, whose items are the last ``steps`` (the frames before
them stored only for their windows: ``Writer.begin_episode(first_item=...)``). Where the
episode was shorter, it is written whole from its first step, as the learner's table has it.
"""

import collections

import numpy as np


class CrashRecorder:
    def __init__(self, writer, envs: int, steps: int, frames: int):
        self.writer, self.steps = writer, steps
        keep = steps + frames - 1
        self._recent = [collections.deque(maxlen=keep) for _ in range(envs)]
        self.crashes = 0  # written

    def begin(self, env: int) -> None:
        """Env ``env`` began an episode: what it kept is another episode's."""
        self._recent[env].clear()

    def step(self, env: int, obs, action, reward, terminal: bool, next_obs) -> None:
        """One transition of env ``env`` (``obs`` before it, ``next_obs`` after); a terminal
        one writes the kept transitions to the crash table."""
        self._recent[env].append((np.array(obs), action, reward, terminal, np.array(next_obs)))
        if terminal:
            self._write(env)

    def _write(self, env: int) -> None:
        kept = self._recent[env]
        first_item = max(0, len(kept) - self.steps)
        self.writer.begin_episode(kept[0][0], env=env, first_item=first_item)
        for _, action, reward, terminal, next_obs in kept:
            self.writer.step(action, reward, terminal, next_obs, env=env)
        self.writer.end_episode(env=env)
        kept.clear()
        self.crashes += 1
