"""The vectorised line clipping against pygame.Rect.clipline itself."""

import numpy as np
import pygame
import pytest

from flappy_dist.env.clipline import clip_first_point


def pygame_first_points(lines, rects):
    hits, points = [], []
    for (x1, y1, x2, y2), (x, y, w, h) in zip(lines.tolist(), rects.tolist(), strict=True):
        clipped = pygame.Rect(x, y, w, h).clipline((x1, y1, x2, y2))
        hits.append(bool(clipped))
        points.append(clipped[0] if clipped else (0, 0))
    return np.array(hits), np.array(points, dtype=np.float64)


def ours(lines, rects):
    x1, y1, x2, y2 = lines.T.astype(np.float64)
    x, y, w, h = rects.T.astype(np.float64)
    return clip_first_point(x1, y1, x2, y2, x, y, x + w - 1, y + h - 1)


def check(lines, rects):
    ref_hit, ref_point = pygame_first_points(lines, rects)
    hit, cx, cy = ours(lines, rects)
    np.testing.assert_array_equal(hit, ref_hit)
    np.testing.assert_array_equal(cx[hit], ref_point[hit, 0])
    np.testing.assert_array_equal(cy[hit], ref_point[hit, 1])
    return hit


@pytest.mark.parametrize("seed", [0, 1])
def test_random_lines_match_pygame(seed):
    rng = np.random.default_rng(seed)
    n = 40_000
    rects = np.stack(
        [
            rng.integers(-60, 400, n),
            rng.integers(-400, 500, n),
            rng.integers(1, 350, n),
            rng.integers(1, 350, n),
        ],
        axis=1,
    )
    lines = np.stack(
        [
            rng.integers(-100, 500, n),
            rng.integers(-300, 600, n),
            rng.integers(-100, 500, n),
            rng.integers(-300, 600, n),
        ],
        axis=1,
    )
    # Horizontal, vertical and single-point lines take SDL's special cases.
    lines[: n // 10, 3] = lines[: n // 10, 1]
    lines[n // 10 : n // 5, 2] = lines[n // 10 : n // 5, 0]
    lines[n // 5 : n // 4, 2:] = lines[n // 5 : n // 4, :2]
    hit = check(lines, rects)
    assert 0.1 < hit.mean() < 0.9  # both outcomes well represented


def test_lidar_like_lines_match_pygame():
    """Rays from the bird's nose, with pipe and ground rectangles, as the LIDAR casts them."""
    rng = np.random.default_rng(2)
    n = 40_000
    angle = np.radians(rng.integers(-110, 180, n))
    origin_y = rng.integers(-80, 400, n)
    lines = np.stack(
        [
            np.full(n, 91),
            origin_y,
            np.trunc(91 + 196 * np.cos(angle)).astype(int),
            np.trunc(origin_y + 196 * np.sin(angle)).astype(int),
        ],
        axis=1,
    )
    pipe_x = rng.integers(-56, 400, n)
    gap = rng.integers(2, 10, n) * 10 + 80
    kind = rng.integers(0, 3, n)  # upper pipe, lower pipe, ground
    rects = np.stack(
        [
            np.where(kind == 2, 0, pipe_x),
            np.select([kind == 0, kind == 1], [gap - 320, gap + 100], 404),
            np.where(kind == 2, 336, 52),
            np.where(kind == 2, 112, 320),
        ],
        axis=1,
    )
    check(lines, rects)


def test_edge_cases_match_pygame():
    rects = np.array([[10, 10, 20, 20]] * 12)
    lines = np.array(
        [
            [15, 15, 18, 18],  # inside
            [0, 15, 40, 15],  # horizontal through
            [15, 0, 15, 40],  # vertical through
            [0, 0, 40, 40],  # diagonal through a corner
            [0, 10, 9, 10],  # ends one pixel short
            [0, 10, 10, 10],  # ends on the edge
            [29, 29, 29, 29],  # a point on the corner
            [30, 30, 30, 30],  # a point just outside
            [0, 29, 40, 31],  # grazes the bottom edge
            [-5, 35, 35, -5],  # crosses near the bottom-left corner
            [40, 15, 0, 15],  # right to left
            [15, 40, 15, 0],  # bottom to top
        ]
    )
    check(lines, rects)
