"""An actor process: plays a vector env with the newest published weights, writes every step.

All envs share one replay writer: one insert stream per actor, whatever its env count, each
env's episode sent in chunks of ``chunk_length`` steps. Inference is batched over the envs.
The first ``warmup_steps`` env steps, and every step until the learner has published weights,
take random actions; then actions are drawn from softmax(Q / temperature), each env's
temperature as ``actor.exploration`` says (agent/policy.py): with a ladder, this actor's envs
take its rungs of the fleet's (``fleet``: actor K of N). Newer weights are looked for every
``param_pull_steps`` env steps.
A reporter thread tells the server every few seconds about the actor (name, envs, env steps,
weights version) and the episodes it finished: ``flappy-dist stats`` shows the fleet.

The actor stops on SIGTERM/SIGINT, or when the published metadata carry ``stop=1`` (the
reporter reads them from each report's answer, so an actor held back by the rate limiter stops
too).
"""

import os
import socket
import threading
import time

import grpc
import numpy as np
import torch

from flappy_dist import children, published
from flappy_dist.agent.memory import FrameMemory
from flappy_dist.agent.model import MotionTransformer
from flappy_dist.agent.policy import boltzmann, fleet_rungs, ladder, temperature
from flappy_dist.agent.weights import from_bytes
from flappy_dist.config import Config
from flappy_dist.crashes import CrashRecorder
from flappy_dist.env import FlappyBirdVectorEnv
from flappy_dist.replay.client import ReplayClient, Security
from flappy_dist.replay.protocol import ReplayError
from flappy_dist.replay.writer import Writer, WriterCancelled

LOG_EVERY_S = 10.0  # progress lines
REPORT_EVERY_S = 2.0  # the actor's status and its finished episodes, to the server
WAIT_SAY_S = 5.0  # an actor held back this long says so, and again every WAIT_SAY_S


