"""Greedy evaluation: episodes batched on our game, or one at a time on the authors' env.

Episode k is seeded with seed + k on both, so it is the same game whatever else is played:
``envs`` slots side by side, N processes (``processes``) or a shard of a cluster's work
(``shard_ids``) give each episode's result exactly as one process does. Each record holds the
episode's number, pipes passed (``score``), ``steps``, what ended it (``cause``) and, for a
crash, where the bird touched the obstacle (``contact``, FlappyBirdGame.contact).

With a step budget (``steps``) episodes 0, 1, 2, ... are played until the envs together have
taken that many steps; those still running then end with cause ``budget``. The measure of a
strong bird is then **pipes per crash**: all pipes passed over all crashes (a bird's crashes
come at a steady rate per pipe: scores are geometric, docs/analysis.md), with a 95 % interval
from the Poisson count of crashes (``pipes_per_crash``).
"""

import math
import multiprocessing
import signal
import sys
import time
from collections.abc import Callable, Sequence
from queue import Empty

import numpy as np
import torch
from gymnasium.utils import seeding

from flappy_dist.agent.memory import FrameMemory
from flappy_dist.agent.model import MotionTransformer
from flappy_dist.agent.policy import greedy
from flappy_dist.agent.weights import from_bytes, to_bytes
from flappy_dist.children import end_with_parent
from flappy_dist.env.game import CRASH_CAUSES, FlappyBirdGame
from flappy_dist.env.lidar import lidar_observation

CAUSES = ("upper_pipe", "lower_pipe", "ground", "limit", "budget")
CRASHES = CAUSES[:3]
ALL_EPISODES = 10**12  # the ids of a step budget: as many as the steps take
# A matrix product over fewer rows than this takes another kernel on the CPU, whose bits differ
# in the last place: batches are padded up to it so that a row's Q-values never depend on how
# many episodes are played beside it.
MIN_FRAME_ROWS = 32
PROCESS_TIMEOUT_S = (
    60.0  # the longest eval processes may all stay silent (each reports every 0.5 s)
)

# (episodes done, crashes, the longest running episode's pipes, steps)
Report = Callable[[int, int, int, int], None]
# (episode ids, steps taken in each, frame stacks (B, T, 180), Q-values (B, 2)) of the playing envs
Observer = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], None]


@torch.no_grad()
def q_values(model: MotionTransformer, frames: np.ndarray, attention: list | None = None):
    """Q-values (B, 2) of frame stacks (B, T, 180), the same bits for a row in any batch."""
    rows = len(frames)
    padded = max(rows, math.ceil(MIN_FRAME_ROWS / model.config.frames))
    batch = torch.from_numpy(frames)
    if padded > rows:
        batch = torch.cat([batch, batch[-1:].expand(padded - rows, -1, -1)])
    layers = [] if attention is not None else None
    q = model(batch, layers)[:rows].numpy()
    if attention is not None:
        attention.extend(a[:rows] for a in layers)
    return q


def shard_ids(episodes: int, shard: int, shards: int) -> range:
    """The episodes of shard ``shard`` (0 to shards - 1) when ``episodes`` are split ``shards``
    ways: every shards-th, so that long and short ones spread evenly."""
    return range(shard, episodes, shards)


def episode_rng(seed: int, episode: int) -> np.random.Generator:
    return seeding.np_random(seed + episode)[0]


def _record(
    game: FlappyBirdGame, j: int, episode: int, steps: int, crash: int, uncrashed: str = "limit"
) -> dict:
    record = {"episode": episode, "score": int(game.score[j]), "steps": steps}
    record["cause"] = CRASH_CAUSES[crash] if crash else uncrashed
    if crash:
        record["contact"] = game.contact(j, crash)
    return record


