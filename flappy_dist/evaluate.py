"""Greedy evaluation: episodes batched through the vector env, or on the authors' env.

With ``envs`` slots, slot j plays episodes j, j + envs, j + 2 envs, ... until each of
``episodes`` episodes has been played exactly once: no bias towards short episodes. Episode k
is reproducible from ``seed`` and ``envs`` (the vector env seeds slot j with seed + j).
"""

import sys
import time

import numpy as np
import torch

from flappy_dist.agent.memory import FrameMemory
from flappy_dist.agent.model import MotionTransformer
from flappy_dist.agent.policy import greedy
from flappy_dist.env import FlappyBirdVectorEnv
from flappy_dist.env.game import CRASH_CAUSES, FlappyBirdGame

CAUSES = ("upper_pipe", "lower_pipe", "ground", "limit")


class Progress:
    """One self-rewriting line on stderr when it is a terminal; nothing otherwise."""

    def __init__(self, total: int, label: str):
        self.total, self.label, self.start = total, label, time.monotonic()
        self.enabled, self.last = sys.stderr.isatty(), 0.0

    def update(self, done: int, steps: int, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (now - self.last < 0.5 and not force):
            return
        self.last = now
        rate = steps / max(now - self.start, 1e-9)
        print(
            f"\r{self.label}: {done}/{self.total} episodes, {steps:,} steps, {rate:,.0f} steps/s",
            end="\n" if force else "",
            file=sys.stderr,
            flush=True,
        )


def summary(episodes: list[dict]) -> dict:
    scores = [e["score"] for e in episodes]
    return {
        "episodes": len(episodes),
        "scores": scores,
        "mean_score": float(np.mean(scores)),
        "max_score": int(max(scores)),
        "steps": int(sum(e["steps"] for e in episodes)),
        "crashes": {cause: sum(e["cause"] == cause for e in episodes) for cause in CAUSES},
        "per_episode": episodes,
    }


@torch.no_grad()
def evaluate(
    model: MotionTransformer,
    episodes: int,
    score_limit: int | None,
    seed: int = 0,
    private_zone: int | None = 15,
    envs: int = 64,
) -> dict:
    """Play ``episodes`` greedy episodes on our vector env; scores are pipes passed."""
    model.eval()
    n = min(envs, episodes)
    env = FlappyBirdVectorEnv(n, private_zone=private_zone, score_limit=score_limit)
    left = np.array([len(range(j, episodes, n)) for j in range(n)])
    played = np.zeros(n, dtype=int)
    obs, _ = env.reset(seed=seed)
    memory = FrameMemory(n, model.config.frames)
    memory.reset(slice(None), obs)
    active, starting = np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
    lengths = np.zeros(n, dtype=int)
    results: dict[int, dict] = {}
    progress, total_steps = Progress(episodes, "eval"), 0
    while active.any():
        actions = np.zeros(n, dtype=np.int64)
        q = model(torch.from_numpy(memory.frames[active])).numpy()
        actions[active] = greedy(q)
        obs, _, terminated, truncated, infos = env.step(actions)
        memory.push(obs)
        memory.reset(starting, obs[starting])  # the step after an episode's end reset it
        playing = active & ~starting
        lengths += playing
        total_steps += int(playing.sum())
        for j in np.flatnonzero(playing & (terminated | truncated)):
            cause = infos["crash"][j] if terminated[j] else "limit"
            results[j + played[j] * n] = {
                "score": int(infos["score"][j]),
                "steps": int(lengths[j]),
                "cause": cause,
            }
            played[j] += 1
            lengths[j] = 0
            active[j] = played[j] < left[j]
        starting = terminated | truncated
        progress.update(len(results), total_steps)
    progress.update(len(results), total_steps, force=True)
    return summary([results[k] for k in range(episodes)])


@torch.no_grad()
def evaluate_reference(
    model: MotionTransformer, episodes: int, score_limit: int | None, seed: int = 0
) -> dict:
    """The same on the authors' env (flappy-bird-gymnasium 0.4.0), one episode at a time,
    episode k seeded with seed + k. Its info has no crash cause: ours is found from its state."""
    import gymnasium

    try:
        import flappy_bird_gymnasium  # noqa: F401  (registers FlappyBird-v0)
    except ImportError:
        raise RuntimeError(
            "--reference needs the authors' env: pip install 'flappy-dist[paper]'"
        ) from None
    env = gymnasium.make("FlappyBird-v0", use_lidar=True, score_limit=score_limit).unwrapped
    memory = FrameMemory(1, model.config.frames)
    results, progress, total_steps = [], Progress(episodes, "eval (reference env)"), 0
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        memory.reset(slice(None), _as_ours(obs)[None])
        steps, terminated, truncated = 0, False, False
        while not (terminated or truncated):
            action = int(greedy(model(torch.from_numpy(memory.frames)).numpy())[0])
            obs, _, terminated, truncated, info = env.step(action)
            memory.push(_as_ours(obs)[None])
            steps += 1
            progress.update(k, total_steps + steps)
        total_steps += steps
        cause = _reference_cause(env) if terminated else "limit"
        results.append({"score": int(info["score"]), "steps": steps, "cause": cause})
    env.close()
    progress.update(episodes, total_steps, force=True)
    return summary(results)


def _as_ours(obs: np.ndarray) -> np.ndarray:
    """The reference's float64 LIDAR as our env gives it: clipped to [0, 1], float32."""
    return np.clip(obs, 0.0, 1.0).astype(np.float32)


def _reference_cause(env) -> str:
    """Why the authors' game ended, by our game's crash test on a copy of its state."""
    game = FlappyBirdGame(1, None, None)
    upper = sorted(env._upper_pipes, key=lambda p: p["x"])
    lower = sorted(env._lower_pipes, key=lambda p: p["x"])
    game.player_y[0] = env._player_y
    game.pipe_x[0] = [p["x"] for p in upper]
    game.upper_y[0] = [p["y"] for p in upper]
    game.lower_y[0] = [p["y"] for p in lower]
    return CRASH_CAUSES[game.crashes()[0]]
