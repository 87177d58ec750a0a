"""``flappy-dist bench replay``: the replay server's speed and memory, and Reverb's beside it.

Three processes, as in production: ``flappy-dist server`` on a free local port, one writer
process and one sampler process. Items are DQN transitions of stacked frames recorded from a
real env (``--workload``, bench/workloads.py: Flappy Bird's LIDAR, ALE Pong or Breakout, MuJoCo
HalfCheetah). Server memory and CPU are read from /proc. Sampled items are counted as the
learner gets them: decoded arrays. With ``--peer reverb`` the same recorded frames go through
Reverb 0.14.0 (``bench/reverb_peer.py``, in Reverb's own venv) right after, and the ratios are
of figures measured in this one run. A child process that fails ends the bench at once with
its error (``BenchError``).
"""

import contextlib
import json
import multiprocessing as mp
import os
import pathlib
import queue
import subprocess
import sys
import tempfile
import time

import numpy as np

from flappy_dist import children
from flappy_dist.bench.proc import priority_updates_for, proc_cpu_seconds, proc_rss_bytes
from flappy_dist.bench.workloads import WORKLOADS, Workload

REVERB_PYTHON = ".venv-reverb/bin/python"  # made by `make bench-peers`
PEER = pathlib.Path(__file__).with_name("reverb_peer.py")
BATCH = 256
UPDATE_KEYS = 256  # keys per MutatePriorities call (a learner's batch)
CHILD_TIMEOUT_S = 600  # the longest one child's part may take


class BenchError(RuntimeError):
    """A part of the bench failed: a child process's error, or a peer that is missing."""


def table_config(workload: Workload, max_size: int, sampler: str, horizon: int = 1) -> str:
    """The server's config: one table of the workload's items, MinSize(1), so that nothing
    throttles a measurement (JSON, which YAML reads)."""
    table = {
        "name": "experience",
        "max_size": max_size,
        "sampler": sampler,
        "rate_limiter": {"min_size_to_sample": 1},
        "signature": {"stack": workload.stack, "horizon": horizon, "fields": workload.signature()},
    }
    return json.dumps({"replay": {"tables": [table]}})


@contextlib.contextmanager
def server_process(
    folder,
    max_size: int,
    workload: Workload = WORKLOADS["flappy"],
    args: tuple = (),
    horizon: int = 1,
    sampler="uniform",
    checkout=None,
):
    """``flappy-dist server`` on a free local port with one table of ``workload``'s items
    (``table_config``) and ``args``; yields (the process, its address), stops it after.
    ``checkout``: a folder holding another build of flappy-dist (a git worktree of an older
    commit) whose server to run instead of this one's, to compare builds in one run."""
    config = pathlib.Path(folder) / "replay.yaml"
    config.write_text(table_config(workload, max_size, sampler, horizon))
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


@contextlib.contextmanager
def reporting(results):
    """In a child: an error goes to the parent on ``results`` (it ends the bench with it), not
    as a traceback on the terminal."""
    children.end_with_parent(mp.parent_process().pid)
    try:
        yield
    except BaseException as error:  # the parent reports it; this process just ends
        results.put({"error": f"{type(error).__name__}: {error}"})
        sys.exit(1)


def result_of(results, process, what: str) -> dict:
    """The next result from child ``process`` (``what`` it is); BenchError at once if it
    reported an error or ended without a result."""
    deadline = time.monotonic() + CHILD_TIMEOUT_S
    while time.monotonic() < deadline:
        try:
            result = results.get(timeout=0.2)
        except queue.Empty:
            if process.exitcode is not None and process.exitcode != 0:
                raise BenchError(f"the {what} process ended (exit {process.exitcode})") from None
            continue
        if "error" in result:
            raise BenchError(f"the {what} process failed: {result['error']}")
        return result
    process.kill()
    raise BenchError(f"the {what} process gave no result within {CHILD_TIMEOUT_S} s: killed")


def write_all(address: str, data_path: str, chunk_length: int, results, security=None, go_on=None):
    """Writer process: every recorded game as an episode; reports items/s. With ``go_on`` (an
    event), then waits for it (the parent reads the table as the fill left it) and reports one
    chunk's round trip (flush latency), of 200 chunks of repeated steps."""
    with reporting(results):
        _write_all(address, data_path, chunk_length, results, security, go_on)


