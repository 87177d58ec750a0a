"""``flappy-dist bench replay``: the replay server's speed and memory, and Reverb's beside it.

Three processes, as in production: ``flappy-dist server`` on a free local port, one writer
process and one sampler process. Items are DQN transitions of 16-frame stacks of real LIDAR
frames, recorded from 64 games (FlappyBirdGame) driven by the scripted policy (so the frames
code as real ones do, not as random data). Server memory and CPU are read from /proc. Sampled
items are counted as the learner gets them: decoded arrays of floats. With ``--peer reverb``
the same recorded frames go through Reverb 0.14.0 (``bench/reverb_peer.py``, in Reverb's own
venv) right after, and the ratios are of figures measured in this one run.
"""

import contextlib
import json
import multiprocessing as mp
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

from flappy_dist import children
from flappy_dist.bench.proc import priority_updates_for, proc_cpu_seconds, proc_rss_bytes
from flappy_dist.env.game import FlappyBirdGame
from flappy_dist.env.lidar import lidar_observation
from flappy_dist.env.scripted import ScriptedPolicy

REVERB_PYTHON = ".venv-reverb/bin/python"  # made by `make bench-peers`
PEER = pathlib.Path(__file__).with_name("reverb_peer.py")
BATCH = 256
UPDATE_KEYS = 256  # keys per MutatePriorities call (a learner's batch)
CONFIG = """
replay:
  tables:
    - name: experience
      max_size: {max_size}
      sampler: {sampler}
      rate_limiter: {{min_size_to_sample: 1}}
      signature:
        stack: {stack}
        horizon: {horizon}
        fields:
          obs: {{dtype: float32, shape: [180]}}
          action: {{dtype: int64}}
          reward: {{dtype: float32}}
          terminal: {{dtype: bool}}
"""


@contextlib.contextmanager
def server_process(
    folder,
    max_size: int,
    stack: int = 16,
    args: tuple = (),
    horizon: int = 1,
    sampler="uniform",
    checkout=None,
):
    """``flappy-dist server`` on a free local port with one table of CONFIG (MinSize(1), so
    nothing throttles a measurement) and ``args``; yields (the process, its address), stops
    it after. ``checkout``: a folder holding another build of flappy-dist (a git worktree of
    an older commit) whose server to run instead of this one's, to compare builds in one run."""
    config = pathlib.Path(folder) / "replay.yaml"
    text = CONFIG.format(max_size=max_size, stack=stack, horizon=horizon, sampler=sampler)
    config.write_text(text)
    port = children.free_port()
    elsewhere = {}
    if checkout is not None:  # python -m puts the working folder first on the import path
        elsewhere = {"cwd": checkout, "env": {**os.environ, "PYTHONPATH": str(checkout)}}
    server = children.start(
        ["server", "--config", str(config), "--port", str(port), *args],
        stdout=subprocess.PIPE,
        text=True,
        **elsewhere,
    )
    try:
        server.stdout.readline()  # "listening on ..."
        yield server, f"127.0.0.1:{port}"
    finally:
        server.terminate()
        server.wait(30)


