"""Geometry and physics of the game, as in flappy-bird-gymnasium 0.4.0 (SPEC section 1)."""

SCREEN_WIDTH = 288
SCREEN_HEIGHT = 512
GROUND_Y = SCREEN_HEIGHT * 0.79  # 404.48: the ground line is not on a pixel boundary
GROUND_RECT = (0, int(GROUND_Y), 336, 112)  # pygame.Rect(0, 404.48, 336, 112) truncates y

PLAYER_X = int(SCREEN_WIDTH * 0.2)  # 57
PLAYER_RESET_Y = int((SCREEN_HEIGHT - 24) / 2)  # 244
PLAYER_WIDTH = 34
PLAYER_HEIGHT = 24
PLAYER_FLAP_VEL = -9
PLAYER_MAX_VEL_Y = 10
PLAYER_ACC_Y = 1
PLAYER_VEL_ROT = 3
PLAYER_RESET_ROT = 45
PLAYER_MIN_ROT = -90
PLAYER_ROT_THR = 20  # rotation above which the bird (and its LIDAR) looks no further up
FLAP_CEILING = -2 * PLAYER_HEIGHT  # a flap only works below y = -48

PIPE_WIDTH = 52
PIPE_HEIGHT = 320
PIPE_GAP = 100
PIPE_VEL_X = -4
PIPE_GAP_YS = (20, 30, 40, 50, 60, 70, 80, 90)
PIPE_GAP_OFFSET = int(GROUND_Y * 0.2)  # 80
PIPE_RESET_XS = (SCREEN_WIDTH, SCREEN_WIDTH + SCREEN_WIDTH / 2, SCREEN_WIDTH + SCREEN_WIDTH)
PIPE_SPAWN_X = SCREEN_WIDTH + PIPE_WIDTH + SCREEN_WIDTH * 0.2  # 397.6
NUM_PIPES = 3

LIDAR_RAYS = 180
LIDAR_MAX_DISTANCE = int(SCREEN_WIDTH * 0.8) - PLAYER_WIDTH  # 196
LIDAR_ORIGIN_X = PLAYER_X + PLAYER_WIDTH  # 91: the bird's nose
LIDAR_ORIGIN_DY = PLAYER_HEIGHT / 2  # 12.0, added to the bird's y

REWARD_ALIVE = 0.1
REWARD_PIPE = 1.0
REWARD_PRIVATE_ZONE = -0.5
REWARD_ABOVE_SCREEN = -0.5
REWARD_DEATH = -1.0

PRIVATE_ZONES = (None, 0, 15, 30)  # None: no penalty; 15: the paper's best; 30: the released env


def private_zone_radius(private_zone: int | None) -> float | None:
    """Radius in pixels under which a LIDAR reading is penalised, or None for no penalty."""
    if private_zone is None:
        return None
    return (max(PLAYER_WIDTH, PLAYER_HEIGHT) + private_zone) / 2


def check_private_zone(private_zone) -> int | None:
    """Return ``private_zone`` if it is one of the allowed values, else raise ValueError."""
    if private_zone is not None and (
        isinstance(private_zone, bool) or private_zone not in PRIVATE_ZONES
    ):
        raise ValueError(
            f"private_zone={private_zone!r} is not supported: use one of None (no penalty), "
            "0, 15 (the paper's best) or 30 (what flappy-bird-gymnasium hard-codes)"
        )
    return private_zone
