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
WINDOW_SLACK = 5.0  # px: see _ray_windows
PAIRS_IN_BOUNDS_MAX_BIRDS = 16  # up to this many birds, _pairs_in_bounds is the faster search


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


@cache
def _rect_sizes(pipes: int) -> tuple[np.ndarray, np.ndarray]:
    """Widths and heights of the rectangles, in order of precedence: pipes, then the ground."""
    width = np.array([PIPE_WIDTH] * 2 * pipes + [GROUND_RECT[2]], dtype=np.float64)
    height = np.array([PIPE_HEIGHT] * 2 * pipes + [GROUND_RECT[3]], dtype=np.float64)
    return width, height


def scan(player_y, player_rot, pipe_x, upper_y, lower_y):
    """Cast every bird's rays.

    player_y, player_rot: shape (N,); pipe_x, upper_y, lower_y: shape (N, P), the pipes in
    ascending x. Returns ``(distances, end_x, end_y)``, each (N, 180) float64: distances in
    pixels, and where each ray stopped (for drawing).
    """
    n, pipes = pipe_x.shape
    rects = 2 * pipes + 1
    rot = np.minimum(player_rot, PLAYER_ROT_THR)  # the LIDAR turns with the bird, up to a point
    dx, dy, free_dx_squared = _ray_tables()
    row = rot - PLAYER_MIN_ROT
    origin_y = player_y + LIDAR_ORIGIN_DY
    end_x = dx[row] + LIDAR_ORIGIN_X  # where a ray that hits nothing ends
    end_y = dy[row] + origin_y[:, None]

    # Rectangles (left, top, right, bottom) in order of precedence: (upper, lower) per pipe by
    # ascending x, then the ground.
    bounds = np.empty((4, n, rects))
    bounds[0, :, :-1] = np.repeat(np.trunc(pipe_x), 2, axis=1)
    bounds[1, :, 0:-1:2] = upper_y
    bounds[1, :, 1:-1:2] = lower_y
    bounds[:2, :, -1] = np.array(GROUND_RECT[:2])[:, None]
    width, height = _rect_sizes(pipes)
    bounds[2] = bounds[0] + (width - 1)
    bounds[3] = bounds[1] + (height - 1)

    # Clip the (ray, rectangle) pairs that may meet. pygame truncates the line's ends to
    # integers; those are exact in float32, which halves the memory traffic of the clipping.
    y1 = np.trunc(origin_y).astype(np.float32)
    x2 = np.trunc(end_x).astype(np.float32)
    y2 = np.trunc(end_y).astype(np.float32)
    if n <= PAIRS_IN_BOUNDS_MAX_BIRDS:
        ray, bird, box = _pairs_in_bounds(y1, x2, y2, bounds)
    else:
        ray, bird, box = _pairs_in_view(origin_y, rot, bounds)
    left, top, right, bottom = bounds.reshape(4, -1).astype(np.float32).take(box, axis=1)
    hit, cx, cy = clip_first_point(
        np.full(ray.size, LIDAR_ORIGIN_X, dtype=np.float32),
        y1.take(bird),
        x2.take(ray),
        y2.take(ray),
        left,
        top,
        right,
        bottom,
    )

    # Each ray stops at its first hit in precedence order: the lowest pair index.
    winner = np.full(n * LIDAR_RAYS, ray.size)
    hits = np.flatnonzero(hit)
    np.minimum.at(winner, ray[hits], hits)
    stopped = np.flatnonzero(winner < ray.size)
    end_x.ravel()[stopped] = cx[winner[stopped]]
    end_y.ravel()[stopped] = cy[winner[stopped]]
    np.minimum(end_y, GROUND_Y, out=end_y)

    # The reference squares with C pow, which can differ from x * x in the last bit for
    # fractional x. Stopped rays have integer x distances; rays that hit nothing use the table.
    dx_squared = free_dx_squared[row]
    dx_squared.ravel()[stopped] = np.square(LIDAR_ORIGIN_X - end_x.ravel()[stopped])
    distances = np.sqrt(dx_squared + _square_as_pow(origin_y[:, None] - end_y))
    return distances, end_x, end_y