class Actor:
    def __init__(
        self,
        address: str,
        config: Config,
        envs: int | None = None,
        seed: int | None = None,  # None: drawn at random (and logged)
        timeout: float = 30.0,  # to connect, and for every unary call
        log=print,
        security: Security | None = None,
        fleet: tuple[int, int] = (0, 1),  # this actor is K of N (from 0): its ladder rungs
    ):
        self.address, self.config, self.timeout, self.log = address, config, timeout, log
        self.security = security
        self.envs = envs or config.actor.envs
        # each env's temperature with a ladder (0: greedy); None: one that decays for all
        self.temps = None
        if config.actor.exploration == "ladder":
            actor, actors = fleet
            rungs = ladder(self.envs * actors, config.actor)
            self.temps = rungs[fleet_rungs(self.envs, actor, actors)]
        self.seed = int(np.random.SeedSequence().entropy % 2**31) if seed is None else seed
        self.name = f"{socket.gethostname()}:{os.getpid()}"
        self.stop = threading.Event()
        self.model = MotionTransformer(config.model).eval()
        self.version = 0  # of the weights in self.model; 0: none yet, act randomly
        self.env_steps = 0
        self.episodes_done = 0
        self.recent_scores: list[int] = []  # of the last batch of episodes reported
        self._finished: list[dict] = []  # episodes not reported yet
        self.writer = None  # the replay writer, once open
        self.crash_writer = None  # and the crash table's (learner.crashes)
        self._report_lock = threading.Lock()

    def run(self) -> None:
        """Play until stopped; ReplayError if the server is lost, or its limiter holds the
        writer back, for longer than actor.reconnect_timeout_s."""
        with ReplayClient(self.address, self.timeout, self.security) as client:
            reporter = threading.Thread(target=self._report_periodically, args=(client,))
            reporter.start()
            try:
                self._play(client)
            finally:  # whatever ended the play, the reporter ends with it
                self.stop.set()
                reporter.join()
            self._report(client)  # the last episodes

    def _play(self, client: ReplayClient) -> None:
        cfg, n = self.config.actor, self.envs
        rng = np.random.default_rng(self.seed)
        self.writer = writer = Writer(
            client,
            cfg.table,
            cfg.chunk_length,
            max_in_flight=max(8, n),
            cancel=self.stop,
            timeout=cfg.reconnect_timeout_s,
            name=self.name,
        )
        crashes = self._crash_recorder(client)
        env = FlappyBirdVectorEnv(n, private_zone=cfg.private_zone, score_limit=cfg.score_limit)
        obs, _ = env.reset(seed=self.seed)
        memory = FrameMemory(n, self.config.model.frames)
        memory.reset(slice(None), obs)
        for i in range(n):
            writer.begin_episode(obs[i], env=i)
        starting = np.zeros(n, dtype=bool)
        lengths = np.zeros(n, dtype=np.int64)
        next_pull, logged_steps = 0, 0
        last_log = time.monotonic()
        try:
            while not self.stop.is_set():
                if self.env_steps >= next_pull:
                    self._pull(client)
                    next_pull = self.env_steps + cfg.param_pull_steps
                actions = self._act(memory, rng)
                before = obs
                obs, reward, terminated, truncated, infos = env.step(actions)
                memory.push(obs)
                memory.reset(starting, obs[starting])
                ended, playing = terminated | truncated, ~starting
                for i in range(n):
                    if starting[i]:  # this step reset env i: a new episode begins
                        writer.begin_episode(obs[i], env=i)
                        if crashes is not None:
                            crashes.begin(i)
                        continue
                    writer.step(actions[i], reward[i], terminated[i], obs[i], env=i)
                    if crashes is not None:
                        crashes.step(i, before[i], actions[i], reward[i], terminated[i], obs[i])
                    lengths[i] += 1
                    if ended[i]:
                        writer.end_episode(env=i)
                        cause = infos["crash"][i] if terminated[i] else "limit"
                        self._finish(int(infos["score"][i]), int(lengths[i]), cause, i)
                        lengths[i] = 0
                starting = ended  # autoreset: these envs start anew at the next step
                self.env_steps += int(playing.sum())
                now = time.monotonic()
                if now - last_log >= LOG_EVERY_S:
                    self._log_progress((self.env_steps - logged_steps) / (now - last_log))
                    last_log, logged_steps = now, self.env_steps
        except WriterCancelled:
            pass  # stopped while the rate limiter held a chunk back
        for open_writer in (writer, self.crash_writer):
            try:  # what is left of each episode, unless the limiter holds it
                if open_writer is not None:
                    open_writer.close()
            except WriterCancelled:
                pass

    def _crash_recorder(self, client: ReplayClient) -> CrashRecorder | None:
        """With learner.crashes: the steps before each crash, written into its table over an
        insert stream of their own."""
        crashes, cfg = self.config.learner.crashes, self.config.actor
        if crashes is None:
            return None
        self.crash_writer = Writer(
            client,
            crashes.table,
            cfg.chunk_length,
            cancel=self.stop,
            timeout=cfg.reconnect_timeout_s,
            name=self.name,
        )
        return CrashRecorder(self.crash_writer, self.envs, crashes.steps, self.config.model.frames)

    def _temperatures(self):
        """Each env's temperature now (an array with a ladder, else one for all)."""
        if self.temps is not None:
            return self.temps
        return temperature(self.env_steps, self.config.actor)

    def _finish(self, score: int, steps: int, cause: str, env: int) -> None:
        temps = self._temperatures()
        episode = {
            "actor": self.name,
            "score": score,
            "steps": steps,
            "cause": cause,
            "param_version": self.version,
            # the temperature env ``env`` plays at (at the episode's end, with a decay)
            "exploration": float(temps if self.temps is None else temps[env]),
        }
        with self._report_lock:
            self._finished.append(episode)
            self.episodes_done += 1

    def _act(self, memory: FrameMemory, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config.actor
        if self.version == 0 or self.env_steps < cfg.warmup_steps:
            return rng.integers(0, 2, self.envs)
        with torch.no_grad():
            q = self.model(torch.from_numpy(memory.frames)).numpy()
        return boltzmann(q, self._temperatures(), rng)

    def _pull(self, client: ReplayClient) -> None:
        try:
            newer = published.pull(client, self.version)
        except ReplayError as error:  # a server restarting: try again at the next pull
            self.log(f"actor {self.name}: no weights this time ({error})")
            return
        if newer is None:
            return
        params, blob = newer
        self.model.load_state_dict(from_bytes(blob).state_dict())
        self.version = params.version
        if params.stop:
            self.log(f"actor {self.name}: the learner asked to stop (version {params.version})")
            self.stop.set()

    def _report_periodically(self, client: ReplayClient) -> None:
        said = 0.0
        self._report(client)  # at once: the fleet knows the actor from its first second
        while not self.stop.wait(REPORT_EVERY_S):
            self._report(client)
            waiting = self.writer.waiting if self.writer is not None else None
            now = time.monotonic()
            if waiting and now - waiting[1] >= WAIT_SAY_S and now - said >= WAIT_SAY_S:
                self.log(
                    f"actor {self.name}: waiting for {waiting[0]} for {now - waiting[1]:.0f} s "
                    f"({self.env_steps:,} env steps so far)"
                )
                said = now

    def _report(self, client: ReplayClient) -> None:
        """Send the actor's status and finished episodes; keep the episodes for the next report
        if the server is unreachable. The answer carries the learner's stop flag."""
        with self._report_lock:
            finished, self._finished = self._finished, []
            status = {
                "name": self.name,
                "envs": self.envs,
                "env_steps": self.env_steps,
                "param_version": self.version,
                "episodes": self.episodes_done,
                "reconnects": self.writer.reconnects if self.writer else 0,
                "chunks_resent": self.writer.resent if self.writer else 0,
            }
        try:
            params = client.report_episodes(finished, status)
        except ReplayError as error:
            if error.code == grpc.StatusCode.UNAVAILABLE:
                with self._report_lock:
                    self._finished[:0] = finished
            else:
                self.log(f"actor {self.name}: {len(finished)} episodes not reported ({error})")
            return
        if finished:
            self.recent_scores = [e["score"] for e in finished]
        if published.parse(params).stop and not self.stop.is_set():
            self.log(f"actor {self.name}: the learner asked to stop (version {params.version})")
            self.stop.set()

    def _log_progress(self, rate: float) -> None:
        scores = self.recent_scores
        recent = f"mean score {np.mean(scores):.1f}, max {max(scores)}" if scores else "none"
        if self.temps is None:
            temps = f"temperature {temperature(self.env_steps, self.config.actor):.3f}"
        else:
            greedy = int((self.temps == 0).sum())
            warm = self.temps[self.temps > 0]
            span = f"{warm.max():.3g} to {warm.min():.3g}" if len(warm) else "none"
            temps = f"temperatures {span}, {greedy} envs greedy"
        writer = self.writer
        faults = (
            f"; {writer.reconnects} reconnects, {writer.resent} chunks resent, "
            f"{writer.episodes_lost} episodes begun anew"
            if writer.reconnects
            else ""
        )
        self.log(
            f"actor {self.name}: {self.env_steps:,} env steps, {rate:,.0f}/s; "
            f"episodes {self.episodes_done:,} (last reported: {recent}); "
            f"weights v{self.version}, {temps}{faults}"
        )


def run_actor(
    address: str,
    config: Config,
    envs: int | None,
    seed: int | None,
    timeout: float,
    security: Security | None = None,
    fleet: tuple[int, int] = (0, 1),
) -> int:
    torch.set_num_threads(1)
    log = lambda line: print(line, flush=True)  # noqa: E731
    actor = Actor(address, config, envs, seed, timeout, log, security, fleet)
    children.set_on_signals(actor.stop)
    print(f"actor {actor.name}: {actor.envs} envs, seed {actor.seed}, server {address}", flush=True)
    actor.run()
    print(f"actor {actor.name}: stopped after {actor.env_steps:,} env steps", flush=True)
    return 0
