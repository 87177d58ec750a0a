"""``flappy-dist bench replay --workload sequences`` (and ``sequences-pong``): R2D2-style
sequence items, ours and Reverb's.

Episodes of an observation, an int64 action, a float32 reward and a bool terminal flag, written
step by step into a table whose items are sequences of 80 steps, one every 40 (R2D2's); an
episode's last sequences padded. The observation: ``sequences``, a float32 [64] (standard normal
values: as incompressible as a robot's proprioception, the worst case for any store; episodes of
500-1,500 steps), stored raw; ``sequences-pong``, ALE Pong's 84x84 uint8 frames of random play
(``workloads.py``'s recording, one episode per game), stored lz4 (its codec in our table). Three
processes as in production: the server, one writer, one sampler taking batches of 32 sequences.
Figures: inserts as steps/s, samples as sequences/s, server memory per step (RSS growth over the
fill, /proc).

The Reverb side (``python sequences.py reverb SECONDS EPISODES.npz WORKLOAD`` in Reverb's
venv) writes the same steps with ``TrajectoryWriter`` and makes the same items: a sequence of the
last 80 steps every 40, and at an episode's end zero steps appended until its last sequences are
whole (as Acme's sequence adder pads); batches from ``TrajectoryDataset``, two batches in flight,
as ours.
"""

import json
import multiprocessing as mp
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

if __name__ == "__main__":  # the Reverb peer, in Reverb's venv: flappy_dist is not installed
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

from flappy_dist import children  # noqa: E402
from flappy_dist.bench.proc import proc_rss_bytes  # noqa: E402

LENGTH, PERIOD, OBS = 80, 40, 64
BATCH = 32
# each workload's observation (dtype, shape, its codec in our table), and --games' default:
# episodes of the float32 [64], Pong envs recorded (PONG_STEPS steps each)
OBSERVATIONS = {
    "sequences": ("float32", [OBS], "raw"),
    "sequences-pong": ("uint8", [84, 84], "lz4"),
}
DEFAULT_GAMES = {"sequences": 200, "sequences-pong": 8}  # ~200,000 steps; ~48,000 steps
PONG_STEPS = 6000


def fields(workload: str) -> dict[str, tuple[str, list]]:
    """The table's fields, (dtype, shape) each."""
    dtype, shape, _ = OBSERVATIONS[workload]
    return {
        "obs": (dtype, shape),
        "action": ("int64", []),
        "reward": ("float32", []),
        "terminal": ("bool", []),
    }


def episodes(count: int, seed: int = 0):
    """``count`` episodes of the float32 [64] observation and every other field."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        steps = int(rng.integers(500, 1501))
        yield {
            "obs": rng.standard_normal((steps, OBS)).astype(np.float32),
            "action": rng.integers(0, 18, steps),
            "reward": rng.standard_normal(steps).astype(np.float32),
            "terminal": np.arange(steps) == steps - 1,
        }


def pong_episodes(envs: int, steps: int = PONG_STEPS, seed: int = 0):
    """``envs`` recordings of Pong (``workloads.py``), cut into their games: each game's
    frames and what followed them, the last one of each recording cut short."""
    from flappy_dist.bench.workloads import WORKLOADS

    played = WORKLOADS["pong"].record(envs, steps, seed)
    for env in range(envs):
        ends = np.flatnonzero(played["terminals"][env]) + 1
        for a, b in zip([0, *ends], [*ends, steps], strict=True):
            if b > a:
                yield {
                    "obs": played["frames"][env, a:b],
                    "action": played["actions"][env, a:b].astype(np.int64),
                    "reward": played["rewards"][env, a:b],
                    "terminal": played["terminals"][env, a:b],
                }


def save_episodes(path, workload: str, games: int) -> None:
    """The workload's episodes into ``path`` (.npz: each field's steps joined, and the
    episodes' lengths): what ours and Reverb's write."""
    made = list(episodes(games) if workload == "sequences" else pong_episodes(games))
    joined = {name: np.concatenate([e[name] for e in made]) for name in made[0]}
    np.savez(path, lengths=[len(e["action"]) for e in made], **joined)


def load_episodes(path) -> list[dict[str, np.ndarray]]:
    """``save_episodes``' episodes back."""
    with np.load(path) as saved:
        ends = np.cumsum(saved["lengths"]).tolist()
        joined = {name: saved[name] for name in saved.files if name != "lengths"}
    return [
        {n: v[a:b] for n, v in joined.items()} for a, b in zip([0, *ends[:-1]], ends, strict=True)
    ]


