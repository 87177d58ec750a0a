"""A recurrent learner on a flappy-dist replay server: CartPole-v1 with its velocities hidden
(the agent sees the cart's position and the pole's angle only, so it must remember), written
step by step, sampled as sequences of 40 steps (B, 40, ...) with a mask, and each sequence's
priority sent back (R2D2's: 0.9 max + 0.1 mean of its |TD errors|). docs/replay.md, "Sequences".

    python docs/examples/replay_sequences.py                      # starts its own server
    python docs/examples/replay_sequences.py --server HOST:PORT   # a server started with
        flappy-dist server --config docs/examples/replay_sequences.yaml --port PORT

With torch installed it trains an LSTM Q-network on the sequences (the first 10 steps of each
only warm its state up: R2D2's burn-in); without it, it plays at random and the update is a
stand-in that still sends priorities. It exits 0 once it has written episodes, sampled sequences
and had priorities applied. Needs gymnasium: pip install gymnasium.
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

CONFIG = pathlib.Path(__file__).with_name("replay_sequences.yaml")
TABLE = "sequences"
SEEN = [0, 2]  # of CartPole's (position, velocity, angle, angular velocity)
BURN_IN = 10  # steps of each sequence that only warm the LSTM's state up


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
    """An LSTM Q-network on torch (a target copy, double Q-learning within each sequence);
    without torch, random actions and a stand-in update."""

    def __init__(self, seed: int, gamma: float = 0.99):
        self.rng = np.random.default_rng(seed)
        self.gamma = gamma
        self.updates = 0
        if torch is None:
            return
        torch.manual_seed(seed)
        self.q, self.target = QNet(), QNet()
        self.target.load_state_dict(self.q.state_dict())
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=1e-3)

    def begin_episode(self) -> None:
        self.state = None

    def act(self, obs: np.ndarray, epsilon: float) -> int:
        if torch is None:
            return int(self.rng.integers(2))
        with torch.no_grad():  # the state goes on, whatever the action
            q, self.state = self.q(torch.from_numpy(obs)[None, None], self.state)
        if self.rng.random() < epsilon:
            return int(self.rng.integers(2))
        return int(q[0, 0].argmax())

    def learn(self, batch: dict) -> np.ndarray:
        """One update from (B, L) sequences; returns each sequence's new priority."""
        mask = batch["mask"]
        if torch is None:  # no learning: priorities from how long each sequence is
            return 0.1 + mask.mean(axis=1)
        obs = torch.from_numpy(batch["obs"])
        action = torch.from_numpy(batch["action"])
        reward, done = torch.from_numpy(batch["reward"]), torch.from_numpy(batch["terminal"])
        real = torch.from_numpy(mask)
        q_all, _ = self.q(obs)
        with torch.no_grad():
            target_all, _ = self.target(obs)
        # step k learns from step k + 1 within the sequence: where both are the episode's, or
        # where step k ended it; the burn-in steps only warm the state up
        q = q_all[:, :-1].gather(2, action[:, :-1, None])[..., 0]
        best = q_all[:, 1:].detach().argmax(2, keepdim=True)
        bootstrap = target_all[:, 1:].gather(2, best)[..., 0] * (~done[:, :-1]).float()
        target = reward[:, :-1] + self.gamma * bootstrap
        valid = real[:, :-1] & (real[:, 1:] | done[:, :-1])
        valid[:, :BURN_IN] = False
        error = (target - q) * valid.float()
        loss = (error**2).sum() / valid.sum().clamp(min=1)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        if self.updates % 100 == 0:
            self.target.load_state_dict(self.q.state_dict())
        td = error.abs().detach().numpy()
        counted = np.maximum(valid.sum(1).numpy(), 1)
        return 0.9 * td.max(1) + 0.1 * td.sum(1) / counted + 1e-3


if torch is not None:

    class QNet(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.embed = torch.nn.Linear(len(SEEN), 32)
            self.lstm = torch.nn.LSTM(32, 64, batch_first=True)
            self.head = torch.nn.Linear(64, 2)

        def forward(self, obs, state=None):
            out, state = self.lstm(torch.relu(self.embed(obs)), state)
            return self.head(out), state


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--server",
        metavar="HOST:PORT",
        help="a server whose table 'sequences' has replay_sequences.yaml's signature "
        "(default: start one on a free port)",
    )
    parser.add_argument("--episodes", type=int, default=200, help="episodes to play")
    parser.add_argument("--batch-size", type=int, default=16, help="sequences per batch")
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
        obs = obs[SEEN]
        agent.begin_episode()
        epsilon = max(0.05, 1.0 - episode / (0.5 * args.episodes))
        done, total, steps = False, 0.0, 0
        while not done:
            action = agent.act(obs, epsilon)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            writer.append(obs=obs, action=action, reward=reward, terminal=terminated)
            obs, total, done = next_obs[SEEN], total + reward, terminated or truncated
            steps += 1
            if sampler is not None and steps % 4 == 0:  # an update every 4 steps
                batch = sampler.next()
                sampler.update_priorities(batch["key"], agent.learn(batch))
        writer.end_episode()  # its last sequences are padded (mask false after its end)
        writer.flush()
        returns.append(total)
        if sampler is None and table_info(client).size >= 50:  # min_size_to_sample
            sampler = Sampler(client, TABLE, args.batch_size)
        if (episode + 1) % 20 == 0:
            print(
                f"episode {episode + 1}: mean return of the last 20 {np.mean(returns[-20:]):.1f}"
                f", {agent.updates} updates, {time.monotonic() - start:.0f} s",
                flush=True,
            )
    writer.close()
    if sampler is None:
        print("the table never held 50 sequences: play more episodes (--episodes)")
        return 1
    sampler.close()  # sends the last priorities and waits for their answers
    info = table_info(client)
    print(
        f"table {TABLE!r}: {info.inserts:,} sequences of {info.sequence_length} steps written "
        f"(one every {info.sequence_period}), {info.samples:,} sampled, {info.priority_updates:,} "
        f"priorities applied (priority {info.priority_min:.3g} to {info.priority_max:.3g}); "
        f"learning: {'torch LSTM' if torch else 'none (random play)'}"
    )
    return 0 if info.inserts and info.samples and info.priority_updates else 1


def table_info(client: ReplayClient):
    return next(t for t in client.server_info().tables if t.name == TABLE)


if __name__ == "__main__":
    sys.exit(main())
