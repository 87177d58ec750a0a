"""Your own RL loop on a flappy-dist replay server: CartPole-v1 transitions written, sampled by
priority, and their priorities sent back (docs/replay.md walks through it).

    python docs/examples/replay_cartpole.py                      # starts its own server
    python docs/examples/replay_cartpole.py --server HOST:PORT   # a server started with
        flappy-dist server --config docs/examples/replay_cartpole.yaml --port PORT

With torch installed it trains a small DQN (double Q-learning, importance weights from each
item's probability); without it, it plays at random and still samples and sends priorities.
It exits 0 once it has written episodes, sampled batches and had priorities applied.
Needs gymnasium: pip install gymnasium.
"""

import argparse
import pathlib
import socket
import subprocess
import sys
import time

import gymnasium
import numpy as np

from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.sampler import Sampler
from flappy_dist.replay.writer import Writer

try:
    import torch
except ModuleNotFoundError:  # a core install: random play
    torch = None

CONFIG = pathlib.Path(__file__).with_name("replay_cartpole.yaml")
TABLE = "cartpole"


def start_server() -> tuple[subprocess.Popen, str]:
    """`flappy-dist server` with this example's config on a free port of 127.0.0.1."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = subprocess.Popen(
        [sys.executable, "-m", "flappy_dist", "server", "--config", str(CONFIG)]
        + ["--host", "127.0.0.1", "--port", str(port)],
        stdout=subprocess.DEVNULL,
    )
    return server, f"127.0.0.1:{port}"


class Agent:
    """A small dueling-free DQN on torch; without torch, random actions and no learning."""

    def __init__(self, seed: int, gamma: float = 0.99):
        self.rng = np.random.default_rng(seed)
        self.gamma = gamma
        self.updates = 0
        if torch is None:
            return
        torch.manual_seed(seed)

        def net():
            return torch.nn.Sequential(
                torch.nn.Linear(4, 64), torch.nn.ReLU(), torch.nn.Linear(64, 2)
            )

        self.q, self.target = net(), net()
        self.target.load_state_dict(self.q.state_dict())
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=1e-3)

    def act(self, obs: np.ndarray, epsilon: float) -> int:
        if torch is None or self.rng.random() < epsilon:
            return int(self.rng.integers(2))
        with torch.no_grad():
            return int(self.q(torch.from_numpy(obs)).argmax())

    def learn(self, batch: dict, beta: float = 0.4) -> np.ndarray:
        """One update from a sampled batch; returns each item's new priority (|TD error|)."""
        if torch is None:  # no learning: priorities from how far the pole leans
            return 0.1 + np.abs(batch["obs"][:, 0, 2])
        obs, next_obs = (torch.from_numpy(batch[k][:, 0]) for k in ("obs", "next_obs"))
        action = torch.from_numpy(batch["action"])
        reward = torch.from_numpy(batch["reward"])
        done = torch.from_numpy(batch["terminal"]).float()
        with torch.no_grad():
            best = self.q(next_obs).argmax(1, keepdim=True)  # double Q-learning
            target = reward + self.gamma * (1 - done) * self.target(next_obs).gather(1, best)[:, 0]
        q = self.q(obs).gather(1, action[:, None])[:, 0]
        # importance weights undo the prioritized draw: (N * P(i)) ** -beta, at most 1
        weights = (batch["table_size"] * batch["probability"]) ** -beta
        weights = torch.from_numpy(weights / weights.max()).float()
        error = target - q
        loss = (weights * torch.nn.functional.smooth_l1_loss(q, target, reduction="none")).mean()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        if self.updates % 200 == 0:
            self.target.load_state_dict(self.q.state_dict())
        return error.abs().detach().numpy() + 1e-3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--server",
        metavar="HOST:PORT",
        help="a server whose table 'cartpole' has replay_cartpole.yaml's signature "
        "(default: start one on a free port)",
    )
    parser.add_argument("--episodes", type=int, default=200, help="episodes to play")
    parser.add_argument("--batch-size", type=int, default=64, help="items per sampled batch")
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
    env = gymnasium.make("CartPole-v1")
    agent = Agent(args.seed)
    writer = Writer(client, TABLE)  # checks each step against the table's signature
    sampler = None
    returns, start = [], time.monotonic()
    for episode in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + episode)
        epsilon = max(0.05, 1.0 - episode / (0.5 * args.episodes))
        done, total = False, 0.0
        while not done:
            action = agent.act(obs, epsilon)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            # a step: the observation and what followed it
            writer.append(obs=obs, action=action, reward=reward, terminal=terminated)
            obs, total, done = next_obs, total + reward, terminated or truncated
            if sampler is not None:  # one update per step once the table may be sampled
                batch = sampler.next()
                sampler.update_priorities(batch["key"], agent.learn(batch))
        writer.end_episode(obs=obs)  # the last observation: the last step's next_obs
        writer.flush()  # every step in the table before the next episode
        returns.append(total)
        if sampler is None and table_info(client).size >= 500:  # min_size_to_sample
            sampler = Sampler(client, TABLE, args.batch_size)
        if (episode + 1) % 20 == 0:
            print(
                f"episode {episode + 1}: mean return of the last 20 {np.mean(returns[-20:]):.1f}"
                f", {agent.updates} updates, {time.monotonic() - start:.0f} s",
                flush=True,
            )
    writer.close()
    if sampler is None:
        print("the table never held 500 items: play more episodes (--episodes)")
        return 1
    sampler.close()  # sends the last priorities and waits for their answers
    info = table_info(client)
    print(
        f"table {TABLE!r}: {info.inserts:,} items written, {info.samples:,} sampled, "
        f"{info.priority_updates:,} priorities applied (priority {info.priority_min:.3g} to "
        f"{info.priority_max:.3g}); learning: {'torch DQN' if torch else 'none (random play)'}"
    )
    return 0 if info.inserts and info.samples and info.priority_updates else 1


def table_info(client: ReplayClient):
    return next(t for t in client.server_info().tables if t.name == TABLE)


if __name__ == "__main__":
    sys.exit(main())
