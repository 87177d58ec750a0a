"""FlappyBirdEnv as a gymnasium env: API checks, seeding, infos, bad input, rendering."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from flappy_dist.env import ENV_ID, FlappyBirdEnv
from flappy_dist.env.constants import GROUND_Y, PIPE_HEIGHT, PLAYER_HEIGHT
from flappy_dist.env.render import BIRD, RAY, ZONE
from flappy_dist.env.scripted import ScriptedPolicy


@pytest.mark.parametrize("private_zone", [None, 0, 15, 30])
def test_check_env_passes_without_warnings(private_zone):
    env = gymnasium.make(ENV_ID, private_zone=private_zone, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)


def test_same_seed_same_game_other_seed_other_game():
    def episode(seed):
        env = FlappyBirdEnv()
        obs, _ = env.reset(seed=seed)
        frames = [obs]
        for step in range(60):
            obs, _, term, _, _ = env.step(step % 7 == 0)
            frames.append(obs)
            if term:
                break
        return np.array(frames), env.game.upper_y.copy()

    a, pipes_a = episode(42)
    b, pipes_b = episode(42)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(pipes_a, pipes_b)
    assert any(not np.array_equal(pipes_a, episode(seed)[1]) for seed in range(43, 48))


def test_info_names_what_the_bird_crashed_into():
    """Random play until each cause is seen; every cause agrees with the geometry."""
    env = FlappyBirdEnv()
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    causes = set()
    for _ in range(20_000):
        _, reward, term, _, info = env.step(int(rng.random() < 0.12))
        if not term:
            assert "crash" not in info
            continue
        game = env.game
        y, top = game.player_y[0], int(game.player_y[0])
        if info["crash"] == "ground":
            assert y + PLAYER_HEIGHT >= GROUND_Y - 1
        elif info["crash"] == "upper_pipe":
            assert top < game.upper_y[0].max() + PIPE_HEIGHT
        else:
            assert info["crash"] == "lower_pipe" and top + PLAYER_HEIGHT > game.lower_y[0].min()
        assert reward == -1.0
        causes.add(info["crash"])
        if len(causes) == 3:
            break
        env.reset()
    assert causes == {"ground", "upper_pipe", "lower_pipe"}


def test_score_limit_truncates():
    env = FlappyBirdEnv(score_limit=3)
    env.reset(seed=1)
    policy = ScriptedPolicy()
    for _ in range(1000):
        _, _, term, trunc, info = env.step(int(policy(env.game)[0]))
        if term or trunc:
            break
    assert trunc and not term and info["score"] == 3


@pytest.mark.parametrize("action", [2, -1, 0.5, 1.0, "1", None, np.array([1])])
def test_invalid_action_is_rejected(action):
    env = FlappyBirdEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"invalid action .*expected 0 \(idle\) or 1 \(flap\)"):
        env.step(action)


@pytest.mark.parametrize("action", [0, 1, True, np.int64(1), np.array(0)])
def test_integer_actions_are_accepted(action):
    """Each spelling of 0 or 1 plays as that int: the same observation, reward and state."""
    played, as_int = FlappyBirdEnv(), FlappyBirdEnv()
    played.reset(seed=0)
    as_int.reset(seed=0)
    for _ in range(3):  # a flap moves the bird: 1 played as 0 would show in the LIDAR
        obs, reward, terminated, truncated, _ = played.step(action)
        want_obs, want_reward, *_ = as_int.step(int(action))
        np.testing.assert_array_equal(obs, want_obs)
        assert reward == want_reward and not terminated and not truncated


def test_step_after_the_episode_ended_is_an_error():
    env = FlappyBirdEnv()
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(0)  # before the first reset
    env.reset(seed=0)
    term = False
    while not term:
        _, _, term, _, _ = env.step(0)
    with pytest.raises(RuntimeError, match="episode ended.*call reset"):
        env.step(0)
    env.reset()
    env.step(0)


@pytest.mark.parametrize("private_zone", [5, -1, "15", True, 15.5])
def test_unknown_private_zone_is_rejected(private_zone):
    with pytest.raises(ValueError, match=r"private_zone=.*None .no penalty., 0, 15 .*30"):
        FlappyBirdEnv(private_zone=private_zone)


@pytest.mark.parametrize("score_limit", [0, -5, 2.5, "10"])
def test_bad_score_limit_is_rejected(score_limit):
    with pytest.raises(ValueError, match="score_limit=.*None .no limit. or an int >= 1"):
        FlappyBirdEnv(score_limit=score_limit)


def test_unknown_render_mode_is_rejected():
    with pytest.raises(ValueError, match="render_mode='human' is not supported"):
        FlappyBirdEnv(render_mode="human")


def colour_count(frame, colour):
    return int((frame == np.array(colour, dtype=np.uint8)).all(axis=2).sum())


def test_rgb_frames_show_the_bird_and_optionally_the_lidar():
    plain = FlappyBirdEnv(render_mode="rgb_array")
    lidar = FlappyBirdEnv(render_mode="rgb_array", render_lidar=True, private_zone=15)
    assert FlappyBirdEnv().render() is None
    for env in (plain, lidar):
        env.reset(seed=0)
        for _ in range(30):
            env.step(0)
    frame, with_rays = plain.render(), lidar.render()
    assert frame.shape == (512, 288, 3) and frame.dtype == np.uint8
    assert colour_count(frame, BIRD) > 400  # the 34x24 bird
    assert colour_count(frame, RAY) == 0 and colour_count(with_rays, RAY) > 1000
    assert colour_count(with_rays, ZONE) > 50
    bird_rows = np.flatnonzero((frame == np.array(BIRD, dtype=np.uint8)).all(axis=2).any(axis=1))
    assert bird_rows.min() == int(plain.game.player_y[0])
