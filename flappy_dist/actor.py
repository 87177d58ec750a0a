"""An actor process: plays a vector env with the newest published weights, writes every step.

Each env has its own replay writer (one insert stream, chunks of ``chunk_length`` steps).
Inference is batched over the envs. The first ``warmup_steps`` env steps, and every step until
the learner has published weights, take random actions; then actions are drawn from
softmax(Q / temperature). Newer weights are looked for every ``param_pull_steps`` env steps.
Finished episodes are reported to the server in batches (``flappy-dist stats`` shows them).

The actor stops on SIGTERM/SIGINT, or when the published metadata carry ``stop=1`` (a watcher
thread looks every few seconds, so an actor held back by the rate limiter stops too).
"""

import os
import signal
import socket
import threading
import time

import grpc
import numpy as np
import torch

from flappy_dist.agent.memory import FrameMemory
from flappy_dist.agent.model import MotionTransformer
from flappy_dist.agent.policy import boltzmann, temperature
from flappy_dist.agent.weights import from_bytes
from flappy_dist.config import Config
from flappy_dist.env import FlappyBirdVectorEnv
from flappy_dist.replay.client import ReplayClient, ReplayError, WriterCancelled

STOP_POLL_S = 2.0  # how often the watcher asks the server for the stop flag
LOG_EVERY_S = 10.0  # progress lines
REPORT_EVERY_S = 2.0  # finished episodes, to the server
INSERT_TIMEOUT_S = 600.0  # how long the rate limiter may hold a chunk back before it is an error


class Actor:
    def __init__(
        self,
        address: str,
        config: Config,
        envs: int | None = None,
        seed: int = 0,
        timeout: float = 30.0,  # to connect, and for every unary call
        log=print,
    ):
        self.address, self.config, self.timeout, self.log = address, config, timeout, log
        self.envs = envs or config.actor.envs
        self.seed = seed
        self.name = f"{socket.gethostname()}:{os.getpid()}"
        self.stop = threading.Event()
        self.model = MotionTransformer(config.model).eval()
        self.version = 0  # of the weights in self.model; 0: none yet, act randomly
        self.env_steps = 0
        self.episodes_done = 0
        self.recent_scores: list[int] = []  # of the last batch of episodes reported

    def run(self) -> None:
        """Play until stopped; ReplayError if the server is lost for longer than the writers'
        reconnect timeout."""
        cfg, n = self.config.actor, self.envs
        rng = np.random.default_rng(self.seed)
        with ReplayClient(self.address, timeout=self.timeout) as client:
            watcher = threading.Thread(target=self._watch_stop, args=(client,), daemon=True)
            watcher.start()
            writers = [
                client.writer(
                    cfg.table, cfg.chunk_length, cancel=self.stop, timeout=INSERT_TIMEOUT_S
                )
                for _ in range(n)
            ]
            env = FlappyBirdVectorEnv(n, private_zone=cfg.private_zone, score_limit=cfg.score_limit)
            obs, _ = env.reset(seed=self.seed)
            memory = FrameMemory(n, self.config.model.frames)
            memory.reset(slice(None), obs)
            for i in range(n):
                writers[i].begin_episode(obs[i])
            starting = np.zeros(n, dtype=bool)
            lengths = np.zeros(n, dtype=np.int64)
            finished: list[dict] = []
            next_pull, logged_steps = 0, 0
            last_log = last_report = time.monotonic()
            try:
                while not self.stop.is_set():
                    if self.env_steps >= next_pull:
                        self._pull(client)
                        next_pull = self.env_steps + cfg.param_pull_steps
                    actions = self._act(memory, rng)
                    obs, reward, terminated, truncated, infos = env.step(actions)
                    memory.push(obs)
                    memory.reset(starting, obs[starting])
                    ended, playing = terminated | truncated, ~starting
                    for i in range(n):
                        if starting[i]:  # this step reset env i: a new episode begins
                            writers[i].begin_episode(obs[i])
                            continue
                        writers[i].step(actions[i], reward[i], terminated[i], obs[i])
                        lengths[i] += 1
                        if ended[i]:
                            writers[i].end_episode()
                            cause = infos["crash"][i] if terminated[i] else "limit"
                            finished.append(
                                {
                                    "actor": self.name,
                                    "score": int(infos["score"][i]),
                                    "steps": int(lengths[i]),
                                    "cause": cause,
                                    "param_version": self.version,
                                }
                            )
                            lengths[i] = 0
                    starting = ended  # autoreset: these envs start anew at the next step
                    self.env_steps += int(playing.sum())
                    now = time.monotonic()
                    if now - last_report >= REPORT_EVERY_S and self._report(client, finished):
                        finished, last_report = [], now
                    if now - last_log >= LOG_EVERY_S:
                        self._log_progress((self.env_steps - logged_steps) / (now - last_log))
                        last_log, logged_steps = now, self.env_steps
            except WriterCancelled:
                pass  # stopped while the rate limiter held a chunk back
            self._report(client, finished)
            for writer in writers:  # what is left of each episode, unless the limiter holds it
                try:
                    writer.close()
                except WriterCancelled:
                    pass
            self.stop.set()

    def _act(self, memory: FrameMemory, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config.actor
        if self.version == 0 or self.env_steps < cfg.warmup_steps:
            return rng.integers(0, 2, self.envs)
        with torch.no_grad():
            q = self.model(torch.from_numpy(memory.frames)).numpy()
        return boltzmann(q, temperature(self.env_steps, cfg), rng)

    def _pull(self, client: ReplayClient) -> None:
        try:
            newer = client.get_params(newer_than=self.version)
        except ReplayError as error:  # a server restarting: try again at the next pull
            self.log(f"actor {self.name}: no weights this time ({error})")
            return
        if newer is None:
            return
        version, blob, metadata = newer
        self.model.load_state_dict(from_bytes(blob).state_dict())
        self.version = version
        if metadata.get("stop") == "1":
            self.log(f"actor {self.name}: the learner asked to stop (version {version})")
            self.stop.set()

    def _watch_stop(self, client: ReplayClient) -> None:
        while not self.stop.wait(STOP_POLL_S):
            try:
                if client.server_info().params.metadata.get("stop") == "1":
                    self.stop.set()
            except Exception:  # the server restarting: the main loop reconnects or fails
                continue

    def _report(self, client: ReplayClient, finished: list[dict]) -> bool:
        """Send finished episodes; False (keep them for later) if the server is unreachable."""
        if not finished:
            return True
        try:
            client.report_episodes(finished)
        except ReplayError as error:
            if error.code != grpc.StatusCode.UNAVAILABLE:
                raise
            return False
        self.episodes_done += len(finished)
        self.recent_scores = [e["score"] for e in finished]
        return True

    def _log_progress(self, rate: float) -> None:
        scores = self.recent_scores
        recent = f"mean score {np.mean(scores):.1f}, max {max(scores)}" if scores else "none"
        temp = temperature(self.env_steps, self.config.actor)
        self.log(
            f"actor {self.name}: {self.env_steps:,} env steps, {rate:,.0f}/s; "
            f"episodes {self.episodes_done:,} (last reported: {recent}); "
            f"weights v{self.version}, temperature {temp:.3f}"
        )


def run_actor(address: str, config: Config, envs: int | None, seed: int, timeout: float) -> int:
    torch.set_num_threads(1)
    actor = Actor(address, config, envs, seed, timeout, log=lambda line: print(line, flush=True))
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: actor.stop.set())
    actor.run()
    print(f"actor {actor.name}: stopped after {actor.env_steps:,} env steps", flush=True)
    return 0
