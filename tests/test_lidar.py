"""Our vectorised LIDAR against the reference's pygame LIDAR, on random game states."""

import numpy as np

from flappy_dist.env import lidar
from flappy_dist.env.constants import GROUND_Y, PLAYER_X

ROTATIONS = np.arange(45, -91, -3)  # every rotation the bird can have


def random_states(n, rng):
    """Birds anywhere they can be, pipes as the game places them (x ascending, 144 apart)."""
    y = rng.integers(-90, 381, n).astype(np.float64)
    y[: n // 10] = GROUND_Y - 24  # resting on the ground: a fractional y
    rot = rng.choice(ROTATIONS, n)
    first_x = np.where(
        rng.random(n) < 0.5,
        288.0 - 4 * rng.integers(50, 86, n),  # integer positions
        397.6 - 4.0 * rng.integers(78, 113, n),  # positions with a float remainder
    )
    pipe_x = first_x[:, None] + np.array([0.0, 144.0, 288.0])
    gap = (rng.integers(2, 10, (n, 3)) * 10 + 80).astype(np.int64)
    return y, rot, pipe_x, gap - 320, gap + 100


def reference_scan(y, rot, pipe_x, upper_y, lower_y):
    from flappy_bird_gymnasium.envs.lidar import LIDAR

    scanner = LIDAR(lidar.LIDAR_MAX_DISTANCE)
    out = []
    for i in range(len(y)):
        upper = [{"x": x, "y": int(v)} for x, v in zip(pipe_x[i], upper_y[i], strict=True)]
        lower = [{"x": x, "y": int(v)} for x, v in zip(pipe_x[i], lower_y[i], strict=True)]
        ground = {"x": 0, "y": GROUND_Y}
        out.append(scanner.scan(PLAYER_X, y[i], int(rot[i]), upper, lower, ground))
    return np.array(out)


def test_random_states_match_the_reference_bit_for_bit():
    rng = np.random.default_rng(17)
    states = random_states(1500, rng)
    expected = reference_scan(*states)
    distances, end_x, end_y = lidar.scan(*states)
    np.testing.assert_array_equal(distances, expected)
    assert end_y.max() <= GROUND_Y
    # Every kind of reading occurs: nothing hit, the ground, pipes, and pygame's overshoot.
    assert (expected > 196).any() and (expected < 30).any()


def test_one_bird_at_a_time_equals_all_birds_at_once():
    rng = np.random.default_rng(3)
    states = random_states(40, rng)
    together, _, _ = lidar.scan(*states)
    alone = [lidar.scan(*(a[i : i + 1] for a in states))[0][0] for i in range(40)]
    np.testing.assert_array_equal(together, np.array(alone))
