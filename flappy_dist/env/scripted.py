"""A hand-written policy that reads the game state (not the LIDAR) and survives hundreds of pipes.

Tests and benchmarks use it to drive long episodes through every code path (pipes passed,
respawns, the private zone): random play always crashes into the first pipe at step 50.

A simple rule keeps the bird just above the floor of the next gap. On its own it dies where a
gap is much lower than the one before: a flap late in the high pipe carries the bird into the
low pipe's ceiling. So each action is checked by a short rollout of the real game physics
(the rule taking over after the first step), and flipped when only the other one survives.
"""

import numpy as np

from flappy_dist.env.constants import (
    PIPE_VEL_X,
    PIPE_WIDTH,
    PLAYER_ACC_Y,
    PLAYER_HEIGHT,
    PLAYER_MAX_VEL_Y,
    PLAYER_X,
)
from flappy_dist.env.game import FlappyBirdGame

MARGIN = 8  # pixels the rule keeps between the bird and the top of the next lower pipe
ROLLOUT_MARGINS = (0, 16, 32)  # continuations tried after each first action
HORIZON = 40  # rollout length in frames: past the exit of one pipe and the entry of the next


def rule_actions(player_y, vel_y, pipe_x, lower_y, margin=MARGIN) -> np.ndarray:
    """Flap when, without a flap, the bird would sink to ``margin`` px above the next floor."""
    # Pipes the bird has not cleared once they have moved this frame (the crash test comes after).
    ahead = np.where(np.trunc(pipe_x + PIPE_VEL_X) + PIPE_WIDTH > PLAYER_X, pipe_x, np.inf)
    floor = np.take_along_axis(lower_y, np.argmin(ahead, axis=1)[:, None], axis=1)[:, 0]
    next_bottom = player_y + np.minimum(vel_y + PLAYER_ACC_Y, PLAYER_MAX_VEL_Y) + PLAYER_HEIGHT
    return (next_bottom > floor - margin).astype(np.int64)


class ScriptedPolicy:
    """``policy(game) -> actions`` for every game of a FlappyBirdGame."""

    def __init__(self, horizon: int = HORIZON):
        self.horizon = horizon
        self._rng = np.random.default_rng(0)  # pipes respawned inside a rollout: far right, unseen

    def __call__(self, game: FlappyBirdGame) -> np.ndarray:
        return self.actions(game.player_y, game.vel_y, game.pipe_x, game.upper_y, game.lower_y)

    def actions(self, player_y, vel_y, pipe_x, upper_y, lower_y) -> np.ndarray:
        rule = rule_actions(player_y, vel_y, pipe_x, lower_y)
        n = len(rule)
        plans = 2 * len(ROLLOUT_MARGINS)  # rows: plan-major, game-minor
        sim = FlappyBirdGame(plans * n, private_zone=None, score_limit=None)
        for name, value in (
            ("player_y", player_y),
            ("vel_y", vel_y),
            ("pipe_x", pipe_x),
            ("upper_y", upper_y),
            ("lower_y", lower_y),
        ):
            getattr(sim, name)[:] = np.concatenate([value] * plans)
        margins = np.repeat(np.tile(ROLLOUT_MARGINS, 2), n)
        rngs = [self._rng] * (plans * n)
        alive = np.ones(plans * n, dtype=bool)
        actions = np.repeat([0, 1], plans // 2 * n)
        for _ in range(self.horizon):
            sim.move(actions, rngs)
            alive &= sim.crashes() == 0
            actions = rule_actions(sim.player_y, sim.vel_y, sim.pipe_x, sim.lower_y, margins)
        survives = alive.reshape(2, plans // 2, n).any(axis=1)  # [idle first, flap first]
        rule_survives = survives[rule, np.arange(n)]
        other_survives = survives[1 - rule, np.arange(n)]
        return np.where(~rule_survives & other_survives, 1 - rule, rule)
