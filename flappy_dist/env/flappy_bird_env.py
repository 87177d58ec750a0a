"""``FlappyBirdEnv``: one bird that sees only its 180-ray LIDAR (id flappy_dist/FlappyBird-v0)."""

import operator

import gymnasium
import numpy as np

from flappy_dist.env.constants import LIDAR_RAYS, check_private_zone
from flappy_dist.env.game import CRASH_CAUSES, FlappyBirdGame
from flappy_dist.env.lidar import lidar_observation
from flappy_dist.env.render import render_frame

RENDER_MODES = ("rgb_array",)


def _is_action(action) -> bool:
    try:
        return operator.index(action) in (0, 1)  # ints, NumPy integers and 0-d integer arrays
    except TypeError:
        return False


def check_score_limit(score_limit) -> int | None:
    if score_limit is not None and (
        isinstance(score_limit, bool)
        or not isinstance(score_limit, (int, np.integer))
        or score_limit < 1
    ):
        raise ValueError(
            f"score_limit={score_limit!r} is not valid: use None (no limit) or an int >= 1"
        )
    return score_limit


def check_render_mode(render_mode) -> str | None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode={render_mode!r} is not supported: use None or 'rgb_array'")
    return render_mode


def observation_space() -> gymnasium.spaces.Box:
    return gymnasium.spaces.Box(0.0, 1.0, shape=(LIDAR_RAYS,), dtype=np.float32)


class FlappyBirdEnv(gymnasium.Env):
    """Flappy Bird with a LIDAR observation and the paper's reward shaping.

    Observation: 180 LIDAR distances / 196 px, float32 in [0, 1], rays from straight up to
    straight down in 1-degree steps, turned with the bird's pitch. Actions: 0 idle, 1 flap.
    Rewards (highest priority first): crash -1 (terminates), above the screen -0.5, pipe passed
    +1, private zone -0.5 (a reading under the zone radius), alive +0.1.

    Args:
        private_zone: None (no penalty), 0, 15 (default, the paper's best) or 30 (the value
            flappy-bird-gymnasium 0.4.0 hard-codes); the radius is (34 + private_zone) / 2 px.
        score_limit: truncate the episode once this many pipes are passed (None: never).
        render_mode: None or "rgb_array".
        render_lidar: draw the rays and the private zone in rendered frames.

    ``info`` holds ``score`` (pipes passed) and, when a crash ends the episode, ``crash``:
    "upper_pipe", "lower_pipe" or "ground".
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 30}

    def __init__(
        self,
        private_zone: int | None = 15,
        score_limit: int | None = None,
        render_mode: str | None = None,
        render_lidar: bool = False,
    ):
        self.private_zone = check_private_zone(private_zone)
        self.score_limit = check_score_limit(score_limit)
        self.render_mode = check_render_mode(render_mode)
        self.render_lidar = render_lidar
        self.observation_space = observation_space()
        self.action_space = gymnasium.spaces.Discrete(2)
        self.game = FlappyBirdGame(1, self.private_zone, self.score_limit)
        self._rngs = [None]
        self._episode_over = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._rngs[0] = self.np_random
        self.game.reset([0], self._rngs)
        self._episode_over = False
        return lidar_observation(self.game.distances[0]), {"score": 0}

    def step(self, action):
        if not _is_action(action):
            raise ValueError(f"invalid action {action!r}: expected 0 (idle) or 1 (flap)")
        if self._episode_over:
            raise RuntimeError(
                "step() called after the episode ended (or before the first reset()): "
                "call reset() first"
            )
        reward, terminated, truncated, crash = self.game.step(np.array([action]), self._rngs)
        terminated, truncated = bool(terminated[0]), bool(truncated[0])
        self._episode_over = terminated or truncated
        info = {"score": int(self.game.score[0])}
        if terminated:
            info["crash"] = CRASH_CAUSES[crash[0]]
        obs = lidar_observation(self.game.distances[0])
        return obs, float(reward[0]), terminated, truncated, info

    def render(self):
        if self.render_mode == "rgb_array":
            return render_frame(self.game, 0, self.render_lidar)
        return None