@torch.no_grad()
def play_episodes(
    model: MotionTransformer,
    ids: Sequence[int],
    score_limit: int | None,
    seed: int = 0,
    private_zone: int | None = 15,
    envs: int = 64,
    report: Report | None = None,
    steps: int | None = None,
    crashes: int | None = None,
    observe: Observer | None = None,
) -> list[dict]:
    """Play the episodes ``ids`` greedily on our game, ``envs`` at a time, until they are done,
    the envs have taken ``steps`` steps or ``crashes`` episodes have crashed (then the running
    ones end, cause ``budget``); records in id order. ``observe``, if given, sees every step
    before it is taken: the playing envs' episode ids, their steps so far, frame stacks and
    Q-values."""
    model.eval()
    n = min(envs, len(ids))
    game = FlappyBirdGame(n, private_zone, score_limit)
    memory = FrameMemory(n, model.config.frames)
    rngs, pending = [None] * n, iter(ids)
    episode, lengths = np.full(n, -1), np.zeros(n, dtype=int)
    active = np.zeros(n, dtype=bool)
    records, total_steps, crashed, last_report = [], 0, 0, 0.0

    def start(j: int) -> None:
        k = next(pending, None)
        active[j] = k is not None
        if k is not None:
            episode[j], lengths[j], rngs[j] = k, 0, episode_rng(seed, k)
            game.reset([j], rngs)
            memory.reset([j], lidar_observation(game.distances[j])[None])

    for j in range(n):
        start(j)
    while active.any():
        playing = np.flatnonzero(active)
        actions = np.zeros(n, dtype=np.int64)
        frames = memory.frames[playing]  # a copy: the playing rows
        q = q_values(model, frames)
        if observe is not None:
            observe(episode[playing], lengths[playing], frames, q)
        actions[playing] = greedy(q)
        _, terminated, truncated, crash = game.step(actions, rngs, active)
        memory.push(lidar_observation(game.distances))
        lengths[playing] += 1
        total_steps += len(playing)
        for j in playing[(terminated | truncated)[playing]]:
            records.append(_record(game, j, int(episode[j]), int(lengths[j]), int(crash[j])))
            crashed += records[-1]["cause"] in CRASHES
            start(j)
        if (steps is not None and total_steps >= steps) or (
            crashes is not None and crashed >= crashes
        ):
            for j in np.flatnonzero(active):
                records.append(_record(game, j, int(episode[j]), int(lengths[j]), 0, "budget"))
            active[:] = False
        now = time.monotonic()
        if report is not None and now - last_report >= 0.5:
            last_report = now
            report(len(records), crashed, int(game.score[active].max(initial=0)), total_steps)
    if report is not None:
        report(len(records), crashed, 0, total_steps)
    return sorted(records, key=lambda r: r["episode"])


@torch.no_grad()
def play_reference_episodes(
    model: MotionTransformer,
    ids: Sequence[int],
    score_limit: int | None,
    seed: int = 0,
    report: Report | None = None,
    steps: int | None = None,
    crashes: int | None = None,
) -> list[dict]:
    """The same on the authors' env (flappy-bird-gymnasium 0.4.0, private zone 30), one episode
    at a time. Its info has no crash cause: ours, and the contact, are found from its state."""
    import gymnasium

    try:
        import flappy_bird_gymnasium  # noqa: F401  (registers FlappyBird-v0)
    except ImportError:
        raise RuntimeError(
            "--reference needs the authors' env: pip install 'flappy-dist[paper]'"
        ) from None
    model.eval()
    env = gymnasium.make("FlappyBird-v0", use_lidar=True, score_limit=score_limit).unwrapped
    memory = FrameMemory(1, model.config.frames)
    records, total_steps, crashed, last_report = [], 0, 0, 0.0
    for k in ids:
        obs, info = env.reset(seed=seed + k)
        memory.reset(slice(None), _as_ours(obs)[None])
        length, terminated, truncated, cut = 0, False, False, False
        while not (terminated or truncated or cut):
            action = int(greedy(q_values(model, memory.frames))[0])
            obs, _, terminated, truncated, info = env.step(action)
            memory.push(_as_ours(obs)[None])
            length += 1
            cut = steps is not None and total_steps + length >= steps
            now = time.monotonic()
            if report is not None and now - last_report >= 0.5:
                last_report = now
                report(len(records), crashed, int(info["score"]), total_steps + length)
        total_steps += length
        game = _reference_game(env)
        crash = int(game.crashes()[0]) if terminated else 0
        records.append(_record(game, 0, k, length, crash, "budget" if cut else "limit"))
        crashed += records[-1]["cause"] in CRASHES
        if cut or (crashes is not None and crashed >= crashes):
            break
    env.close()
    if report is not None:
        report(len(records), crashed, 0, total_steps)
    return records


def _as_ours(obs: np.ndarray) -> np.ndarray:
    """The reference's float64 LIDAR as our env gives it: clipped to [0, 1], float32."""
    return np.clip(obs, 0.0, 1.0).astype(np.float32)