def _write_all(address: str, data_path: str, chunk_length: int, results, security, go_on):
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
        results.put({"items": writer.items_confirmed, "seconds": time.perf_counter() - start})
        if go_on is None or not go_on.wait(CHILD_TIMEOUT_S):
            writer.close()
            return
        # One chunk's round trip: send it, wait for the confirmation.
        latencies = []
        writer.begin_episode(frames[0, 0])
        for k in range(200 * chunk_length):
            writer.step(actions[0, 0], 0.0, False, frames[0, (k + 1) % frames.shape[1]])
            if (k + 1) % chunk_length == 0:
                t = time.perf_counter()
                writer.flush()
                latencies.append(time.perf_counter() - t)
        writer.close()
    results.put({"flush_p50_us": 1e6 * float(np.median(latencies))})


def sample_for(address: str, seconds: float, batch_size: int, results, security=None):
    """Sampler process: batches for ``seconds``; reports sampled items per second and the
    shape of what a batch's "obs" holds."""
    with reporting(results):
        _sample_for(address, seconds, batch_size, results, security)


def _sample_for(address: str, seconds: float, batch_size: int, results, security):
    from flappy_dist.replay.client import ReplayClient
    from flappy_dist.replay.sampler import Sampler

    with ReplayClient(address, 30, security) as client:
        batches, elapsed, batch = timed_batches(Sampler(client, "experience", batch_size), seconds)
    shape = list(batch["obs"].shape)
    results.put({"items": batches * batch_size, "seconds": elapsed, "obs_shape": shape})


def timed_batches(sampler, seconds: float) -> tuple[int, float, dict]:
    """Batches ``sampler`` gives for ``seconds`` once its first came (the stream open, the
    table filled), and the last one; closes it."""
    sampler.next()
    start, batches = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        batch = sampler.next()
        batches += 1
    elapsed = time.perf_counter() - start
    sampler.close()
    return batches, elapsed, batch


def update_for(address: str, seconds: float, keys_per_call: int, results, security=None):
    """Priority updater process: updates of ``keys_per_call`` keys of sampled items, random
    priorities, for ``seconds`` each way: sent on a MutatePrioritiesStream (the learner's way),
    then as unary MutatePriorities calls; reports the priority updates per second that the
    server applied each way."""
    with reporting(results):
        _update_for(address, seconds, keys_per_call, results, security)


def _update_for(address: str, seconds: float, keys_per_call: int, results, security):
    from flappy_dist.replay.client import ReplayClient
    from flappy_dist.replay.priority_stream import PriorityStream
    from flappy_dist.replay.sampler import Sampler

    with ReplayClient(address, 30, security) as client:
        sampler = Sampler(client, "experience", 2048, max_in_flight=2048)
        keys = np.unique(np.concatenate([sampler.next()["key"] for _ in range(8)]))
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


