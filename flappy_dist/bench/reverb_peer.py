"""The Reverb side of ``flappy-dist bench replay --peer reverb``: the same workload on Reverb.

Run by the bench with the Python of Reverb's own venv (``make bench-peers`` builds it:
dm-reverb 0.14.0 needs TensorFlow and has no wheel past Python 3.11), never imported by
flappy-dist: ``python reverb_peer.py EPISODES.npz SECONDS BATCH MAX_SIZE SAMPLER KEYS SPEC``
prints one JSON line; SPEC is the workload's stack and fields as JSON (bench/workloads.py).

The same processes as ours: a Reverb server, one writer process, one sampler process. The
writer appends every recorded step once (``TrajectoryWriter``) and creates, for each
transition t >= stack - 1, an item of the last stack + 1 observations (obs and next_obs,
stored once and referenced) and the action, reward and terminal flag of step t: Reverb cannot
repeat an episode's first step as flappy-dist's windows do, so the first stack - 1 transitions
of an episode have no item. The sampler reads batches from ``TrajectoryDataset``, Reverb's
fastest path, into tensors. The figures mean what ours do (bench/replay.py).
"""

import json
import multiprocessing as mp
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))  # for bench/proc.py only

from flappy_dist import children  # noqa: E402
from flappy_dist.bench.proc import (  # noqa: E402
    priority_updates_for,
    proc_cpu_seconds,
    proc_rss_bytes,
)

TABLE = "experience"
FLUSH_EVERY = 64  # items; our writer sends chunks of 64 steps
PRIORITY_EXPONENT = 1.0  # our bench table's (the config's default)


def signature(tf, spec: dict) -> dict:
    """The items' TensorSpecs: obs of stack + 1 steps, the other fields of one."""
    found = {}
    for name, field in spec["fields"].items():
        steps = [spec["stack"] + 1] if name == "obs" else []
        found[name] = tf.TensorSpec([*steps, *field["shape"]], tf.as_dtype(field["dtype"]))
    return found


def serve(max_size: int, sampler: str, spec: dict, ports) -> None:
    children.end_with_parent(mp.parent_process().pid)
    import reverb
    import tensorflow as tf

    selector = (
        reverb.selectors.Prioritized(PRIORITY_EXPONENT)
        if sampler == "prioritized"
        else reverb.selectors.Uniform()
    )
    table = reverb.Table(
        TABLE,
        sampler=selector,
        remover=reverb.selectors.Fifo(),
        max_size=max_size,
        rate_limiter=reverb.rate_limiters.MinSize(1),
        signature=signature(tf, spec),
    )
    server = reverb.Server(tables=[table])
    ports.put(server.port)
    server.wait()


def write_all(address: str, data_path: str, spec: dict, results) -> None:
    children.end_with_parent(mp.parent_process().pid)
    import numpy as np
    import reverb

    data = np.load(data_path)
    frames, actions, rewards = data["frames"], data["actions"], data["rewards"]
    terminals = data["terminals"]
    client = reverb.Client(address)
    stack = spec["stack"]
    no_action = np.zeros(spec["fields"]["action"]["shape"], spec["fields"]["action"]["dtype"])
    items = 0
    start = time.perf_counter()
    with client.trajectory_writer(num_keep_alive_refs=stack + 1) as writer:
        for e in range(len(frames)):
            steps = actions.shape[1]
            for k in range(steps + 1):
                last = k == steps
                writer.append(
                    {
                        "obs": frames[e, k],
                        "action": no_action if last else actions[e, k],
                        "reward": np.float32(0 if last else rewards[e, k]),
                        "terminal": bool(False if last else terminals[e, k]),
                    }
                )
                if k >= stack:  # transition t = k - 1 has its stack + 1 observations
                    history = writer.history
                    writer.create_item(
                        TABLE,
                        1.0,
                        {
                            "obs": history["obs"][-(stack + 1) :],
                            "action": history["action"][-2],
                            "reward": history["reward"][-2],
                            "terminal": history["terminal"][-2],
                        },
                    )
                    items += 1
                    if items % FLUSH_EVERY == 0:  # as Reverb asks: bounded pending items
                        writer.flush(block_until_num_items=FLUSH_EVERY)
            writer.end_episode()
        writer.flush()
    results.put({"kind": "writer", "items": items, "seconds": time.perf_counter() - start})


