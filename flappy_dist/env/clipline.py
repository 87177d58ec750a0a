"""Integer line clipping, exactly as ``pygame.Rect.clipline``, compiled with numba.

pygame 2.6 truncates every coordinate to a C ``int`` and calls SDL2's ``SDL_IntersectRectAndLine``:
Cohen-Sutherland clipping with integer arithmetic (C division truncates toward zero). SDL's
shortcuts (a trivial reject, lines inside, horizontal or vertical lines) give the same first
endpoint as the general loop, so only the loop is written here. The LIDAR only needs the first
clipped endpoint (where the ray enters the rectangle): SDL moves the first endpoint until it is
inside before it touches the second, and a line can only be rejected while the first endpoint is
still outside, so the second endpoint is never moved.

Inputs hold integer values in float64: every product and quotient here stays far below 2**53,
so float arithmetic is exact and ``trunc(a / b)`` equals C's ``a / b``.
"""

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def clip_one(x1, y1, x2, y2, left, top, right, bottom):
    """Clip the line (x1, y1)-(x2, y2) against [left, right] x [top, bottom] (inclusive, as
    SDL's): ``(hit, cx, cy)``, whether it meets the rectangle and, if so, its first endpoint
    after clipping."""
    far_top, far_bottom, far_left, far_right = y2 < top, y2 > bottom, x2 < left, x2 > right
    cx, cy = x1, y1
    while True:
        above, below, before, after = cy < top, cy > bottom, cx < left, cx > right
        # A line misses where both ends are beyond the same edge.
        if (above and far_top) or (below and far_bottom) or (before and far_left):
            return False, cx, cy
        if after and far_right:
            return False, cx, cy
        if above or below:  # SDL clips to the top or bottom edge before the left or right one
            row = top if above else bottom
            cx = cx + np.trunc((x2 - cx) * (row - cy) / (y2 - cy))
            cy = row
            before, after = cx < left, cx > right
            if (before and far_left) or (after and far_right):
                return False, cx, cy
        if not (before or after):
            return True, cx, cy
        column = left if before else right
        cy = cy + np.trunc((y2 - cy) * (column - cx) / (x2 - cx))
        cx = column


@numba.njit(cache=True)
def clip_first_point(x1, y1, x2, y2, left, top, right, bottom):
    """``clip_one`` over float64 arrays of one shape: ``(hit, cx, cy)`` arrays."""
    hit = np.zeros(x1.shape, dtype=np.bool_)
    cx, cy = np.empty_like(x1), np.empty_like(x1)
    for i in range(x1.size):
        hit.flat[i], cx.flat[i], cy.flat[i] = clip_one(
            x1.flat[i], y1.flat[i], x2.flat[i], y2.flat[i],
            left.flat[i], top.flat[i], right.flat[i], bottom.flat[i],
        )  # fmt: skip
    return hit, cx, cy
