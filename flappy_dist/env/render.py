"""Draw a game to an RGB array with NumPy alone: no display, no pygame, no sprites."""

import numpy as np

from flappy_dist.env.constants import (
    GROUND_Y,
    LIDAR_ORIGIN_DY,
    LIDAR_ORIGIN_X,
    PIPE_HEIGHT,
    PIPE_WIDTH,
    PLAYER_HEIGHT,
    PLAYER_WIDTH,
    PLAYER_X,
    SCREEN_HEIGHT,
    SCREEN_WIDTH,
)

SKY = (112, 197, 206)
PIPE = (99, 171, 52)
PIPE_EDGE = (45, 90, 25)
GROUND = (222, 216, 149)
BIRD = (247, 199, 40)
RAY = (220, 50, 40)
ZONE = (40, 70, 220)

_yy, _xx = np.mgrid[0:PLAYER_HEIGHT, 0:PLAYER_WIDTH]
_BIRD_MASK = ((_xx + 0.5 - PLAYER_WIDTH / 2) / (PLAYER_WIDTH / 2)) ** 2 + (
    (_yy + 0.5 - PLAYER_HEIGHT / 2) / (PLAYER_HEIGHT / 2)
) ** 2 <= 1.0


def _fill(frame, top, left, height, width, color) -> None:
    top, left = int(top), int(left)
    y0, y1 = max(top, 0), min(top + height, SCREEN_HEIGHT)
    x0, x1 = max(left, 0), min(left + width, SCREEN_WIDTH)
    if y0 < y1 and x0 < x1:
        frame[y0:y1, x0:x1] = color


def _plot(frame, xs, ys, color) -> None:
    xs, ys = np.round(xs).astype(int), np.round(ys).astype(int)
    keep = (xs >= 0) & (xs < SCREEN_WIDTH) & (ys >= 0) & (ys < SCREEN_HEIGHT)
    frame[ys[keep], xs[keep]] = color


def render_frame(game, i: int, show_lidar: bool = False) -> np.ndarray:
    """Game ``i`` of a FlappyBirdGame as a (512, 288, 3) uint8 image.

    With ``show_lidar`` the rays are drawn up to where they stopped, and the private zone (if the
    game has one) as a circle of its radius around the LIDAR origin.
    """
    frame = np.empty((SCREEN_HEIGHT, SCREEN_WIDTH, 3), dtype=np.uint8)
    frame[:] = SKY
    for x, upper, lower in zip(game.pipe_x[i], game.upper_y[i], game.lower_y[i], strict=True):
        for top in (upper, lower):
            _fill(frame, top, x, PIPE_HEIGHT, PIPE_WIDTH, PIPE_EDGE)
            _fill(frame, top + 2, x + 2, PIPE_HEIGHT - 4, PIPE_WIDTH - 4, PIPE)
    _fill(frame, GROUND_Y, 0, SCREEN_HEIGHT, SCREEN_WIDTH, GROUND)

    bird_y = game.player_y[i]
    origin_y = bird_y + LIDAR_ORIGIN_DY
    if show_lidar:
        t = np.linspace(0.0, 1.0, 200)[:, None]
        _plot(
            frame,
            LIDAR_ORIGIN_X + t * (game.ray_end_x[i] - LIDAR_ORIGIN_X),
            origin_y + t * (game.ray_end_y[i] - origin_y),
            RAY,
        )
        if game.zone_radius is not None:
            angle = np.linspace(0.0, 2 * np.pi, 720)
            _plot(
                frame,
                LIDAR_ORIGIN_X + game.zone_radius * np.cos(angle),
                origin_y + game.zone_radius * np.sin(angle),
                ZONE,
            )

    top = int(bird_y)
    rows = np.arange(PLAYER_HEIGHT) + top
    visible = (rows >= 0) & (rows < SCREEN_HEIGHT)
    patch = frame[rows[visible], PLAYER_X : PLAYER_X + PLAYER_WIDTH]
    patch[_BIRD_MASK[visible]] = BIRD
    frame[rows[visible], PLAYER_X : PLAYER_X + PLAYER_WIDTH] = patch
    return frame