def measure(setup: "Setup", args, security, log) -> dict:
    """The figures of one server (started with ``args``) and clients (with ``security``) on
    ``setup``'s recorded data; with the prioritized sampler, priority updates/s too."""
    ctx = mp.get_context("spawn")
    w, sampler = setup.workload, setup.sampler
    max_size = 2 * setup.items + 100_000
    with server_process(setup.tmp, max_size, w, args=args, sampler=sampler) as (server, address):
        results = ctx.Queue()
        from flappy_dist.replay.client import ReplayClient

        def child(target, what: str, *extra, after=()):
            args = (address, *extra, results, security, *after)
            process = ctx.Process(target=target, args=args)
            process.start()
            return process, what

        def result(started, join=True) -> dict:
            process, what = started
            found = result_of(results, process, what)
            if join:
                process.join()
            return found

        with ReplayClient(address, 30, security) as client:
            client.server_info()  # opens the control port's connection: not an item's memory
            rss0, cpu0 = proc_rss_bytes(server.pid), proc_cpu_seconds(server.pid)
            print(f"{w.name}: filling the table ...", file=log, flush=True)
            go_on = ctx.Event()
            writer = child(write_all, "writer", setup.data_path, setup.chunk_length, after=(go_on,))
            filled = result(writer, join=False)
            info = client.server_info().tables[0]  # the table as the fill left it
            rss1, cpu1 = proc_rss_bytes(server.pid), proc_cpu_seconds(server.pid)
            go_on.set()
            filled |= result(writer)
            fill_items = filled["items"]
            print(f"  {fill_items / filled['seconds']:,.0f} inserts/s", file=log, flush=True)
            updated = None
            if sampler == "prioritized":  # random priorities first: sampling then meets them
                timed = result(child(update_for, "priority updater", setup.seconds, UPDATE_KEYS))
                updated = {way: t["updates"] / t["seconds"] for way, t in timed.items()}
                print(
                    f"  {updated['streamed']:,.0f} priority updates/s on a stream, "
                    f"{updated['unary']:,.0f} in unary calls",
                    file=log,
                    flush=True,
                )
            cpu_sampling = proc_cpu_seconds(server.pid)
            print("  sampling ...", file=log, flush=True)
            sampled = result(child(sample_for, "sampler", setup.seconds, BATCH))
            cpu2 = proc_cpu_seconds(server.pid)
            print(
                f"  {sampled['items'] / sampled['seconds']:,.0f} samples/s; mixed ...",
                file=log,
                flush=True,
            )
            both = [
                child(write_all, "writer (mixed)", setup.data_path, setup.chunk_length),
                child(sample_for, "sampler (mixed)", setup.seconds, BATCH),
            ]
            mixed = [result(started) for started in both]  # in the order they came
            mixed_s = next(r for r in mixed if "obs_shape" in r)
            mixed_w = next(r for r in mixed if "obs_shape" not in r)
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
    expected = [BATCH, w.stack, *w.obs_shape]
    if sampled["obs_shape"] != expected:
        raise BenchError(f"sampled obs of shape {sampled['obs_shape']}, expected {expected}")
    inserts_per_s = fill_items / filled["seconds"]
    samples_per_s = sampled["items"] / sampled["seconds"]
    inserted = info.inserts  # the fill
    return {
        "inserts_per_s": round(inserts_per_s),
        "samples_per_s": round(samples_per_s),
        "rss_bytes_per_item": round((rss1 - rss0) / inserted),
        "bytes_per_item": round(info.stored_bytes / info.size),
        "raw_bytes_per_item": round(info.raw_bytes / info.size),
        "server_cpu_us_per_insert": round(1e6 * (cpu1 - cpu0) / inserted, 1),
        "server_cpu_us_per_sample": round(1e6 * (cpu2 - cpu_sampling) / sampled["items"], 1),
        "mixed_inserts_per_s": round(mixed_w["items"] / mixed_w["seconds"]),
        "mixed_samples_per_s": round(mixed_s["items"] / mixed_s["seconds"]),
        "flush_p50_us": round(filled["flush_p50_us"]),
        "param_push_ms": round(1e3 * float(np.median(push)), 2),
        "param_pull_ms": round(1e3 * float(np.median(pull)), 2),
        "items": inserted,
        "chunk_length": setup.chunk_length,
        "sampler": sampler,
        "workload": w.name,
        "obs_form": info.storage["obs"].form,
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
    "rss_bytes_per_item",
    "server_cpu_us_per_insert",
    "server_cpu_us_per_sample",
    "priority_updates_per_s",  # with the prioritized sampler
)


def reverb(setup: "Setup", python: str, log) -> dict:
    """The Reverb peer's figures for the same recorded frames (its venv's ``python``), its
    table sampling by the setup's sampler (Reverb's Uniform or Prioritized selector)."""
    print(f"{setup.workload.name}: the same on Reverb 0.14.0 ...", file=log, flush=True)
    w = setup.workload
    spec = {"stack": w.stack, "fields": w.signature()}
    args = [setup.data_path, str(setup.seconds), str(BATCH), str(2 * setup.items + 100_000)]
    return run_peer([python, str(PEER), *args, setup.sampler, str(UPDATE_KEYS), json.dumps(spec)])


