"""``FlappyBirdVectorEnv``: many birds stepped in one NumPy pass, physics and every LIDAR ray.

It returns exactly what ``gymnasium.vector.SyncVectorEnv`` over ``num_envs`` ``FlappyBirdEnv``s
returns (observations, rewards, flags and infos), with next-step autoreset: the step after an
episode ends resets that env, ignores its action and reports reward 0.
"""

import numbers

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from flappy_dist.env.constants import check_private_zone
from flappy_dist.env.flappy_bird_env import (
    RENDER_MODES,
    check_render_mode,
    check_score_limit,
    observation_space,
)
from flappy_dist.env.game import CRASH_CAUSES, FlappyBirdGame
from flappy_dist.env.lidar import lidar_observation
from flappy_dist.env.render import render_frame


class FlappyBirdVectorEnv(VectorEnv):
    """``num_envs`` independent Flappy Bird games; kwargs as for ``FlappyBirdEnv``.

    ``reset(seed=s)`` seeds env i with s + i (a list gives one seed per env), as gymnasium's
    vector envs do. Infos hold ``score`` for every env and ``crash`` where a crash ended one,
    each with its ``_key`` mask.
    """

    metadata = {
        "render_modes": list(RENDER_MODES),
        "render_fps": 30,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int,
        private_zone: int | None = 15,
        score_limit: int | None = None,
        render_mode: str | None = None,
        render_lidar: bool = False,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, numbers.Integral) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is not valid: use an int >= 1")
        self.num_envs = int(num_envs)
        self.private_zone = check_private_zone(private_zone)
        self.score_limit = check_score_limit(score_limit)
        self.render_mode = check_render_mode(render_mode)
        self.render_lidar = render_lidar
        self.single_observation_space = observation_space()
        self.single_action_space = gymnasium.spaces.Discrete(2)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.game = FlappyBirdGame(self.num_envs, self.private_zone, self.score_limit)
        self._rngs = [None] * self.num_envs
        self._needs_reset = None  # envs whose episode ended on the last step

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if seed is None or isinstance(seed, numbers.Integral):
            seeds = [None if seed is None else int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(
                    f"got {len(seeds)} seeds for {self.num_envs} envs: give one per env"
                )
        for i, s in enumerate(seeds):
            if s is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(s)
        self.game.reset(np.arange(self.num_envs), self._rngs)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        return lidar_observation(self.game.distances), self._infos()

    def step(self, actions):
        if self._needs_reset is None:
            raise RuntimeError("step() called before reset(): call reset() first")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or not ((actions == 0) | (actions == 1)).all():
            raise ValueError(
                f"invalid actions {actions!r}: expected {self.num_envs} values, "
                "each 0 (idle) or 1 (flap)"
            )
        resetting = self._needs_reset
        reward, terminated, truncated, crash = self.game.step(
            actions, self._rngs, active=~resetting
        )
        if resetting.any():
            self.game.reset(np.flatnonzero(resetting), self._rngs)
            reward[resetting] = 0.0
            terminated[resetting] = False
            truncated[resetting] = False
        self._needs_reset = terminated | truncated
        infos = self._infos()
        if terminated.any():
            infos["crash"] = np.full(self.num_envs, None, dtype=object)
            infos["crash"][terminated] = np.array(CRASH_CAUSES, dtype=object)[crash[terminated]]
            infos["_crash"] = terminated.copy()
        return lidar_observation(self.game.distances), reward, terminated, truncated, infos

    def _infos(self) -> dict:
        return {"score": self.game.score.copy(), "_score": np.ones(self.num_envs, dtype=bool)}

    def render(self):
        if self.render_mode == "rgb_array":
            return tuple(
                render_frame(self.game, i, self.render_lidar) for i in range(self.num_envs)
            )
        return None
