"""The bird's 180-ray LIDAR, for many birds at once, bit-exact with flappy-bird-gymnasium 0.4.0.

Ray i leaves the nose at ``radians(i - 90 - min(rot, 20))`` and is LIDAR_MAX_DISTANCE long. The
reference clips it with ``pygame.Rect.clipline`` against the ground, then against the pipe pairs
in ascending x (upper pipe first): the first pipe hit wins, and any pipe hit wins over the ground,
whatever the distances.
A hit below the ground line is lifted to it, and the distance is measured from the unrounded nose
to the clipped integer point (so it can exceed the ray length by a fraction of a pixel).
"""

from functools import cache

import numpy as np

from flappy_dist.env.clipline import clip_first_point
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
WINDOW_SLACK = 4.0  # px: see _ray_windows


@cache
def _ray_offsets() -> tuple[np.ndarray, np.ndarray]:
    """Ray end offsets (dx, dy) for every visible rotation, shape (len(_ROTATIONS), 180).

    Computed one scalar at a time, as the reference does: NumPy's vectorised cos and sin may
    round differently from the scalar ones.
    """
    dx = np.empty((len(_ROTATIONS), LIDAR_RAYS))
    dy = np.empty_like(dx)
    for r, rot in enumerate(_ROTATIONS.tolist()):
        for i in range(LIDAR_RAYS):
            rad = np.radians(i - 90 - rot)
            dx[r, i] = LIDAR_MAX_DISTANCE * np.cos(rad)
            dy[r, i] = LIDAR_MAX_DISTANCE * np.sin(rad)
    return dx, dy


@cache
def _rect_sizes(pipes: int) -> tuple[np.ndarray, np.ndarray]:
    """Widths and heights of the rectangles, in order of precedence: pipes, then the ground."""
    width = np.array([PIPE_WIDTH] * 2 * pipes + [GROUND_RECT[2]], dtype=np.float64)
    height = np.array([PIPE_HEIGHT] * 2 * pipes + [GROUND_RECT[3]], dtype=np.float64)
    return width, height


def scan(player_y, player_rot, pipe_x, upper_y, lower_y):
    """Cast every bird's rays.

    player_y, player_rot: shape (N,); pipe_x, upper_y, lower_y: shape (N, P), pipes in any order.
    Returns ``(distances, end_x, end_y)``, each (N, 180) float64: distances in pixels, and where
    each ray stopped (for drawing).
    """
    n, pipes = pipe_x.shape
    rot = np.minimum(player_rot, PLAYER_ROT_THR) - PLAYER_MIN_ROT  # the LIDAR turns with the bird
    dx, dy = _ray_offsets()
    origin_y = player_y + LIDAR_ORIGIN_DY
    end_x = dx[rot] + LIDAR_ORIGIN_X  # where a ray that hits nothing ends
    end_y = dy[rot] + origin_y[:, None]

    # Rectangles in order of precedence: (upper, lower) per pipe by ascending x, then the ground.
    birds = np.arange(n)[:, None]
    order = np.argsort(pipe_x, axis=1, kind="stable")
    left = np.empty((n, 2 * pipes + 1))
    top = np.empty_like(left)
    left[:, 0:-1:2] = left[:, 1:-1:2] = np.trunc(pipe_x[birds, order])
    top[:, 0:-1:2] = upper_y[birds, order]
    top[:, 1:-1:2] = lower_y[birds, order]
    left[:, -1], top[:, -1] = GROUND_RECT[0], GROUND_RECT[1]
    width, height = _rect_sizes(pipes)
    right = left + (width - 1)
    bottom = top + (height - 1)

    # Clip each rectangle against the rays that point at it, candidates ordered by precedence.
    first, count = _ray_windows(origin_y, player_rot, left, top, right, bottom)
    count = count.T.ravel()  # (rect, bird) pairs
    pair = np.repeat(np.arange(count.size), count)
    ray = np.arange(pair.size) + (first.T.ravel() - np.cumsum(count) + count)[pair]
    rect, bird = np.divmod(pair, n)
    ray += bird * LIDAR_RAYS  # flat index into (N, 180)
    hit, cx, cy = clip_first_point(
        np.full(pair.size, float(LIDAR_ORIGIN_X)),  # pygame truncates the line's ends to integers
        np.trunc(origin_y)[bird],
        np.trunc(end_x.ravel()[ray]),
        np.trunc(end_y.ravel()[ray]),
        left[bird, rect],
        top[bird, rect],
        right[bird, rect],
        bottom[bird, rect],
    )
    # Each ray stops at its first hit in precedence order.
    winner = np.full(n * LIDAR_RAYS, pair.size)
    hits = np.flatnonzero(hit)
    np.minimum.at(winner, ray[hits], hits)
    stopped = np.flatnonzero(winner < pair.size)
    end_x.ravel()[stopped] = cx[winner[stopped]]
    end_y.ravel()[stopped] = cy[winner[stopped]]
    np.minimum(end_y, GROUND_Y, out=end_y)
    distances = np.sqrt(
        _square_as_pow(LIDAR_ORIGIN_X - end_x) + _square_as_pow(origin_y[:, None] - end_y)
    )
    return distances, end_x, end_y


def _ray_windows(origin_y, player_rot, left, top, right, bottom):
    """For each (bird, rectangle): the first ray index and the number of rays that may hit it.

    A superset, found with float geometry: pygame's integer line stays within 1.5 px of the true
    ray, so a ray can only hit a rectangle if its direction points into the rectangle grown by
    WINDOW_SLACK px and the grown rectangle is within reach. Rays are 1 degree apart, so those
    directions form one run of consecutive rays. Where the grown rectangle holds the nose, or
    crosses the half-line pointing straight back (where angles wrap), every ray is a candidate.
    """
    x0 = left - (WINDOW_SLACK + LIDAR_ORIGIN_X)
    x1 = right + (1 + WINDOW_SLACK - LIDAR_ORIGIN_X)
    y0 = top - (WINDOW_SLACK + origin_y[:, None])
    y1 = bottom + (1 + WINDOW_SLACK - origin_y[:, None])
    all_rays = (y0 <= 0) & (y1 >= 0) & (x0 <= 0)  # holds the nose, or wraps around +-180 degrees
    near_x = np.maximum(x0, 0.0) + np.minimum(x1, 0.0)  # nearest point of the grown rectangle
    near_y = np.maximum(y0, 0.0) + np.minimum(y1, 0.0)
    in_reach = near_x * near_x + near_y * near_y <= (LIDAR_MAX_DISTANCE + WINDOW_SLACK) ** 2
    corner_y = np.empty((2, 1) + y0.shape)
    corner_x = np.empty((1, 2) + x0.shape)
    corner_y[0, 0], corner_y[1, 0], corner_x[0, 0], corner_x[0, 1] = y0, y1, x0, x1
    corners = np.degrees(np.arctan2(corner_y, corner_x)).reshape(4, *x0.shape)
    # Ray i points at i - 90 - rot degrees.
    offset = (90 + np.minimum(player_rot, PLAYER_ROT_THR))[:, None]
    lo = np.ceil(corners.min(axis=0) + (offset - 1e-6))
    hi = np.floor(corners.max(axis=0) + (offset + 1e-6))
    lo = np.where(all_rays, 0, np.maximum(lo, 0)).astype(np.int64)
    hi = np.where(all_rays, LIDAR_RAYS - 1, np.minimum(hi, LIDAR_RAYS - 1)).astype(np.int64)
    return lo, np.where(in_reach, np.maximum(hi - lo + 1, 0), 0)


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