def _reference_game(env) -> FlappyBirdGame:
    """A one-game FlappyBirdGame holding the authors' env's bird and pipes."""
    game = FlappyBirdGame(1, None, None)
    upper = sorted(env._upper_pipes, key=lambda p: p["x"])
    lower = sorted(env._lower_pipes, key=lambda p: p["x"])
    game.player_y[0] = env._player_y
    game.pipe_x[0] = [p["x"] for p in upper]
    game.upper_y[0] = [p["y"] for p in upper]
    game.lower_y[0] = [p["y"] for p in lower]
    game.score[0] = env._score
    return game


def pipes_per_crash(pipes: int, crashes: int) -> tuple[float | None, float, float | None]:
    """pipes / crashes and its 95 % interval, from the exact Poisson interval of the crash
    count (Garwood's; a square-root normal one past 200 crashes). None: no crash (infinite)."""
    low, high = _poisson_interval(crashes)
    return (
        pipes / crashes if crashes else None,
        pipes / high,
        pipes / low if low > 0 else None,
    )


def _poisson_interval(count: int) -> tuple[float, float]:
    """The 95 % interval of a Poisson mean from one count."""
    if count > 200:
        return (math.sqrt(count) - 0.98) ** 2, (math.sqrt(count + 1) + 0.98) ** 2

    def at_most(c: int, mean: float) -> float:  # P(X <= c)
        term = total = math.exp(-mean)
        for k in range(1, c + 1):
            term *= mean / k
            total += term
        return total

    def solve(f, target: float) -> float:  # f falls from 1 to 0 as the mean grows
        lo, hi = 0.0, 10.0 * count + 20.0
        for _ in range(100):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if f(mid) > target else (lo, mid)
        return (lo + hi) / 2

    low = 0.0 if count == 0 else solve(lambda m: at_most(count - 1, m), 0.975)
    return low, solve(lambda m: at_most(count, m), 0.025)


def summary(records: list[dict]) -> dict:
    """Scores of the episodes that ended (by a crash or the score limit; those a step budget
    cut short count in pipes per crash only), and pipes per crash over all of them."""
    scores = [r["score"] for r in records if r["cause"] != "budget"]
    pipes = int(sum(r["score"] for r in records))
    crashes = sum(r["cause"] in CRASHES for r in records)
    ratio, low, high = pipes_per_crash(pipes, crashes)
    return {
        "episodes": len(records),
        "scores": scores,
        "mean_score": float(np.mean(scores)) if scores else None,
        "median_score": float(np.median(scores)) if scores else None,
        "max_score": int(max(r["score"] for r in records)),
        "steps": int(sum(r["steps"] for r in records)),
        "pipes": pipes,
        "crashes_total": crashes,
        "pipes_per_crash": ratio,
        "pipes_per_crash_95": [low, high],
        "crashes": {cause: sum(r["cause"] == cause for r in records) for cause in CAUSES},
        "per_episode": records,
    }


class Progress:
    """Episodes done, the pipes of the longest running episode, steps per second and the time
    left at the rate so far, on stderr: one self-rewriting line on a terminal, else (a log) a
    line every ``LOG_EVERY_S`` seconds and at the end. With a budget of ``steps`` (and of
    ``crashes``, which may end it first) the crashes so far too, and the time left is that of
    whichever budget is nearer its end."""

    LOG_EVERY_S = 60.0

    def __init__(
        self, total: int, label: str, steps: int | None = None, crashes: int | None = None
    ):
        """``total`` episodes, or a budget of ``steps``."""
        self.total, self.label, self.start = total, label, time.monotonic()
        self.budget, self.crash_budget = steps, crashes
        self.terminal = sys.stderr.isatty()
        self.last_line = self.start

    def __call__(self, done: int, crashed: int, longest: int, steps: int) -> None:
        now = time.monotonic()
        elapsed = now - self.start
        if self.budget is not None:
            share = max(steps / self.budget, crashed / (self.crash_budget or math.inf))
            of = f" of {self.crash_budget}" if self.crash_budget else ""
            count = f"{done} episodes, {crashed} crashes{of}"
        else:
            share, count = done / self.total, f"{done}/{self.total} episodes"
        eta = f"{_minutes(elapsed * max(0.0, 1 - share) / share)} left" if share else "ETA ?"
        line = (
            f"{self.label}: {count}, longest running {longest:,} pipes, "
            f"{steps:,} steps, {steps / max(elapsed, 1e-9):,.0f} steps/s, {eta}"
        )
        if self.terminal:
            print(f"\r{line:<100}", end="\n" if share >= 1 else "", file=sys.stderr, flush=True)
        elif share >= 1 or now - self.last_line >= self.LOG_EVERY_S:
            self.last_line = now
            print(line, file=sys.stderr, flush=True)


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.0f} min" if seconds >= 120 else f"{seconds:.0f} s"


