"""The game itself for N birds at once: physics, pipes, scoring, crashes and rewards.

Every rule, and the order in which it is applied, follows flappy-bird-gymnasium 0.4.0 (SPEC
section 1), so that a bird here moves exactly like one there, down to the float rounding of pipe
positions. Both gymnasium envs in this package are thin layers over this class.
"""

import numpy as np

from flappy_dist.env import lidar
from flappy_dist.env.constants import (
    FLAP_CEILING,
    GROUND_Y,
    LIDAR_RAYS,
    NUM_PIPES,
    PIPE_GAP,
    PIPE_GAP_OFFSET,
    PIPE_GAP_YS,
    PIPE_HEIGHT,
    PIPE_RESET_XS,
    PIPE_SPAWN_X,
    PIPE_VEL_X,
    PIPE_WIDTH,
    PLAYER_ACC_Y,
    PLAYER_FLAP_VEL,
    PLAYER_HEIGHT,
    PLAYER_MAX_VEL_Y,
    PLAYER_MIN_ROT,
    PLAYER_RESET_ROT,
    PLAYER_RESET_Y,
    PLAYER_VEL_ROT,
    PLAYER_WIDTH,
    PLAYER_X,
    REWARD_ABOVE_SCREEN,
    REWARD_ALIVE,
    REWARD_DEATH,
    REWARD_PIPE,
    REWARD_PRIVATE_ZONE,
    private_zone_radius,
)

CRASH_CAUSES = ("", "upper_pipe", "lower_pipe", "ground")  # indexed by the crash code of step()
_PLAYER_MID_X = PLAYER_X + PLAYER_WIDTH / 2
_GAP_YS = np.array(PIPE_GAP_YS, dtype=np.int64)


