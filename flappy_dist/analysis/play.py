"""``flappy-dist play``: one greedy episode rendered, rays and private zone drawn, as a GIF."""

import pathlib

import numpy as np
import torch

from flappy_dist.agent.memory import FrameMemory
from flappy_dist.agent.model import MotionTransformer
from flappy_dist.agent.policy import greedy
from flappy_dist.analysis.evaluate import q_values
from flappy_dist.env import FlappyBirdEnv


@torch.no_grad()
def play(
    model: MotionTransformer,
    out: pathlib.Path,
    seed: int = 0,
    max_steps: int = 900,
    frame_skip: int = 2,
    private_zone: int | None = 15,
) -> dict:
    """Play until the episode ends or ``max_steps``; every ``frame_skip``-th frame goes in the
    GIF (30 / frame_skip frames per second). The episode is eval's first of this seed. Returns
    score, steps and how it ended."""
    try:
        from PIL import Image
    except ImportError:
        raise RuntimeError("writing a GIF needs Pillow: pip install 'flappy-dist[plot]'") from None
    env = FlappyBirdEnv(private_zone=private_zone, render_mode="rgb_array", render_lidar=True)
    obs, info = env.reset(seed=seed)
    memory = FrameMemory(1, model.config.frames)
    memory.reset(slice(None), obs[None])
    frames = [env.render()]
    steps, ended = 0, "max_steps"
    while steps < max_steps:
        action = int(greedy(q_values(model, memory.frames))[0])
        obs, _, terminated, truncated, info = env.step(action)
        memory.push(obs[None])
        steps += 1
        if steps % frame_skip == 0 or terminated or truncated:
            frames.append(env.render())
        if terminated or truncated:
            ended = info.get("crash", "limit")
            break
    images = [Image.fromarray(np.ascontiguousarray(f)) for f in frames]
    images[0].save(
        out, save_all=True, append_images=images[1:], duration=round(1000 * frame_skip / 30), loop=0
    )
    return {"score": int(info["score"]), "steps": steps, "ended": ended, "frames": len(images)}
