"""Atari on a flappy-dist replay server: ALE Pong frames written once each, sampled as stacks
of 4 (the table stacks them, not the env) by priority, and their priorities sent back.

    python docs/examples/replay_atari.py                      # starts its own server
    python docs/examples/replay_atari.py --server HOST:PORT   # a server started with
        flappy-dist server --config docs/examples/replay_atari.yaml --port PORT

With torch installed it trains a small convolutional DQN on the sampled stacks; without it, it
plays at random and still samples and sends priorities. It exits 0 once it has written steps,
sampled batches and had priorities applied. Needs ale-py (pip install ale-py gymnasium; the
ROMs come with it).
"""

import argparse
import pathlib
import subprocess
import sys
import time

import ale_py
import gymnasium
import numpy as np

from flappy_dist import children
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.sampler import Sampler
from flappy_dist.replay.writer import Writer

try:
    import torch
except ModuleNotFoundError:  # a core install: random play
    torch = None

CONFIG = pathlib.Path(__file__).with_name("replay_atari.yaml")
TABLE = "atari"
ROWS = (np.arange(84) * 210 / 84).astype(int)  # 210x160 grayscale to 84x84, by indexing
COLUMNS = (np.arange(84) * 160 / 84).astype(int)


def frame(obs: np.ndarray) -> np.ndarray:
    return obs[ROWS][:, COLUMNS]


class Agent:
    """A small convolutional DQN on torch; without torch, random actions and no learning."""

    def __init__(self, actions: int, seed: int, gamma: float = 0.99):
        self.rng, self.actions, self.gamma = np.random.default_rng(seed), actions, gamma
        self.updates = 0
        if torch is None:
            return
        torch.manual_seed(seed)

        def net():
            return torch.nn.Sequential(
                torch.nn.Conv2d(4, 16, 8, stride=4), torch.nn.ReLU(),
                torch.nn.Conv2d(16, 32, 4, stride=2), torch.nn.ReLU(), torch.nn.Flatten(),
                torch.nn.Linear(32 * 9 * 9, 128), torch.nn.ReLU(), torch.nn.Linear(128, actions),
            )  # fmt: skip

        self.q, self.target = net(), net()
        self.target.load_state_dict(self.q.state_dict())
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=1e-4)

    def act(self, stack: np.ndarray, epsilon: float) -> int:
        if torch is None or self.rng.random() < epsilon:
            return int(self.rng.integers(self.actions))
        with torch.no_grad():
            return int(self.q(torch.from_numpy(stack[None]).float() / 255).argmax())

    def learn(self, batch: dict, beta: float = 0.4) -> np.ndarray:
        """One update from a batch of (B, 4, 84, 84) uint8 stacks; each item's new priority."""
        if torch is None:  # no learning: priorities from how much the frames change
            change = np.abs(batch["next_obs"][:, -1].astype(np.int16) - batch["obs"][:, -1])
            return 0.1 + change.mean(axis=(1, 2))
        obs, next_obs = (torch.from_numpy(batch[k]).float() / 255 for k in ("obs", "next_obs"))
        action = torch.from_numpy(batch["action"])
        reward = torch.from_numpy(batch["reward"]).clamp(-1, 1)
        done = torch.from_numpy(batch["terminal"]).float()
        with torch.no_grad():
            target = reward + self.gamma * (1 - done) * self.target(next_obs).max(1).values
        q = self.q(obs).gather(1, action[:, None])[:, 0]
        weights = (batch["table_size"] * batch["probability"]) ** -beta  # importance weights
        weights = torch.from_numpy(weights / weights.max()).float()
        loss = (weights * torch.nn.functional.smooth_l1_loss(q, target, reduction="none")).mean()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        if self.updates % 250 == 0:
            self.target.load_state_dict(self.q.state_dict())
        return (target - q).abs().detach().numpy() + 1e-3


def start_server() -> tuple[subprocess.Popen, str]:
    """`flappy-dist server` with this example's config on a free port of 127.0.0.1."""
    port = children.free_port()
    args = ["server", "--config", str(CONFIG), "--host", "127.0.0.1", "--port", str(port)]
    return children.start(args, stdout=subprocess.DEVNULL), f"127.0.0.1:{port}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--server",
        metavar="HOST:PORT",
        help="a server whose table 'atari' has replay_atari.yaml's signature "
        "(default: start one on a free port)",
    )
    parser.add_argument("--game", default="Pong", help="the ALE game (default Pong)")
    parser.add_argument("--steps", type=int, default=3000, help="env steps to play")
    parser.add_argument("--batch-size", type=int, default=32, help="items per sampled batch")
    parser.add_argument("--learn-every", type=int, default=4, help="env steps per update")
    parser.add_argument("--seed", type=int, default=0, help="the env's and the agent's seed")
    args = parser.parse_args()
    server, address = (None, args.server) if args.server else start_server()
    try:
        with ReplayClient(address, timeout=30) as client:
            return play(client, args)
    finally:
        if server is not None:
            server.terminate()
            server.wait(30)


def play(client: ReplayClient, args) -> int:
    gymnasium.register_envs(ale_py)
    env = gymnasium.make(f"ALE/{args.game}-v5", obs_type="grayscale", frameskip=4)
    agent = Agent(int(env.action_space.n), args.seed)
    writer = Writer(client, TABLE)  # checks each step against the table's signature
    sampler, start = None, time.monotonic()
    obs, _ = env.reset(seed=args.seed)
    stack = np.repeat(frame(obs)[None], 4, axis=0)  # only to act on: the table keeps frames
    for step in range(1, args.steps + 1):
        epsilon = max(0.1, 1.0 - step / args.steps)
        action = agent.act(stack, epsilon)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        # a step: this frame and what followed it; the table stores each frame once
        writer.append(obs=frame(obs), action=action, reward=reward, terminal=terminated)
        obs = next_obs
        stack = np.concatenate([stack[1:], frame(obs)[None]])
        if terminated or truncated:
            writer.end_episode(obs=frame(obs))  # the last frame: the last step's next_obs
            obs, _ = env.reset()
            stack = np.repeat(frame(obs)[None], 4, axis=0)
        if sampler is None and step % 250 == 0:
            writer.flush()
            if table_info(client).size >= 1000:  # min_size_to_sample
                sampler = Sampler(client, TABLE, args.batch_size)
        if sampler is not None and step % args.learn_every == 0:
            batch = sampler.next()  # obs, next_obs: (B, 4, 84, 84) uint8
            sampler.update_priorities(batch["key"], agent.learn(batch))
        if step % 1000 == 0:
            print(f"step {step}: {agent.updates} updates, {time.monotonic() - start:.0f} s")
    writer.close()
    if sampler is None:
        print("the table never held 1,000 items: play more steps (--steps)")
        return 1
    sampler.close()  # sends the last priorities and waits for their answers
    info = table_info(client)
    obs_storage = info.storage["obs"]
    print(
        f"table {TABLE!r}: {info.inserts:,} items written, {info.samples:,} sampled, "
        f"{info.priority_updates:,} priorities applied; frames stored as {obs_storage.form}, "
        f"{obs_storage.stored_bytes / max(1, obs_storage.raw_bytes):.1%} of their raw bytes; "
        f"learning: {'torch DQN' if torch else 'none (random play)'}"
    )
    return 0 if info.inserts and info.samples and info.priority_updates else 1


def table_info(client: ReplayClient):
    return next(t for t in client.server_info().tables if t.name == TABLE)


if __name__ == "__main__":
    sys.exit(main())