def evaluate(
    model: MotionTransformer,
    ids: Sequence[int],
    score_limit: int | None,
    seed: int = 0,
    private_zone: int | None = 15,
    envs: int = 64,
    reference: bool = False,
    processes: int = 1,
    report: Report | None = None,
    steps: int | None = None,
    crashes: int | None = None,
) -> dict:
    """Play the episodes ``ids`` (in ``processes`` processes, each taking every processes-th
    one; with a step budget ``steps``, each process an equal share of it, and of ``crashes``,
    the crashes after which it stops early) and summarise them;
    the records are those of one process, merged in id order. ``ids`` may be a range of
    ALL_EPISODES with a step budget."""
    play = dict(
        score_limit=score_limit,
        seed=seed,
        private_zone=private_zone,
        envs=envs,
        reference=reference,
        steps=None if steps is None else math.ceil(steps / processes),
        crashes=None if crashes is None else math.ceil(crashes / processes),
    )
    if processes == 1:
        return summary(_play(model, ids, play, report))
    return summary(_play_in_processes(model, ids, play, processes, report))


def _play(model, ids, play: dict, report: Report | None) -> list[dict]:
    """``ids`` played as ``evaluate``'s arguments ``play`` say, in this process."""
    limit, seed, steps, crashes = (play[k] for k in ("score_limit", "seed", "steps", "crashes"))
    if play["reference"]:  # the released env has its own zone and plays one at a time
        return play_reference_episodes(model, ids, limit, seed, report, steps, crashes)
    zone, envs = play["private_zone"], play["envs"]
    return play_episodes(model, ids, limit, seed, zone, envs, report, steps, crashes)


def _play_in_processes(model, ids, play: dict, processes: int, report) -> list[dict]:
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    blob, parts = to_bytes(model), [ids[i::processes] for i in range(processes)]
    workers = [
        context.Process(target=_worker, args=(blob, part, play, i, queue), daemon=True)
        for i, part in enumerate(parts)
        if part
    ]
    for worker in workers:
        worker.start()
    progress = {i: (0, 0, 0, 0) for i in range(len(workers))}
    records, finished, heard = [], set(), time.monotonic()
    try:
        while len(finished) < len(workers):
            _check_workers(workers, finished, time.monotonic() - heard)
            try:
                kind, i, payload = queue.get(timeout=1.0)
            except Empty:
                continue
            heard = time.monotonic()
            if kind == "error":
                raise RuntimeError(f"eval process {i}: {payload}")
            if kind == "done":
                records += payload
                finished.add(i)
            else:
                progress[i] = payload
            if report is not None:
                done, crashed, longest, steps = zip(*progress.values(), strict=True)
                report(sum(done), sum(crashed), max(longest), sum(steps))
    finally:
        for i, worker in enumerate(workers):
            if i not in finished:  # an error or Ctrl-C: the others stop now, not in turn
                worker.terminate()
        for worker in workers:
            worker.join(timeout=5.0)
    return sorted(records, key=lambda r: r["episode"])


def _check_workers(workers, finished: set, silent_s: float) -> None:
    """RuntimeError if a process died before its result came (one that exits 0 has sent it),
    or all have been silent for PROCESS_TIMEOUT_S (each reports twice a second as it plays).
    Checked at every message, so a death is named within a second."""
    for i, worker in enumerate(workers):
        if i not in finished and worker.exitcode not in (None, 0):
            raise RuntimeError(
                f"eval process {i} ended (exit code {worker.exitcode}) before its episodes were "
                "done: out of memory? try fewer --processes"
            )
    if silent_s > PROCESS_TIMEOUT_S:
        raise RuntimeError(f"no eval process has reported for {PROCESS_TIMEOUT_S:.0f} s")


def _worker(blob: bytes, ids: list[int], play: dict, index: int, queue) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops the run on Ctrl-C
    # the parent killed: nobody waits for these episodes (the kernel's signal, not a check
    # between reports, which a loaded machine let run for over 10 s)
    end_with_parent(multiprocessing.parent_process().pid)
    torch.set_num_threads(1)

    def report(*progress) -> None:
        queue.put(("progress", index, progress))

    try:
        model = from_bytes(blob)
        queue.put(("done", index, _play(model, ids, play, report)))
    except Exception as error:  # reported to the parent, which names it
        queue.put(("error", index, f"{type(error).__name__}: {error}"))