def _pairs_in_bounds(y1, x2, y2, bounds):
    """(flat ray, bird, flat rectangle) of the pairs that SDL's trivial reject lets through.

    Tests every ray against every rectangle: the faster search for a few birds. A ray's pairs
    come in order of precedence. SDL rejects a line when both ends lie beyond the same edge;
    every ray starts at the nose, so an edge can only reject rays if the nose is beyond it.
    """
    rects = bounds.shape[2]
    left, top, right, bottom = bounds
    nose_y = y1[:, None]
    below_left = np.where(LIDAR_ORIGIN_X < left, left, -np.inf)[:, None, :]
    above_right = np.where(LIDAR_ORIGIN_X > right, right, np.inf)[:, None, :]
    below_top = np.where(nose_y < top, top, -np.inf)[:, None, :]
    above_bottom = np.where(nose_y > bottom, bottom, np.inf)[:, None, :]
    x2, y2 = x2[:, :, None], y2[:, :, None]
    meets = (x2 >= below_left) & (x2 <= above_right) & (y2 >= below_top) & (y2 <= above_bottom)
    ray, rect = np.divmod(np.flatnonzero(meets), rects)
    bird = ray // LIDAR_RAYS
    return ray, bird, bird * rects + rect


def _pairs_in_view(origin_y, rot, bounds):
    """(flat ray, bird, flat rectangle) of the rays that point at each rectangle.

    Only looks at each rectangle's window of rays, so its cost grows with the rays that may
    hit, not with rays times rectangles: the faster search for many birds. Pairs come
    rectangle by rectangle, in order of precedence.
    """
    n, rects = bounds.shape[1:]
    first, count = _ray_windows(origin_y, rot, *bounds)
    count = count.T.ravel()  # rectangle-major
    rect, bird = np.divmod(np.arange(count.size), n)
    start = np.cumsum(count) - count
    ray = np.arange(count.sum()) + np.repeat(first.T.ravel() + bird * LIDAR_RAYS - start, count)
    return ray, np.repeat(bird, count), np.repeat(bird * rects + rect, count)


def _ray_windows(origin_y, rot, left, top, right, bottom):
    """For each (bird, rectangle): the first ray index and the number of rays that may hit it.

    A superset, found with float geometry. pygame's integer line is within 1.5 px of the true
    ray (its ends are truncated) and SDL's clipped point within 2 px of that line (each clip
    truncates once), so a ray can only hit a rectangle if its direction points into the
    rectangle grown by WINDOW_SLACK px and the grown rectangle is within reach. Rays are
    1 degree apart, so those directions form one run of consecutive rays. Where the grown
    rectangle holds the nose, or crosses the half-line pointing straight back (where angles
    wrap), every ray is a candidate.
    """
    reach = LIDAR_MAX_DISTANCE + WINDOW_SLACK
    oy = origin_y[:, None]
    x0 = left - (WINDOW_SLACK + LIDAR_ORIGIN_X)
    x1 = right + (1 + WINDOW_SLACK - LIDAR_ORIGIN_X)
    y0 = top - (WINDOW_SLACK + oy)
    y1 = bottom + (1 + WINDOW_SLACK) - oy
    all_rays = (y0 <= 0) & (y1 >= 0) & (x0 <= 0)  # holds the nose, or wraps around +-180 degrees
    in_reach = (x0 <= reach) & (y0 <= reach) & (y1 >= -reach)
    corner_y = np.empty((2, 1) + y0.shape)
    corner_x = np.empty((1, 2) + x0.shape)
    corner_y[0, 0], corner_y[1, 0], corner_x[0, 0], corner_x[0, 1] = y0, y1, x0, x1
    corners = np.degrees(np.arctan2(corner_y, corner_x)).reshape(4, *x0.shape)
    # Ray i points at i - 90 - rot degrees: ceil(lowest + 90 + rot), floor(highest + 90 + rot).
    offset = (90 + rot)[:, None]
    bounds = np.ceil(
        np.stack([corners.min(axis=0) + (offset - 1e-6), -1e-6 - offset - corners.max(axis=0)])
    )
    lo = np.where(all_rays, 0, np.maximum(bounds[0], 0))
    hi = np.where(all_rays, LIDAR_RAYS - 1, np.minimum(-bounds[1], LIDAR_RAYS - 1))
    count = np.where(in_reach, np.maximum(hi - lo + 1, 0), 0)
    return lo.astype(np.int64), count.astype(np.int64)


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