def record_episodes(num_envs: int, steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    """``num_envs`` scripted games of ``steps`` transitions each (the policy rarely crashes; a
    game that does goes on at once with a new one, as the vector env's next reset would)."""
    game = FlappyBirdGame(num_envs, private_zone=15, score_limit=None)
    rngs = [np.random.default_rng(seed + i) for i in range(num_envs)]
    game.reset(np.arange(num_envs), rngs)
    policy = ScriptedPolicy()
    frames, actions, rewards, terminals = [lidar_observation(game.distances)], [], [], []
    for _ in range(steps):
        action = policy(game)
        reward, terminated, _, _ = game.step(action, rngs)
        if terminated.any():
            game.reset(np.flatnonzero(terminated), rngs)
        frames.append(lidar_observation(game.distances))
        actions.append(action)
        rewards.append(reward)
        terminals.append(terminated)
    return {
        "frames": np.stack(frames, axis=1).astype(np.float32),  # (envs, steps + 1, 180)
        "actions": np.stack(actions, axis=1),
        "rewards": np.stack(rewards, axis=1).astype(np.float32),
        "terminals": np.stack(terminals, axis=1),
    }


def write_all(address: str, data_path: str, chunk_length: int, results, security=None):
    """Writer process: every recorded game as an episode; reports items/s and flush latency."""
    children.end_with_parent(mp.parent_process().pid)
    from flappy_dist.replay.client import ReplayClient
    from flappy_dist.replay.writer import Writer

    data = np.load(data_path)
    frames, actions, rewards, terminals = (
        data["frames"],
        data["actions"],
        data["rewards"],
        data["terminals"],
    )
    with ReplayClient(address, 30, security) as client:
        writer = Writer(client, "experience", chunk_length=chunk_length)
        start = time.perf_counter()
        for e in range(len(frames)):
            writer.begin_episode(frames[e, 0])
            for k in range(actions.shape[1]):
                writer.step(actions[e, k], rewards[e, k], terminals[e, k], frames[e, k + 1])
            writer.end_episode()
        writer.flush()
        elapsed = time.perf_counter() - start
        items = writer.items_confirmed
        # One chunk's round trip: send it, wait for the confirmation.
        latencies = []
        writer.begin_episode(frames[0, 0])
        for k in range(200 * chunk_length):
            writer.step(0, 0.0, False, frames[0, (k + 1) % frames.shape[1]])
            if (k + 1) % chunk_length == 0:
                t = time.perf_counter()
                writer.flush()
                latencies.append(time.perf_counter() - t)
        writer.close()
    results.put(
        {"items": items, "seconds": elapsed, "flush_p50_us": 1e6 * float(np.median(latencies))}
    )


def sample_for(address: str, seconds: float, batch_size: int, results, security=None):
    """Sampler process: batches for ``seconds``; reports sampled items per second."""
    children.end_with_parent(mp.parent_process().pid)
    from flappy_dist.replay.client import ReplayClient
    from flappy_dist.replay.sampler import Sampler

    with ReplayClient(address, 30, security) as client:
        sampler = Sampler(client, "experience", batch_size, prefetch=4)
        sampler.next()  # the stream is open and the table has items
        start, batches = time.perf_counter(), 0
        while time.perf_counter() - start < seconds:
            batch = sampler.next()
            batches += 1
        elapsed = time.perf_counter() - start
        sampler.close()
    assert batch["obs"].shape == (batch_size, 16, 180)
    results.put({"items": batches * batch_size, "seconds": elapsed})


def update_for(address: str, seconds: float, keys_per_call: int, results, security=None):
    """Priority updater process: updates of ``keys_per_call`` keys of sampled items, random
    priorities, for ``seconds`` each way: sent on a MutatePrioritiesStream (the learner's way),
    then as unary MutatePriorities calls; reports the priority updates per second that the
    server applied each way."""
    children.end_with_parent(mp.parent_process().pid)
    from flappy_dist.replay.client import ReplayClient
    from flappy_dist.replay.priority_stream import PriorityStream
    from flappy_dist.replay.sampler import Sampler

    with ReplayClient(address, 30, security) as client:
        sampler = Sampler(client, "experience", 2048, prefetch=1)
        keys = np.unique(np.concatenate([sampler.next()["key"].numpy() for _ in range(8)]))
        sampler.close()
        with PriorityStream(client, "experience") as stream:
            streamed = priority_updates_for(
                seconds, keys.tolist(), keys_per_call, stream.send, stream.flush
            )
        unary = priority_updates_for(
            seconds,
            keys.tolist(),
            keys_per_call,
            lambda updates: client.mutate_priorities("experience", updates),
        )
    results.put({"streamed": streamed, "unary": unary})


def measure(
    tmp, data_path, items, sample_seconds, chunk_length, args, security, log, sampler="uniform"
) -> dict:
    """The figures of one server (started with ``args``, its table sampling by ``sampler``)
    and clients (with ``security``); with the prioritized sampler, priority updates/s too."""
    ctx = mp.get_context("spawn")
    max_size = 2 * items + 100_000
    with server_process(tmp, max_size, args=args, sampler=sampler) as (server, address):
        results = ctx.Queue()
        from flappy_dist.replay.client import ReplayClient

        with ReplayClient(address, 30, security) as client:
            client.server_info()  # opens the control port's connection: not an item's memory
            rss0, cpu0 = proc_rss_bytes(server.pid), proc_cpu_seconds(server.pid)
            print("filling the table ...", file=log, flush=True)
            writer = ctx.Process(
                target=write_all, args=(address, data_path, chunk_length, results, security)
            )
            writer.start()
            filled = results.get(timeout=600)
            writer.join()
            info = client.server_info().tables[0]
            rss1, cpu1 = proc_rss_bytes(server.pid), proc_cpu_seconds(server.pid)
            fill_items = filled["items"]
            print(f"  {fill_items / filled['seconds']:,.0f} inserts/s", file=log, flush=True)
            updated = None
            if sampler == "prioritized":  # random priorities first: sampling then meets them
                updater = ctx.Process(
                    target=update_for,
                    args=(address, sample_seconds, UPDATE_KEYS, results, security),
                )
                updater.start()
                updated = {
                    way: timed["updates"] / timed["seconds"]
                    for way, timed in results.get(timeout=600).items()
                }
                updater.join()
                print(
                    f"  {updated['streamed']:,.0f} priority updates/s on a stream, "
                    f"{updated['unary']:,.0f} in unary calls",
                    file=log,
                    flush=True,
                )
            cpu_sampling = proc_cpu_seconds(server.pid)
            print("  sampling ...", file=log, flush=True)
            reader = ctx.Process(
                target=sample_for, args=(address, sample_seconds, BATCH, results, security)
            )
            reader.start()
            sampled = results.get(timeout=600)
            reader.join()
            cpu2 = proc_cpu_seconds(server.pid)
            print(
                f"  {sampled['items'] / sampled['seconds']:,.0f} samples/s; mixed ...",
                file=log,
                flush=True,
            )
            mixed_writer = ctx.Process(
                target=write_all, args=(address, data_path, chunk_length, results, security)
            )
            mixed_sampler = ctx.Process(
                target=sample_for, args=(address, sample_seconds, BATCH, results, security)
            )
            mixed_writer.start()
            mixed_sampler.start()
            mixed = [results.get(timeout=600), results.get(timeout=600)]
            mixed_writer.join()
            mixed_sampler.join()
            mixed_w = next(m for m in mixed if "flush_p50_us" in m)
            mixed_s = next(m for m in mixed if "flush_p50_us" not in m)
            blob = np.random.default_rng(0).bytes(4_300_000)  # the paper model's size
            push = []
            pull = []
            for version in range(1, 21):
                t = time.perf_counter()
                client.set_params(blob, version)
                push.append(time.perf_counter() - t)
                t = time.perf_counter()
                client.get_params(version - 1)
                pull.append(time.perf_counter() - t)
    inserts_per_s = fill_items / filled["seconds"]
    samples_per_s = sampled["items"] / sampled["seconds"]
    inserted = info.inserts  # the fill, then the chunks timed one by one
    bytes_per_item = (rss1 - rss0) / inserted
    return {
        "inserts_per_s": round(inserts_per_s),
        "samples_per_s": round(samples_per_s),
        "bytes_per_item": round(bytes_per_item),
        "stored_bytes_per_item": round(info.stored_bytes / info.size),
        "server_cpu_us_per_insert": round(1e6 * (cpu1 - cpu0) / inserted, 1),
        "server_cpu_us_per_sample": round(1e6 * (cpu2 - cpu_sampling) / sampled["items"], 1),
        "mixed_inserts_per_s": round(mixed_w["items"] / mixed_w["seconds"]),
        "mixed_samples_per_s": round(mixed_s["items"] / mixed_s["seconds"]),
        "flush_p50_us": round(filled["flush_p50_us"]),
        "param_push_ms": round(1e3 * float(np.median(push)), 2),
        "param_pull_ms": round(1e3 * float(np.median(pull)), 2),
        "items": inserted,
        "chunk_length": chunk_length,
        "sampler": sampler,
        **(
            {
                "priority_updates_per_s": round(updated["streamed"]),
                "priority_updates_unary_per_s": round(updated["unary"]),
            }
            if updated
            else {}
        ),
    }


RATIOS = ("inserts_per_s", "samples_per_s", "mixed_inserts_per_s", "mixed_samples_per_s")
PEER_RATIOS = (
    *RATIOS,
    "bytes_per_item",
    "server_cpu_us_per_insert",
    "server_cpu_us_per_sample",
    "priority_updates_per_s",  # with the prioritized sampler
)


class PeerError(RuntimeError):
    """The peer's venv is missing, or its run failed."""


def reverb(
    data_path: str, items: int, sample_seconds: float, python: str, log, sampler="uniform"
) -> dict:
    """The Reverb peer's figures for the same recorded frames (its venv's ``python``), its
    table sampling by ``sampler`` (Reverb's Uniform or Prioritized selector)."""
    print("the same on Reverb 0.14.0 ...", file=log, flush=True)
    args = [data_path, str(sample_seconds), str(BATCH), str(2 * items + 100_000), sampler]
    run = children.start_program(
        [python, str(PEER), *args, str(UPDATE_KEYS)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        out, err = run.communicate(timeout=3600)
    except subprocess.TimeoutExpired:
        run.kill()
        run.communicate()
        raise PeerError("the Reverb peer ran over an hour: killed") from None
    if run.returncode != 0:
        raise PeerError(f"the Reverb peer failed (exit {run.returncode}):\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1])


def secure(folder) -> tuple[tuple, object]:
    """TLS files and a learner token in ``folder``: the server's flags and the clients'
    Security."""
    from flappy_dist.replay.auth import add_token, new_token, token_hash
    from flappy_dist.replay.client import Security
    from flappy_dist.replay.tls import make_certs

    files = make_certs(pathlib.Path(folder) / "tls", ["127.0.0.1"])
    token = new_token()
    auth = pathlib.Path(folder) / "auth.yaml"
    add_token(auth, "learner", token_hash(token))
    args = ("--auth-file", str(auth), "--tls-cert", str(files["server.pem"]))
    args += ("--tls-key", str(files["server.key"]))
    return args, Security(token=token, tls_ca=str(files["ca.pem"]))


def run(
    envs,
    steps,
    sample_seconds,
    chunk_length,
    tls=False,
    peer=None,
    peer_python=REVERB_PYTHON,
    log=sys.stderr,
    sampler="uniform",
    rounds=1,
) -> dict:
    """The figures on plaintext, the table sampling by ``sampler`` (uniform, prioritized);
    with ``tls``, also over TLS with a token, and with ``peer`` ("reverb"), Reverb's, each
    side by side with the ratios. ``rounds`` > 1: all of it that many times in turn, each
    round's figures and, under "median", every figure's median over the rounds (a ratio
    against a peer whose speed swings between minutes, taken round by round)."""
    if peer == "reverb" and not pathlib.Path(peer_python).exists():
        raise PeerError(
            f"no Reverb venv at {peer_python}: `make bench-peers` builds .venv-reverb "
            "(dm-reverb 0.14.0 with TensorFlow, Python 3.11), or give --peer-python"
        )
    with tempfile.TemporaryDirectory() as tmp:
        print(f"recording {envs} x {steps} scripted LIDAR steps ...", file=log, flush=True)
        data_path = os.path.join(tmp, "episodes.npz")
        np.savez(data_path, **record_episodes(envs, steps))
        figures = (tmp, data_path, envs * steps, sample_seconds, chunk_length)
        results = []
        for number in range(1, rounds + 1):
            if rounds > 1:
                print(f"round {number} of {rounds}", file=log, flush=True)
            results.append(one_round(figures, tls, peer, peer_python, log, sampler))
    if rounds == 1:
        return results[0]
    return {"rounds": results, "median": medians(results)}


def one_round(figures, tls, peer, peer_python, log, sampler) -> dict:
    tmp, data_path, items, sample_seconds, _ = figures
    plain = measure(*figures, (), None, log, sampler)
    result = {"flappy_dist": plain}
    if tls:
        print("the same over TLS, with a token ...", file=log, flush=True)
        secured = measure(*figures, *secure(tmp), log, sampler)
        result["tls_with_token"] = secured
        result["tls_vs_plaintext"] = {k: round(secured[k] / plain[k], 3) for k in RATIOS}
    if peer == "reverb":
        theirs = reverb(data_path, items, sample_seconds, peer_python, log, sampler)
        result["reverb"] = theirs
        result["flappy_dist_vs_reverb"] = {
            k: round(plain[k] / theirs[k], 3) for k in PEER_RATIOS if k in plain and k in theirs
        }
    return result if len(result) > 1 else plain


def medians(results: list[dict]) -> dict:
    """Each numeric figure's median over rounds of one shape (nested by section)."""
    first = results[0]
    if isinstance(first, dict):
        return {k: medians([r[k] for r in results]) for k in first if not isinstance(first[k], str)}
    return round(float(np.median(results)), 3)


def format_table(result: dict) -> str:
    if "rounds" in result:
        parts = [f"round {i}:\n{format_table(r)}" for i, r in enumerate(result["rounds"], 1)]
        return "\n\n".join(
            [*parts, f"median of {len(parts)} rounds:\n{format_table(result['median'])}"]
        )
    if "flappy_dist" in result:
        return "\n\n".join(f"{name}:\n{format_table(part)}" for name, part in result.items())
    return "\n".join(
        f"{key:28s} {value:>14}" if isinstance(value, str) else f"{key:28s} {value:>14,}"
        for key, value in result.items()
    )
