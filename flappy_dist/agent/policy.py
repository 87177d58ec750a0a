"""Action choice from Q-values: Boltzmann exploration, or greedy.

Two ways to set each env's temperature (``actor.exploration``):

- ``decay``: one temperature for all envs of an actor, temp_init * temp_decay ** env_steps,
  floored at temp_min (the paper's Table 4).
- ``ladder``: every env of the fleet keeps a temperature of its own for the whole run (Ape-X's
  per-actor exploration, arXiv 1803.00933, with Boltzmann temperatures instead of epsilons):
  rungs spaced geometrically from temp_init down to temp_min, and the last
  ``ladder_greedy`` rungs greedy (temperature 0). There is no dead start: from the first
  weights on, the cold rungs play nearly greedily and pass pipes, while the hot ones explore.
"""

import numpy as np

from flappy_dist.config import ActorConfig


def temperature(env_steps: int, config: ActorConfig) -> float:
    """temp_init * temp_decay ** env_steps, floored at temp_min."""
    return max(config.temp_min, config.temp_init * config.temp_decay**env_steps)


def ladder(rungs: int, config: ActorConfig) -> np.ndarray:
    """The temperatures of a fleet's ``rungs`` envs: geometric from temp_init to temp_min,
    then ``ladder_greedy`` zeros (greedy), hottest first; one rung at least explores."""
    greedy_rungs = min(config.ladder_greedy, rungs - 1)
    warm = rungs - greedy_rungs
    spacing = np.arange(warm) / max(1, warm - 1)
    temps = config.temp_init * (config.temp_min / config.temp_init) ** spacing
    return np.concatenate([temps, np.zeros(greedy_rungs)])


def fleet_rungs(envs: int, actor: int, actors: int) -> np.ndarray:
    """The rungs that actor ``actor`` of ``actors`` (each with ``envs`` envs) plays: env j
    takes rung j * actors + actor, so every actor spans the whole ladder."""
    return np.arange(envs) * actors + actor


def boltzmann(q: np.ndarray, temp, rng: np.random.Generator) -> np.ndarray:
    """One action per row of ``q`` (B, A), drawn from softmax(q / temp); ``temp`` is one
    temperature or one per row, where 0 means greedy."""
    temp = np.broadcast_to(np.asarray(temp, dtype=np.float64), (len(q),))
    cold = temp == 0
    logits = q / np.where(cold, 1.0, temp)[:, None]
    p = np.exp(logits - logits.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    drawn = (rng.random((len(q), 1)) > np.cumsum(p, axis=1)[:, :-1]).sum(axis=1)
    return np.where(cold, greedy(q), drawn)


def greedy(q: np.ndarray) -> np.ndarray:
    return q.argmax(axis=1)