def run_peer(argv: list[str]) -> dict:
    """The one JSON line the Reverb peer program ``argv`` prints last; BenchError if it fails
    or runs over an hour."""
    run = children.start_program(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = run.communicate(timeout=3600)
    except subprocess.TimeoutExpired:
        run.kill()
        run.communicate()
        raise BenchError("the Reverb peer ran over an hour: killed") from None
    if run.returncode != 0:
        raise BenchError(f"the Reverb peer failed (exit {run.returncode}):\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1])


def secure(folder) -> tuple[tuple, object]:
    """TLS files and a learner token in ``folder``: the server's flags and the clients'
    Security."""
    from flappy_dist.replay.client import Security
    from flappy_dist.replay.server.auth import add_token, new_token, token_hash
    from flappy_dist.replay.tls import make_certs

    files = make_certs(pathlib.Path(folder) / "tls", ["127.0.0.1"])
    token = new_token()
    auth = pathlib.Path(folder) / "auth.yaml"
    add_token(auth, "learner", token_hash(token))
    args = ("--auth-file", str(auth), "--tls-cert", str(files["server.pem"]))
    args += ("--tls-key", str(files["server.key"]))
    return args, Security(token=token, tls_ca=str(files["ca.pem"]))


class Setup:
    """One workload's recorded data and how it is measured."""

    def __init__(self, tmp, workload, envs, steps, seconds, chunk_length, sampler, log):
        self.workload, self.seconds, self.chunk_length = workload, seconds, chunk_length
        self.sampler, self.tmp = sampler, tmp
        print(f"{workload.name}: recording {envs} x {steps} steps ...", file=log, flush=True)
        self.data_path = os.path.join(tmp, f"{workload.name}.npz")
        np.savez(self.data_path, **workload.record(envs, steps))
        self.items = envs * steps


def run(
    envs=None,
    steps=None,
    sample_seconds=10.0,
    chunk_length=64,
    tls=False,
    peer=None,
    peer_python=REVERB_PYTHON,
    log=sys.stderr,
    sampler="uniform",
    rounds=1,
    workloads=("flappy",),
) -> dict:
    """The figures on plaintext of each of ``workloads`` (its ``envs`` x ``steps``, default the
    workload's), the table sampling by ``sampler`` (uniform, prioritized); with ``tls``, also
    over TLS with a token, and with ``peer`` ("reverb"), Reverb's, each side by side with the
    ratios. ``rounds`` > 1: all of it that many times in turn, each round's figures and, under
    "median", every figure's median over the rounds (a ratio against a peer whose speed swings
    between minutes, taken round by round). Several workloads: their results by name."""
    if peer == "reverb" and not pathlib.Path(peer_python).exists():
        raise BenchError(
            f"no Reverb venv at {peer_python}: `make bench-peers` builds .venv-reverb "
            "(dm-reverb 0.14.0 with TensorFlow, Python 3.11), or give --peer-python"
        )
    found = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in workloads:
            w = WORKLOADS[name]
            setup = Setup(
                tmp, w, envs or w.default_envs, steps or w.default_steps, sample_seconds,
                chunk_length, sampler, log,
            )  # fmt: skip
            results = []
            for number in range(1, rounds + 1):
                if rounds > 1:
                    print(f"{name}: round {number} of {rounds}", file=log, flush=True)
                results.append(one_round(setup, tls, peer, peer_python, log))
            found[name] = results[0]
            if rounds > 1:
                found[name] = {"rounds": results, "median": medians(results)}
    return found[workloads[0]] if len(workloads) == 1 else found


def one_round(setup: Setup, tls, peer, peer_python, log) -> dict:
    plain = measure(setup, (), None, log)
    result = {"flappy_dist": plain}
    if tls:
        print("the same over TLS, with a token ...", file=log, flush=True)
        secured = measure(setup, *secure(setup.tmp), log)
        result["tls_with_token"] = secured
        result["tls_vs_plaintext"] = {k: round(secured[k] / plain[k], 3) for k in RATIOS}
    if peer == "reverb":
        theirs = reverb(setup, peer_python, log)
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
    if set(result) <= set(WORKLOADS):  # several workloads: each in turn
        return "\n\n".join(f"workload {name}:\n{format_table(r)}" for name, r in result.items())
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
