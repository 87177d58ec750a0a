"""Integer line clipping, exactly as ``pygame.Rect.clipline``, vectorised over many lines.

pygame 2.6 truncates every coordinate to a C ``int`` and calls SDL2's ``SDL_IntersectRectAndLine``:
Cohen-Sutherland clipping with integer arithmetic (C division truncates toward zero). SDL's
shortcuts (a trivial reject, lines inside, horizontal or vertical lines) give the same first
endpoint as the general loop, so only the loop is written here. The LIDAR only needs the first
clipped endpoint (where the ray enters the rectangle): SDL moves the first endpoint until it is
inside before it touches the second, and a line can only be rejected while the first endpoint is
still outside, so the second endpoint is never moved.

Inputs hold integer values in float64 arrays: every product and quotient here stays far below
2**53, so float arithmetic is exact and ``trunc(a / b)`` equals C's ``a / b``.
"""

import numpy as np


def clip_first_point(x1, y1, x2, y2, left, top, right, bottom):
    """Clip the lines (x1, y1)-(x2, y2) against the rectangles [left, right] x [top, bottom].

    Arguments are float64 arrays of one shape (bounds inclusive, as SDL's). Returns
    ``(hit, cx, cy)``: whether each line meets its rectangle and, where it does, the first
    endpoint after clipping.
    """
    far_top, far_bottom, far_left, far_right = y2 < top, y2 > bottom, x2 < left, x2 > right
    rejected = np.zeros(x1.shape, dtype=bool)
    cx, cy = x1, y1
    with np.errstate(divide="ignore", invalid="ignore"):  # lines that stay put divide by zero
        while True:
            # A line misses where both ends are beyond the same edge.
            above, below, before, after = cy < top, cy > bottom, cx < left, cx > right
            rejected |= (
                (above & far_top) | (below & far_bottom) | (before & far_left) | (after & far_right)
            )
            # SDL clips to the top or bottom edge before the left or right one.
            to_row = (above | below) & ~rejected
            if to_row.any():
                row = np.where(above, top, bottom)
                cx = np.where(to_row, cx + np.trunc((x2 - cx) * (row - cy) / (y2 - cy)), cx)
                cy = np.where(to_row, row, cy)
                before, after = cx < left, cx > right
                rejected |= (before & far_left) | (after & far_right)
            to_column = (before | after) & ~rejected
            if not to_column.any():  # nothing is left outside: rows were clipped above
                return ~rejected, cx, cy
            column = np.where(before, left, right)
            cy = np.where(to_column, cy + np.trunc((y2 - cy) * (column - cx) / (x2 - cx)), cy)
            cx = np.where(to_column, column, cx)
