"""What ``bench replay --workload`` stores: episodes recorded from real envs, as DQN items.

- flappy: Flappy Bird's 180-ray LIDAR frames (float32), 16 stacked, from games played by the
  scripted policy (so the frames code as real ones do, not as random data);
- pong, breakout: ALE v5 (ale-py; frameskip 4, sticky actions), grayscale 210x160 taken to
  84x84 uint8 by rows and columns, 4 stacked (in the table, not in the env), a random policy;
- cheetah: MuJoCo HalfCheetah-v5 (gymnasium), 17 float32 observations, one step an item
  (stack 1: obs and next_obs), 6 float32 actions, a random policy.

Each env plays ``steps`` steps, a game that ends going on at once with the next (reset), as
a vector env's autoreset would; a recording is one episode per env. The envs come with the
extra ``bench`` (``pip install 'flappy-dist[bench]'``), never with the core.
"""

import importlib
import os
import tempfile
from dataclasses import dataclass

import numpy as np


class MissingEnv(RuntimeError):
    """A workload's env is not installed: the message names the extra."""


@dataclass(frozen=True)
class Workload:
    name: str
    description: str
    obs_dtype: str
    obs_shape: tuple
    stack: int
    action_dtype: str
    action_shape: tuple
    default_envs: int
    default_steps: int
    needs: tuple  # modules its recorder imports

    def signature(self) -> dict:
        """The table's fields: dtype and shape of each."""
        return {
            "obs": {"dtype": self.obs_dtype, "shape": list(self.obs_shape)},
            "action": {"dtype": self.action_dtype, "shape": list(self.action_shape)},
            "reward": {"dtype": "float32", "shape": []},
            "terminal": {"dtype": "bool", "shape": []},
        }

    def record(self, envs: int, steps: int, seed: int = 0) -> dict[str, np.ndarray]:
        """``envs`` episodes of ``steps`` transitions: frames (envs, steps + 1, *obs_shape),
        actions (envs, steps, *action_shape), rewards and terminals (envs, steps)."""
        for module in self.needs:
            try:
                importlib.import_module(module)
            except ModuleNotFoundError:
                raise MissingEnv(
                    f"workload {self.name} needs {module}: pip install 'flappy-dist[bench]' "
                    "(make install does)"
                ) from None
        return RECORDERS[self.name](self, envs, steps, seed)


WORKLOADS = {
    w.name: w
    for w in (
        Workload(
            "flappy", "Flappy Bird LIDAR, 16 x 180 float32", "float32", (180,), 16, "int64", (),
            64, 1600, ("numba",),
        ),
        Workload(
            "pong", "ALE Pong v5, 4 x 84x84 uint8", "uint8", (84, 84), 4, "int64", (),
            4, 5000, ("ale_py", "gymnasium"),
        ),
        Workload(
            "breakout", "ALE Breakout v5, 4 x 84x84 uint8", "uint8", (84, 84), 4, "int64", (),
            4, 5000, ("ale_py", "gymnasium"),
        ),
        Workload(
            "cheetah", "MuJoCo HalfCheetah-v5, 17 float32", "float32", (17,), 1, "float32", (6,),
            4, 5000, ("mujoco", "gymnasium"),
        ),
    )
}  # fmt: skip


def _stacked(frames, actions, rewards, terminals) -> dict[str, np.ndarray]:
    return {
        "frames": np.stack(frames, axis=1),
        "actions": np.stack(actions, axis=1),
        "rewards": np.stack(rewards, axis=1).astype(np.float32),
        "terminals": np.stack(terminals, axis=1),
    }


def _flappy(workload: Workload, envs: int, steps: int, seed: int) -> dict[str, np.ndarray]:
    from flappy_dist.env.game import FlappyBirdGame
    from flappy_dist.env.lidar import lidar_observation
    from flappy_dist.env.scripted import ScriptedPolicy

    game = FlappyBirdGame(envs, private_zone=15, score_limit=None)
    rngs = [np.random.default_rng(seed + i) for i in range(envs)]
    game.reset(np.arange(envs), rngs)
    policy = ScriptedPolicy()
    frames, actions, rewards, terminals = [lidar_observation(game.distances)], [], [], []
    for _ in range(steps):
        action = policy(game)
        reward, terminated, _, _ = game.step(action, rngs)
        if terminated.any():
            game.reset(np.flatnonzero(terminated), rngs)
        frames.append(lidar_observation(game.distances).astype(np.float32))
        actions.append(action)
        rewards.append(reward)
        terminals.append(terminated)
    frames[0] = frames[0].astype(np.float32)
    return _stacked(frames, actions, rewards, terminals)


ATARI_ROWS = (np.arange(84) * 210 / 84).astype(int)
ATARI_COLUMNS = (np.arange(84) * 160 / 84).astype(int)


def _gym(workload: Workload, envs: int, steps: int, seed: int) -> dict[str, np.ndarray]:
    """The envs played in a folder of their own: MuJoCo writes its warnings (a deprecated
    attribute of HalfCheetah's model) to MUJOCO_LOG.TXT in the working folder."""
    here = os.getcwd()
    with tempfile.TemporaryDirectory() as folder:
        os.chdir(folder)
        try:
            return _play(workload, envs, steps, seed)
        finally:
            os.chdir(here)


def _play(workload: Workload, envs: int, steps: int, seed: int) -> dict[str, np.ndarray]:
    import gymnasium

    if workload.name == "cheetah":
        make = lambda: gymnasium.make("HalfCheetah-v5")  # noqa: E731
        frame = lambda obs: obs.astype(np.float32)  # noqa: E731
    else:
        import ale_py

        gymnasium.register_envs(ale_py)
        game = workload.name.capitalize()
        make = lambda: gymnasium.make(f"ALE/{game}-v5", obs_type="grayscale", frameskip=4)  # noqa: E731
        frame = lambda obs: obs[ATARI_ROWS][:, ATARI_COLUMNS]  # noqa: E731
    frames, actions, rewards, terminals = [], [], [], []
    for i in range(envs):
        env = make()
        env.action_space.seed(seed + i)
        obs, _ = env.reset(seed=seed + i)
        row = [frame(obs)], [], [], []
        for _ in range(steps):
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                obs, _ = env.reset()
            row[0].append(frame(obs))
            row[1].append(np.asarray(action, workload.action_dtype))
            row[2].append(reward)
            row[3].append(terminated)
        env.close()
        for into, values in zip((frames, actions, rewards, terminals), row, strict=True):
            into.append(np.stack(values))
    return {
        "frames": np.stack(frames),
        "actions": np.stack(actions),
        "rewards": np.stack(rewards).astype(np.float32),
        "terminals": np.stack(terminals),
    }


RECORDERS = {"flappy": _flappy, "pong": _gym, "breakout": _gym, "cheetah": _gym}
