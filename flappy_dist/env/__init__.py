"""The LIDAR Flappy Bird environment: reference-exact game, single and vectorised gymnasium envs."""

from gymnasium.envs.registration import register, registry

from flappy_dist.env.flappy_bird_env import FlappyBirdEnv
from flappy_dist.env.vector_env import FlappyBirdVectorEnv

ENV_ID = "flappy_dist/FlappyBird-v0"

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="flappy_dist.env.flappy_bird_env:FlappyBirdEnv",
        vector_entry_point="flappy_dist.env.vector_env:FlappyBirdVectorEnv",
    )

__all__ = ["ENV_ID", "FlappyBirdEnv", "FlappyBirdVectorEnv"]