def config(max_size: int, workload: str) -> str:
    codec = {"obs": OBSERVATIONS[workload][2]}
    table = {
        "name": "sequences",
        "max_size": max_size,
        "rate_limiter": {"min_size_to_sample": 1},
        "signature": {
            "sequence": {"length": LENGTH, "period": PERIOD},
            "fields": {
                name: {"dtype": d, "shape": s, "codec": codec.get(name, "raw")}
                for name, (d, s) in fields(workload).items()
            },
        },
    }
    return json.dumps({"replay": {"tables": [table]}})


def _write(address: str, path: str, results) -> None:
    from flappy_dist.bench.replay import reporting
    from flappy_dist.replay.client import ReplayClient
    from flappy_dist.replay.writer import Writer

    with reporting(results):
        data = load_episodes(path)
        names = list(data[0])
        with ReplayClient(address, 30) as client:
            writer = Writer(client, "sequences")
            start = time.perf_counter()
            for episode in data:
                for values in zip(*episode.values(), strict=True):
                    writer.append(dict(zip(names, values, strict=True)))
                writer.end_episode()
            writer.flush()
            seconds = time.perf_counter() - start
            writer.close()
        steps = sum(len(e["action"]) for e in data)
        results.put({"steps": steps, "items": writer.items_confirmed, "seconds": seconds})


def _sample(address: str, seconds: float, results) -> None:
    from flappy_dist.bench.replay import reporting, timed_batches
    from flappy_dist.replay.client import ReplayClient
    from flappy_dist.replay.sampler import Sampler

    with reporting(results):
        with ReplayClient(address, 30) as client:
            batches, elapsed, batch = timed_batches(Sampler(client, "sequences", BATCH), seconds)
        shape = [list(batch["obs"].shape), list(batch["mask"].shape)]
        results.put({"items": batches * BATCH, "seconds": elapsed, "shapes": shape})


