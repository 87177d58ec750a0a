"""Episodic memory: the last T frames of each env, newest last, filled at reset with the first."""

import numpy as np


class FrameMemory:
    def __init__(self, num_envs: int, frames: int, size: int = 180):
        self.frames = np.zeros((num_envs, frames, size), dtype=np.float32)

    def reset(self, envs, obs: np.ndarray) -> None:
        """Fill the memory of ``envs`` (indices or a mask) with their first observation."""
        self.frames[envs] = np.asarray(obs, dtype=np.float32)[..., None, :]

    def push(self, obs: np.ndarray) -> None:
        """Append one observation per env, dropping the oldest."""
        self.frames[:, :-1] = self.frames[:, 1:]
        self.frames[:, -1] = obs
