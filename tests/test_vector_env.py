"""FlappyBirdVectorEnv against gymnasium's SyncVectorEnv over independent FlappyBirdEnvs."""

import gymnasium
import numpy as np
import pytest

from flappy_dist.env import FlappyBirdEnv, FlappyBirdVectorEnv
from flappy_dist.env.scripted import ScriptedPolicy


def assert_same_infos(ours, theirs, step):
    assert ours.keys() == theirs.keys(), f"step {step}"
    for key, value in theirs.items():
        np.testing.assert_array_equal(ours[key], value, err_msg=f"info {key!r} at step {step}")
        assert ours[key].dtype == value.dtype, f"info {key!r} at step {step}"


def play_both(num_envs, steps, seed, flip, **kwargs):
    """Scripted play with some actions flipped at random, so that episodes end and reset."""
    ours = FlappyBirdVectorEnv(num_envs, **kwargs)
    theirs = gymnasium.vector.SyncVectorEnv(
        [lambda: FlappyBirdEnv(**kwargs) for _ in range(num_envs)],
        autoreset_mode=gymnasium.vector.AutoresetMode.NEXT_STEP,
    )
    obs, infos = ours.reset(seed=seed)
    ref_obs, ref_infos = theirs.reset(seed=seed)
    policy, rng = ScriptedPolicy(), np.random.default_rng(seed)
    ended = {"crash": 0, "truncated": 0}
    for step in range(steps):
        np.testing.assert_array_equal(obs, ref_obs, err_msg=f"step {step}")
        assert_same_infos(infos, ref_infos, step)
        actions = policy(ours.game) ^ (rng.random(num_envs) < flip)
        obs, rewards, terms, truncs, infos = ours.step(actions)
        ref_obs, ref_rewards, ref_terms, ref_truncs, ref_infos = theirs.step(actions)
        np.testing.assert_array_equal(rewards, ref_rewards, err_msg=f"step {step}")
        np.testing.assert_array_equal(terms, ref_terms, err_msg=f"step {step}")
        np.testing.assert_array_equal(truncs, ref_truncs, err_msg=f"step {step}")
        ended["crash"] += int(terms.sum())
        ended["truncated"] += int(truncs.sum())
    return ended


def test_matches_independent_envs_through_crashes_and_autoresets():
    ended = play_both(num_envs=6, steps=1500, seed=11, flip=0.02)
    assert ended["crash"] > 10


def test_matches_independent_envs_through_truncation():
    ended = play_both(num_envs=4, steps=600, seed=3, flip=0.0, score_limit=5, private_zone=0)
    assert ended["truncated"] >= 4 and ended["crash"] == 0


@pytest.mark.slow
def test_matches_independent_envs_over_long_games():
    # 24 birds: enough for the LIDAR's pair search by view windows (the one actors use).
    play_both(num_envs=24, steps=1500, seed=99, flip=0.001, private_zone=None)


def test_seeds_per_env():
    env = FlappyBirdVectorEnv(3)
    obs, _ = env.reset(seed=[5, 6, 7])
    again, _ = env.reset(seed=5)  # 5, 6, 7 again
    np.testing.assert_array_equal(obs, again)
    single, _ = FlappyBirdEnv().reset(seed=6)
    np.testing.assert_array_equal(obs[1], single)
    with pytest.raises(ValueError, match="3 seeds for 3 envs|give one per env"):
        env.reset(seed=[1, 2])


def test_autoreset_ignores_the_action_and_reports_reward_zero():
    env = FlappyBirdVectorEnv(2)
    env.reset(seed=0)
    terms = np.zeros(2, dtype=bool)
    while not terms[0]:
        _, _, terms, _, infos = env.step(np.array([0, 1]))
    assert infos["crash"][0] == "ground" and infos["_crash"][0]
    _, rewards, terms, truncs, infos = env.step(np.array([1, 1]))
    assert rewards[0] == 0.0 and not terms[0] and not truncs[0] and infos["score"][0] == 0
    assert (env.game.player_y[0], env.game.vel_y[0]) == (244, -9)  # reset; the flap was ignored


@pytest.mark.parametrize("num_envs", [0, -3, 2.5, "4", True, None])
def test_rejects_a_wrong_num_envs(num_envs):
    with pytest.raises(ValueError, match="num_envs=.*int >= 1"):
        FlappyBirdVectorEnv(num_envs)


@pytest.mark.parametrize("actions", [[0, 1], [0, 1, 2], [[0, 1, 0]], ["a", "b", "c"]])
def test_rejects_wrong_actions(actions):
    env = FlappyBirdVectorEnv(3)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="3 values, each 0 .idle. or 1 .flap."):
        env.step(np.array(actions))


def test_step_before_reset_is_an_error():
    with pytest.raises(RuntimeError, match="call reset"):
        FlappyBirdVectorEnv(2).step(np.zeros(2, dtype=int))


def test_make_vec_uses_the_vectorised_env():
    import flappy_dist.env  # noqa: F401  (registers the id)

    env = gymnasium.make_vec(
        "flappy_dist/FlappyBird-v0", num_envs=3, vectorization_mode="vector_entry_point"
    )
    assert isinstance(env.unwrapped, FlappyBirdVectorEnv)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (3, 180) and obs.dtype == np.float32