def sample_for(address: str, seconds: float, batch_size: int, spec: dict, results) -> None:
    children.end_with_parent(mp.parent_process().pid)
    import reverb

    dataset = reverb.TrajectoryDataset.from_table_signature(
        address, TABLE, max_in_flight_samples_per_worker=2 * batch_size
    ).batch(batch_size)
    batches = iter(dataset)
    next(batches)
    start, count = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        batch = next(batches)
        count += 1
    elapsed = time.perf_counter() - start
    expected = (batch_size, spec["stack"] + 1, *spec["fields"]["obs"]["shape"])
    assert tuple(batch.data["obs"].shape) == expected, (batch.data["obs"].shape, expected)
    results.put({"kind": "sampler", "items": count * batch_size, "seconds": elapsed})


def update_for(address: str, seconds: float, keys_per_call: int, results) -> None:
    """Priority updates of sampled items' keys, ``keys_per_call`` per call, as ours."""
    children.end_with_parent(mp.parent_process().pid)
    import reverb

    client = reverb.Client(address)
    keys = set()
    for sample in client.sample(TABLE, num_samples=16384, emit_timesteps=False):
        keys.add(int(sample.info.key))
    timed = priority_updates_for(
        seconds,
        sorted(keys),
        keys_per_call,
        lambda updates: client.mutate_priorities(TABLE, updates=updates),
    )
    results.put({"kind": "updater", **timed})


def measure(
    data_path: str,
    seconds: float,
    batch_size: int,
    max_size: int,
    sampler: str,
    keys: int,
    spec: dict,
) -> dict:
    ctx = mp.get_context("spawn")
    ports, results = ctx.Queue(), ctx.Queue()
    server = ctx.Process(target=serve, args=(max_size, sampler, spec, ports), daemon=True)
    server.start()
    try:
        address = f"localhost:{ports.get(timeout=120)}"
        time.sleep(1.0)  # the server's imports and threads settle before the baseline
        rss0, cpu0 = proc_rss_bytes(server.pid), proc_cpu_seconds(server.pid)
        writer = ctx.Process(target=write_all, args=(address, data_path, spec, results))
        writer.start()
        filled = results.get(timeout=3600)
        writer.join()
        rss1, cpu1 = proc_rss_bytes(server.pid), proc_cpu_seconds(server.pid)
        updated = None
        if sampler == "prioritized":
            updater = ctx.Process(target=update_for, args=(address, seconds, keys, results))
            updater.start()
            updated = results.get(timeout=3600)
            updater.join()
        cpu_sampling = proc_cpu_seconds(server.pid)
        reader = ctx.Process(target=sample_for, args=(address, seconds, batch_size, spec, results))
        reader.start()
        sampled = results.get(timeout=3600)
        reader.join()
        cpu2 = proc_cpu_seconds(server.pid)
        mixed = [
            ctx.Process(target=write_all, args=(address, data_path, spec, results)),
            ctx.Process(target=sample_for, args=(address, seconds, batch_size, spec, results)),
        ]
        for process in mixed:
            process.start()
        both = {r["kind"]: r for r in (results.get(timeout=3600), results.get(timeout=3600))}
        for process in mixed:
            process.join()
    finally:
        server.kill()
        server.join()
    return {
        "inserts_per_s": round(filled["items"] / filled["seconds"]),
        "samples_per_s": round(sampled["items"] / sampled["seconds"]),
        "rss_bytes_per_item": round((rss1 - rss0) / filled["items"]),
        "server_cpu_us_per_insert": round(1e6 * (cpu1 - cpu0) / filled["items"], 1),
        "server_cpu_us_per_sample": round(1e6 * (cpu2 - cpu_sampling) / sampled["items"], 1),
        "mixed_inserts_per_s": round(both["writer"]["items"] / both["writer"]["seconds"]),
        "mixed_samples_per_s": round(both["sampler"]["items"] / both["sampler"]["seconds"]),
        "items": filled["items"],
        "sampler": sampler,
        **(
            {"priority_updates_per_s": round(updated["updates"] / updated["seconds"])}
            if updated
            else {}
        ),
    }


if __name__ == "__main__":
    children.end_with_parent()
    path, seconds, batch = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
    max_size, sampler, keys = int(sys.argv[4]), sys.argv[5], int(sys.argv[6])
    spec = json.loads(sys.argv[7])
    print(json.dumps(measure(path, seconds, batch, max_size, sampler, keys, spec)))