class FlappyBirdGame:
    """State of ``num_games`` independent games, stepped together in NumPy.

    Arrays (one row per game): ``player_y`` (float: the bird lands on a fractional ground line),
    ``vel_y``, ``rot``, ``score``; pipes in ascending x: ``pipe_x``
    (float), ``upper_y``, ``lower_y`` (top of the upper and lower pipe), shape (num_games, 3);
    and the last LIDAR scan: ``distances``, ``ray_end_x``, ``ray_end_y``, shape (num_games, 180).
    """

    def __init__(self, num_games: int, private_zone: int | None, score_limit: int | None):
        n = num_games
        self.num_games = n
        self.zone_radius = private_zone_radius(private_zone)
        self.score_limit = score_limit
        self.player_y = np.zeros(n)
        self.vel_y = np.zeros(n, dtype=np.int64)
        self.rot = np.zeros(n, dtype=np.int64)
        self.score = np.zeros(n, dtype=np.int64)
        self.pipe_x = np.zeros((n, NUM_PIPES))
        self.upper_y = np.zeros((n, NUM_PIPES), dtype=np.int64)
        self.lower_y = np.zeros((n, NUM_PIPES), dtype=np.int64)
        self.distances = np.zeros((n, LIDAR_RAYS))
        self.ray_end_x = np.zeros_like(self.distances)
        self.ray_end_y = np.zeros_like(self.distances)

    def reset(self, games, rngs) -> None:
        """Start new games at the indices ``games``; ``rngs[i]`` draws the pipes of game i."""
        games = np.asarray(games, dtype=np.int64)
        self.player_y[games] = PLAYER_RESET_Y
        self.vel_y[games] = PLAYER_FLAP_VEL
        self.rot[games] = PLAYER_RESET_ROT
        self.score[games] = 0
        self.pipe_x[games] = PIPE_RESET_XS
        for column in range(NUM_PIPES):
            self._new_gaps(games, column, rngs)
        self._scan(games)

    def step(self, actions, rngs, active=None):
        """Advance every game by one frame.

        ``actions``: (num_games,) of 0 (idle) or 1 (flap). Games where ``active`` is False move
        too but draw no random numbers: the caller resets them right after (vector autoreset).
        Returns ``(reward, terminated, truncated, crash)``: crash is an index into CRASH_CAUSES.
        """
        passed = self.move(actions, rngs, active)
        self._scan(slice(None))
        reward = np.where(passed, REWARD_PIPE, REWARD_ALIVE)
        if self.zone_radius is not None:
            in_zone = (self.distances < self.zone_radius).any(axis=1) & ~passed
            reward[in_zone] = REWARD_PRIVATE_ZONE
        reward[self.player_y < 0] = REWARD_ABOVE_SCREEN

        crash = self.crashes()
        terminated = crash > 0
        reward[terminated] = REWARD_DEATH
        self.vel_y[terminated] = 0
        if self.score_limit is None:
            truncated = np.zeros(self.num_games, dtype=bool)
        else:
            truncated = self.score >= self.score_limit
        return reward, terminated, truncated, crash

    def move(self, actions, rngs, active=None) -> np.ndarray:
        """The physics of one frame: flap, score, fall, pipes. Returns where a pipe was passed."""
        y, pipe_x = self.player_y, self.pipe_x
        flap = (np.asarray(actions) == 1) & (y > FLAP_CEILING)
        self.vel_y[flap] = PLAYER_FLAP_VEL

        # Score with the positions before the move. The reference tests every pipe; only the
        # first (lowest x) can be in the 4 px window, as pipes are over 100 px apart.
        pipe_mid = pipe_x[:, 0] + PIPE_WIDTH / 2
        passed = (pipe_mid <= _PLAYER_MID_X) & (_PLAYER_MID_X < pipe_mid + 4)
        self.score += passed

        self.rot[self.rot > PLAYER_MIN_ROT] -= PLAYER_VEL_ROT
        self.vel_y[(self.vel_y < PLAYER_MAX_VEL_Y) & ~flap] += PLAYER_ACC_Y
        self.rot[flap] = PLAYER_RESET_ROT
        y += np.minimum(self.vel_y, GROUND_Y - y - PLAYER_HEIGHT)

        pipe_x += PIPE_VEL_X
        # Only the first pipe (lowest x) can leave the screen: it comes back last, so x stays
        # ascending. The reference keeps a fixed list order instead, which is the same game.
        gone = pipe_x[:, 0] < -PIPE_WIDTH
        if gone.any():
            if active is not None:
                gone &= active
            gone = np.flatnonzero(gone)
            for pipes in (pipe_x, self.upper_y, self.lower_y):
                pipes[gone] = np.roll(pipes[gone], -1, axis=1)
            pipe_x[gone, -1] = PIPE_SPAWN_X
            self._new_gaps(gone, NUM_PIPES - 1, rngs)
        return passed

    def _new_gaps(self, games, column, rngs) -> None:
        """New gaps for pipe ``column`` of ``games``, one draw from each game's own generator.

        Per-game generators are what makes game i of N equal to a FlappyBirdEnv seeded alike;
        the draws are the one part of a step that loops over games (those whose pipe respawns).
        """
        draws = [rngs[i].integers(0, len(PIPE_GAP_YS)) for i in games.tolist()]
        gap_y = _GAP_YS[np.array(draws, dtype=np.int64)] + PIPE_GAP_OFFSET
        self.upper_y[games, column] = gap_y - PIPE_HEIGHT
        self.lower_y[games, column] = gap_y + PIPE_GAP

    def _scan(self, games) -> None:
        self.distances[games], self.ray_end_x[games], self.ray_end_y[games] = lidar.scan(
            self.player_y[games],
            self.rot[games],
            self.pipe_x[games],
            self.upper_y[games],
            self.lower_y[games],
        )

    def crashes(self) -> np.ndarray:
        """Crash code per game: the ground, else a pipe (only one pipe can touch the bird)."""
        ground = self.player_y + PLAYER_HEIGHT >= GROUND_Y - 1
        # pygame.Rect truncates and colliderect is a strict overlap test. The bird never gets
        # above an upper pipe's top nor below a lower pipe's bottom, so one edge decides each.
        bird_top = np.trunc(self.player_y)[:, None]
        pipe_left = np.trunc(self.pipe_x)
        in_columns = (PLAYER_X < pipe_left + PIPE_WIDTH) & (PLAYER_X + PLAYER_WIDTH > pipe_left)
        upper = (in_columns & (bird_top < self.upper_y + PIPE_HEIGHT)).any(axis=1)
        lower = (in_columns & (bird_top + PLAYER_HEIGHT > self.lower_y)).any(axis=1)
        return np.where(ground, 3, np.where(upper, 1, np.where(lower, 2, 0)))

    def contact(self, i: int, crash: int) -> dict:
        """Where game i's bird touched what it crashed into (``crash``, a code of step()),
        relative to the pipe pair it was at (the first whose right edge is not behind the
        bird): ``x`` from the pipe's left edge, ``y`` from the gap's centre, up positive, in
        pixels. A pipe contact is the centre of the overlap of the bird's and the pipe's
        rectangles (those the crash test uses); a ground contact is the bird's bottom centre."""
        top = float(np.trunc(self.player_y[i]))
        lefts = np.trunc(self.pipe_x[i])
        pipe = int(np.argmax(lefts + PIPE_WIDTH > PLAYER_X))
        left = float(lefts[pipe])
        gap_centre = float(self.lower_y[i, pipe]) - PIPE_GAP / 2
        if CRASH_CAUSES[crash] == "ground":
            x, y = PLAYER_X + PLAYER_WIDTH / 2, float(self.player_y[i]) + PLAYER_HEIGHT
        else:
            pipe_top = float(
                self.upper_y[i, pipe]
                if CRASH_CAUSES[crash] == "upper_pipe"
                else self.lower_y[i, pipe]
            )
            x0, x1 = max(PLAYER_X, left), min(PLAYER_X + PLAYER_WIDTH, left + PIPE_WIDTH)
            y0, y1 = max(top, pipe_top), min(top + PLAYER_HEIGHT, pipe_top + PIPE_HEIGHT)
            x, y = (x0 + x1) / 2, (y0 + y1) / 2
        return {"x": x - left, "y": gap_centre - y}
