"""Action choice from Q-values: Boltzmann exploration with a decaying temperature, or greedy."""

import numpy as np

from flappy_dist.config import ActorConfig


def temperature(env_steps: int, config: ActorConfig) -> float:
    """temp_init * temp_decay ** env_steps, floored at temp_min."""
    return max(config.temp_min, config.temp_init * config.temp_decay**env_steps)


def boltzmann(q: np.ndarray, temp: float, rng: np.random.Generator) -> np.ndarray:
    """One action per row of ``q`` (B, A), drawn from softmax(q / temp)."""
    logits = q / temp
    p = np.exp(logits - logits.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    return (rng.random((len(q), 1)) > np.cumsum(p, axis=1)[:, :-1]).sum(axis=1)


def greedy(q: np.ndarray) -> np.ndarray:
    return q.argmax(axis=1)
