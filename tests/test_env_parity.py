"""Our FlappyBirdEnv against the authors' env, step by step, bit for bit."""

import numpy as np
import pytest
from conftest import assert_same_game, expected_observation

from flappy_dist.env import FlappyBirdEnv
from flappy_dist.env.constants import LIDAR_MAX_DISTANCE, private_zone_radius
from flappy_dist.env.scripted import ScriptedPolicy


def play_both(ref, ours, seed, choose_action, steps):
    """Drive both envs with the same actions; assert equality every step. Returns final info."""
    ref_obs, ref_info = ref.reset(seed=seed)
    obs, info = ours.reset(seed=seed)
    game = ours.game
    episodes, pipes = 1, 0
    for step in range(steps):
        assert_same_game(ref, game, step)
        # The LIDAR, bit-exact before our clip to [0, 1] and float32 cast.
        np.testing.assert_array_equal(game.distances[0] / LIDAR_MAX_DISTANCE, ref_obs)
        np.testing.assert_array_equal(obs, expected_observation(ref_obs))
        assert info["score"] == ref_info["score"]
        action = choose_action(ours)
        ref_obs, ref_reward, ref_term, ref_trunc, ref_info = ref.step(action)
        obs, reward, term, trunc, info = ours.step(action)
        assert (reward, term, trunc) == (ref_reward, ref_term, ref_trunc), f"step {step}"
        pipes += reward == 1
        if term or trunc:
            ref_obs, ref_info = ref.reset()
            obs, info = ours.reset()
            episodes += 1
    return episodes, pipes


@pytest.mark.parametrize("seed", [3, 1234])
def test_random_play_matches_reference(reference_env, seed):
    rng = np.random.default_rng(seed)
    episodes, _ = play_both(
        reference_env,
        FlappyBirdEnv(private_zone=30),
        seed,
        lambda env: int(rng.random() < 0.1),
        1500,
    )
    assert episodes > 20  # many resets: random play dies within ~50 steps


@pytest.mark.slow
@pytest.mark.parametrize("seed", [2024])  # 23 s a seed; a second one (7) added nothing new
def test_scripted_play_matches_reference_for_hundreds_of_pipes(reference_env, seed):
    policy = ScriptedPolicy()
    episodes, pipes = play_both(
        reference_env,
        FlappyBirdEnv(private_zone=30),
        seed,
        lambda env: int(policy(env.game)[0]),
        8000,
    )
    assert episodes == 1 and pipes >= 200  # one long game: respawns, scoring, the LIDAR on pipes


@pytest.mark.parametrize("private_zone", [None, 0, 15])
def test_other_private_zones_change_only_that_reward(reference_env, private_zone):
    """Same dynamics and LIDAR; the private-zone penalty uses radius (34 + x) / 2."""
    ours = FlappyBirdEnv(private_zone=private_zone)
    radius = private_zone_radius(private_zone)
    rng = np.random.default_rng(5)
    reference_env.reset(seed=5)
    ours.reset(seed=5)
    penalised = 0
    for step in range(1500):  # random play: many close calls just before crashes
        action = int(rng.random() < 0.1)
        ref_obs, ref_reward, ref_term, _, _ = reference_env.step(action)
        obs, reward, term, _, _ = ours.step(action)
        assert_same_game(reference_env, ours.game, step)
        np.testing.assert_array_equal(obs, expected_observation(ref_obs))
        if not term and reference_env._player_y >= 0 and ref_reward != 1:
            # The reference chose between its private zone (radius 32) and alive.
            close = radius is not None and ours.game.distances[0].min() < radius
            assert reward == (-0.5 if close else 0.1), f"step {step}"
            penalised += close
        else:
            assert reward == ref_reward, f"step {step}"
        if term:
            reference_env.reset()
            ours.reset()
    assert (penalised > 0) == (private_zone is not None)


def test_observation_readings_past_the_ray_length_are_clipped(reference_env):
    """pygame's integer clipping makes some reference readings exceed 1; ours stay in [0, 1]."""
    ours = FlappyBirdEnv(private_zone=30)
    ref_obs, _ = reference_env.reset(seed=0)
    obs, _ = ours.reset(seed=0)
    over = 0
    for _ in range(200):
        over += int((ref_obs > 1).sum())
        assert obs.dtype == np.float32 and obs.min() >= 0 and obs.max() <= 1
        ref_obs, *_ = reference_env.step(0)
        obs, _, term, _, _ = ours.step(0)
        if term:
            break
    assert over > 0
