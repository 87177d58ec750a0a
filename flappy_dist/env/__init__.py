"""The LIDAR Flappy Bird environment: reference-exact game, single and vectorised gymnasium envs.

The game and its LIDAR need numpy and numba only (a core install's ``bench replay`` plays it);
the gymnasium envs come with gymnasium (``flappy-dist[train]``), loaded when first named.
"""

import importlib

ENV_ID = "flappy_dist/FlappyBird-v0"
_ENVS = {
    "FlappyBirdEnv": "flappy_dist.env.flappy_bird_env",
    "FlappyBirdVectorEnv": "flappy_dist.env.vector_env",
}

try:
    from gymnasium.envs.registration import register, registry
except ModuleNotFoundError:  # a core install: gymnasium.make cannot be asked for the env
    registry = None
if registry is not None and ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="flappy_dist.env.flappy_bird_env:FlappyBirdEnv",
        vector_entry_point="flappy_dist.env.vector_env:FlappyBirdVectorEnv",
    )


def __getattr__(name: str):
    if name in _ENVS:
        return getattr(importlib.import_module(_ENVS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ENV_ID", "FlappyBirdEnv", "FlappyBirdVectorEnv"]