def measure(seconds: float, path: str, workload: str, log) -> dict:
    """Our figures: a server with the sequence table, filled by one writer with the episodes
    saved at ``path``, then sampled."""
    from flappy_dist.bench.replay import BenchError, result_of
    from flappy_dist.replay.client import ReplayClient

    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        table = pathlib.Path(tmp) / "replay.yaml"
        table.write_text(config(1_000_000, workload))  # more than any fill: nothing is deleted
        port = children.free_port()
        server = children.start(
            ["server", "--config", str(table), "--port", str(port)],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            server.stdout.readline()  # "listening on ..."
            address = f"127.0.0.1:{port}"
            results = ctx.Queue()
            with ReplayClient(address, 30) as client:
                client.server_info()
                rss0 = proc_rss_bytes(server.pid)
                print(f"{workload}: filling the table ...", file=log, flush=True)
                writer = ctx.Process(target=_write, args=(address, path, results))
                writer.start()
                filled = result_of(results, writer, "writer")
                writer.join()
                rss1 = proc_rss_bytes(server.pid)
                info = client.server_info().tables[0]
                print("  sampling ...", file=log, flush=True)
                sampler = ctx.Process(target=_sample, args=(address, seconds, results))
                sampler.start()
                sampled = result_of(results, sampler, "sampler")
                sampler.join()
        finally:
            server.terminate()
            server.wait(30)
    if sampled["shapes"] != [[BATCH, LENGTH, *fields(workload)["obs"][1]], [BATCH, LENGTH]]:
        raise BenchError(f"sampled obs and mask of shapes {sampled['shapes']}")
    return {
        **figures(filled, sampled, rss1 - rss0),
        "bytes_per_step": round(info.stored_bytes / filled["steps"]),
        "raw_bytes_per_step": round(info.raw_bytes / filled["steps"]),
    }


def figures(filled: dict, sampled: dict, rss_growth: int) -> dict:
    return {
        "inserts_per_s": round(filled["steps"] / filled["seconds"]),
        "samples_per_s": round(sampled["items"] / sampled["seconds"]),
        "rss_bytes_per_step": round(rss_growth / filled["steps"]),
        "steps": filled["steps"],
        "sequences": filled["items"],
    }


def run(seconds: float, workload: str, games, peer: str | None, peer_python: str, log) -> dict:
    """Ours, then (``peer`` "reverb") Reverb's on the same episodes, and the ratios; ``games``:
    episodes of the float32 [64], or Pong envs recorded (None: DEFAULT_GAMES')."""
    from flappy_dist.bench.replay import BenchError, run_peer

    if peer is not None and not pathlib.Path(peer_python).exists():
        raise BenchError(f"no Reverb venv at {peer_python}: `make bench-peers` builds it")
    with tempfile.TemporaryDirectory() as tmp:
        path = str(pathlib.Path(tmp) / "episodes.npz")
        print(f"{workload}: making the episodes ...", file=log, flush=True)
        save_episodes(path, workload, games or DEFAULT_GAMES[workload])
        ours = {"workload": workload, **measure(seconds, path, workload, log)}
        if peer is None:
            return ours
        print(f"{workload}: the same on Reverb 0.14.0 ...", file=log, flush=True)
        theirs = run_peer([peer_python, __file__, "reverb", str(seconds), path, workload])
    ratios = ("inserts_per_s", "samples_per_s", "rss_bytes_per_step")
    return {
        "flappy_dist": ours,
        "reverb": theirs,
        "flappy_dist_vs_reverb": {k: round(ours[k] / theirs[k], 3) for k in ratios},
    }


# --- the Reverb peer (Reverb's venv) -----------------------------------------------------------


def _reverb_serve(ports, workload: str) -> None:
    children.end_with_parent(mp.parent_process().pid)
    import reverb
    import tensorflow as tf

    signature = {
        name: tf.TensorSpec([LENGTH, *shape], tf.as_dtype(dtype))
        for name, (dtype, shape) in fields(workload).items()
    }
    signature["mask"] = tf.TensorSpec([LENGTH], tf.bool)
    table = reverb.Table(
        "sequences",
        sampler=reverb.selectors.Uniform(),
        remover=reverb.selectors.Fifo(),
        max_size=1_000_000,  # more than any fill: nothing is deleted
        rate_limiter=reverb.rate_limiters.MinSize(1),
        signature=signature,
    )
    server = reverb.Server(tables=[table])
    ports.put(server.port)
    server.wait()


def _reverb_write(address: str, path: str, workload: str, results) -> None:
    children.end_with_parent(mp.parent_process().pid)
    import reverb

    data = load_episodes(path)
    steps_of = fields(workload)
    client = reverb.Client(address)
    names = [*steps_of, "mask"]
    zero = {name: np.zeros(shape, dtype) for name, (dtype, shape) in steps_of.items()}
    items = 0
    start = time.perf_counter()
    with client.trajectory_writer(num_keep_alive_refs=LENGTH) as writer:

        def item() -> None:
            nonlocal items
            history = writer.history
            writer.create_item("sequences", 1.0, {n: history[n][-LENGTH:] for n in names})
            items += 1
            if items % 16 == 0:  # as Reverb asks: bounded pending items
                writer.flush(block_until_num_items=16)

        for episode in data:
            steps = len(episode["action"])
            for k in range(steps):
                writer.append({**{n: episode[n][k] for n in steps_of}, "mask": True})
                if k + 1 >= LENGTH and (k + 1 - LENGTH) % PERIOD == 0:
                    item()
            # the sequences that begin before the end and are not made: padded with zero steps
            made = len(range(0, steps - LENGTH + 1, PERIOD)) if steps >= LENGTH else 0
            for first in range(made * PERIOD, steps, PERIOD):
                while writer.episode_steps < first + LENGTH:
                    writer.append({**zero, "mask": False})
                item()
            writer.end_episode()
        writer.flush()
    seconds = time.perf_counter() - start
    steps = sum(len(e["action"]) for e in data)
    results.put({"steps": steps, "items": items, "seconds": seconds})


def _reverb_sample(address: str, seconds: float, workload: str, results) -> None:
    children.end_with_parent(mp.parent_process().pid)
    import reverb

    dataset = reverb.TrajectoryDataset.from_table_signature(
        address, "sequences", max_in_flight_samples_per_worker=2 * BATCH
    ).batch(BATCH)
    batches = iter(dataset)
    next(batches)
    start, count = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        batch = next(batches)
        count += 1
    elapsed = time.perf_counter() - start
    shape = (BATCH, LENGTH, *fields(workload)["obs"][1])
    assert tuple(batch.data["obs"].shape) == shape, batch.data["obs"].shape
    results.put({"items": count * BATCH, "seconds": elapsed})


def reverb_measure(seconds: float, path: str, workload: str) -> dict:
    ctx = mp.get_context("spawn")
    ports, results = ctx.Queue(), ctx.Queue()
    server = ctx.Process(target=_reverb_serve, args=(ports, workload), daemon=True)
    server.start()
    try:
        address = f"localhost:{ports.get(timeout=120)}"
        time.sleep(1.0)  # the server's imports and threads settle before the baseline
        rss0 = proc_rss_bytes(server.pid)
        writer = ctx.Process(target=_reverb_write, args=(address, path, workload, results))
        writer.start()
        filled = results.get(timeout=3600)
        writer.join()
        rss1 = proc_rss_bytes(server.pid)
        sampler = ctx.Process(target=_reverb_sample, args=(address, seconds, workload, results))
        sampler.start()
        sampled = results.get(timeout=3600)
        sampler.join()
    finally:
        server.kill()
        server.join()
    return figures(filled, sampled, rss1 - rss0)


if __name__ == "__main__":
    children.end_with_parent()
    assert sys.argv[1] == "reverb", sys.argv
    print(json.dumps(reverb_measure(float(sys.argv[2]), sys.argv[3], sys.argv[4])))
