"""The bird's 180-ray LIDAR, for many birds at once, bit-exact with flappy-bird-gymnasium 0.4.0.

Ray i leaves the nose at ``radians(i - 90 - min(rot, 20))`` and is LIDAR_MAX_DISTANCE long. The
reference clips it with ``pygame.Rect.clipline`` against the ground, then against the pipe pairs
in ascending x (upper pipe first): the first pipe hit wins, and any pipe hit wins over the ground,
whatever the distances.
A hit below the ground line is lifted to it, and the distance is measured from the unrounded nose
to the clipped integer point (so it can exceed the ray length by a fraction of a pixel).
"""

from functools import cache

import numba
import numpy as np

from flappy_dist.env.clipline import clip_one
from flappy_dist.env.constants import (
    GROUND_RECT,
    GROUND_Y,
    LIDAR_MAX_DISTANCE,
    LIDAR_ORIGIN_DY,
    LIDAR_ORIGIN_X,
    LIDAR_RAYS,
    PIPE_HEIGHT,
    PIPE_WIDTH,
    PLAYER_MIN_ROT,
    PLAYER_ROT_THR,
)

_ROTATIONS = np.arange(PLAYER_MIN_ROT, PLAYER_ROT_THR + 1)  # every visible rotation
_NOSE_X = float(LIDAR_ORIGIN_X)  # where every ray starts, as pygame's integer
_GROUND = tuple(float(v) for v in GROUND_RECT)  # left, top, width, height


def lidar_observation(distances: np.ndarray) -> np.ndarray:
    """Distances in pixels -> float32 in [0, 1].

    The reference divides by the ray length and can return up to 1.0021, because pygame clips
    rays at integer pixels; those readings are clipped to 1 so observations stay in their Box.
    Distances are never negative.
    """
    return np.minimum(distances / LIDAR_MAX_DISTANCE, 1.0).astype(np.float32)


@cache
def _ray_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per visible rotation (rows) and ray (columns): the ray's end offsets (dx, dy), and the
    reference's squared x distance for a ray that hits nothing, ``(91 - (dx + 91)) ** 2``.

    Computed one scalar at a time, as the reference does: NumPy's vectorised cos, sin and
    power may round differently from the scalar ones.
    """
    dx = np.empty((len(_ROTATIONS), LIDAR_RAYS))
    dy = np.empty_like(dx)
    free_dx_squared = np.empty_like(dx)
    for r, rot in enumerate(_ROTATIONS.tolist()):
        for i in range(LIDAR_RAYS):
            rad = np.radians(i - 90 - rot)
            dx[r, i] = LIDAR_MAX_DISTANCE * np.cos(rad)
            dy[r, i] = LIDAR_MAX_DISTANCE * np.sin(rad)
            free_dx_squared[r, i] = (LIDAR_ORIGIN_X - (dx[r, i] + LIDAR_ORIGIN_X)) ** 2
    return dx, dy, free_dx_squared


def scan(player_y, player_rot, pipe_x, upper_y, lower_y):
    """Cast every bird's rays.

    player_y, player_rot: shape (N,); pipe_x, upper_y, lower_y: shape (N, P), the pipes in
    ascending x. Returns ``(distances, end_x, end_y)``, each (N, 180) float64: distances in
    pixels, and where each ray stopped (for drawing).
    """
    rot = np.minimum(player_rot, PLAYER_ROT_THR)  # the LIDAR turns with the bird, up to a point
    dx, dy, free_dx_squared = _ray_tables()
    row = rot - PLAYER_MIN_ROT
    origin_y = player_y + LIDAR_ORIGIN_DY
    end_x = dx[row] + LIDAR_ORIGIN_X  # where a ray that hits nothing ends
    end_y = dy[row] + origin_y[:, None]

    # Each ray stops at the first rectangle it meets in precedence order.
    stopped = _first_hits(origin_y, pipe_x, upper_y, lower_y, end_x, end_y)
    np.minimum(end_y, GROUND_Y, out=end_y)

    # The reference squares with C pow, which can differ from x * x in the last bit for
    # fractional x. Stopped rays have integer x distances; rays that hit nothing use the table.
    dx_squared = np.where(stopped, np.square(LIDAR_ORIGIN_X - end_x), free_dx_squared[row])
    distances = np.sqrt(dx_squared + _square_as_pow(origin_y[:, None] - end_y))
    return distances, end_x, end_y


@numba.njit(cache=True, nogil=True)
def _first_hits(origin_y, pipe_x, upper_y, lower_y, end_x, end_y):
    """Clip each bird's rays, from its nose to (end_x, end_y), against its rectangles in order
    of precedence: (upper, lower) per pipe by ascending x, then the ground. pygame truncates
    every coordinate to an integer, and its rectangles' bounds are inclusive. Where a ray meets
    a rectangle, the first one's clipped point replaces its end; returns which rays stopped
    (N, 180)."""
    n, rays = end_x.shape
    pipes = pipe_x.shape[1]
    stopped = np.zeros((n, rays), dtype=np.bool_)
    # one bird's rectangles, in order of precedence
    left, top = np.empty(2 * pipes + 1), np.empty(2 * pipes + 1)
    right, bottom = np.empty(2 * pipes + 1), np.empty(2 * pipes + 1)
    left[-1], top[-1] = _GROUND[0], _GROUND[1]
    right[-1], bottom[-1] = _GROUND[0] + _GROUND[2] - 1, _GROUND[1] + _GROUND[3] - 1
    for bird in range(n):
        for pipe in range(pipes):
            for rect in (2 * pipe, 2 * pipe + 1):
                left[rect] = np.trunc(pipe_x[bird, pipe])
                right[rect] = left[rect] + (PIPE_WIDTH - 1)
            top[2 * pipe], top[2 * pipe + 1] = upper_y[bird, pipe], lower_y[bird, pipe]
            bottom[2 * pipe] = upper_y[bird, pipe] + (PIPE_HEIGHT - 1)
            bottom[2 * pipe + 1] = lower_y[bird, pipe] + (PIPE_HEIGHT - 1)
        y1 = np.trunc(origin_y[bird])
        for ray in range(rays):
            x2, y2 = np.trunc(end_x[bird, ray]), np.trunc(end_y[bird, ray])
            for rect in range(2 * pipes + 1):
                hit, cx, cy = clip_one(
                    _NOSE_X, y1, x2, y2, left[rect], top[rect], right[rect], bottom[rect]
                )
                if hit:
                    end_x[bird, ray], end_y[bird, ray] = cx, cy
                    stopped[bird, ray] = True
                    break
    return stopped


def _square_as_pow(d: np.ndarray) -> np.ndarray:
    """``d ** 2`` rounded as the reference's scalar ``np.float64 ** 2``, which calls C ``pow``.

    ``pow(d, 2)`` differs from ``d * d`` in the last bit for about 0.1% of fractional inputs, and
    array ``d ** 2`` is ``d * d``. Integers square exactly either way, so only fractional
    values go through ``np.float_power``, which calls ``pow`` element by element.
    """
    squared = d * d
    fractional = d != np.trunc(d)
    squared[fractional] = np.float_power(d[fractional], 2)
    return squared
