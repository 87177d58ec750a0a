"""``flappy-dist bench scale``: one replay server against many clients.

1. Streams: 1, 16, 64, 256 and 1,024 insert streams at once, from up to 4 processes (each an
   asyncio loop holding its share of the streams on one channel), every stream writing its own
   episode in chunks of 64 real LIDAR steps and waiting for each confirmation. The streams
   start at random moments over ``spread`` seconds, as independent actors do (released at one
   moment, they stay in step: every stream's chunk reaches the server in one wave per round
   trip), and are measured for ``seconds`` after that. Per level: inserts/s, the chunk round
   trip (p50, p99), the server's resident memory per open stream, and ServerInfo's latency
   meanwhile (called every ``info_every`` seconds, 20 ms by default, from this process).
2. A fleet: ``--actors`` real actor processes of ``--actor-envs`` envs and a learner, on a
   config's table and limiter (cpu.yaml: 32:1), for ``--fleet-seconds``: each actor's env
   steps/s and its longest stall, the learner's updates/s, ServerInfo's latency throughout.
"""

import asyncio
import itertools
import multiprocessing as mp
import os
import pathlib
import random
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from flappy_dist import children, published
from flappy_dist.bench.proc import proc_rss_bytes
from flappy_dist.bench.replay import server_process
from flappy_dist.bench.workloads import WORKLOADS

LEVELS = (1, 16, 64, 256, 1024)
CHUNK = 64
PROCESSES = 4


def _columns(frames: np.ndarray) -> list:
    from flappy_dist.proto import replay_pb2
    from flappy_dist.replay.chunk_codec import Field, encode_column

    steps = len(frames)
    values = {
        "obs": frames,
        "action": np.zeros(steps, np.int64),
        "reward": np.zeros(steps, np.float32),
        "terminal": np.zeros(steps, bool),
    }
    return [
        replay_pb2.Column(name=name, data=encode_column(Field(name, v.dtype, v.shape[1:]), v))
        for name, v in values.items()
    ]


async def _write_streams(address, streams, seconds, spread, first_id, chunks, opened, go, results):
    import grpc

    from flappy_dist.proto import replay_pb2, replay_pb2_grpc

    channel = grpc.aio.insecure_channel(address, options=[("grpc.max_send_message_length", -1)])
    stub = replay_pb2_grpc.ReplayStub(channel)
    started, measure = asyncio.Event(), asyncio.Event()
    waiting = [streams]  # streams whose first chunk is not confirmed yet
    items, rtts, window = 0, [], [0.0, 0.0]  # the chunks confirmed in it count
    phases = random.Random(first_id)

    async def stream(i: int) -> None:
        nonlocal items
        call = stub.InsertStream()
        for k in itertools.count():
            step = k * CHUNK
            request = replay_pb2.InsertRequest(
                table="experience",
                episode_id=first_id + i,
                first_step=step,
                steps=CHUNK,
                columns=chunks[(i + k) % len(chunks)],
                items=list(range(max(0, step - 1), step + CHUNK - 1)),
                timeout_s=60,
            )
            start = time.monotonic()
            await call.write(request)
            answer = await call.read()
            now = time.monotonic()
            if k == 0:  # open: wait until every stream of every process is
                waiting[0] -= 1
                if not waiting[0]:
                    started.set()
                await measure.wait()
                await asyncio.sleep(phases.uniform(0, spread))
            elif now >= window[1]:
                break
            elif now >= window[0]:
                rtts.append(now - start)
                items += answer.items_inserted
        await call.done_writing()

    tasks = [asyncio.create_task(stream(i)) for i in range(streams)]
    await started.wait()
    opened.set()
    await asyncio.get_running_loop().run_in_executor(None, go.wait)
    window[0] = time.monotonic() + spread
    window[1] = window[0] + seconds
    measure.set()
    await asyncio.gather(*tasks)
    results.put({"items": items, "seconds": seconds, "rtts": rtts})
    await channel.close()


def stream_load(address, streams, seconds, spread, first_id, data_path, opened, go, results):
    """Process: ``streams`` insert streams; each sends a chunk, then, once ``go`` is set, all
    write for ``spread`` + ``seconds``, each from a random moment of the first ``spread``."""
    children.end_with_parent(mp.parent_process().pid)
    frames = np.load(data_path)["frames"]
    chunks = [_columns(frames[e, :CHUNK]) for e in range(len(frames))]
    asyncio.run(
        _write_streams(address, streams, seconds, spread, first_id, chunks, opened, go, results)
    )


def _poll_info(client, stop: threading.Event, latencies: list, every: float, seen=None) -> None:
    while not stop.wait(every):
        start = time.perf_counter()
        info = client.server_info()
        latencies.append(time.perf_counter() - start)
        if seen is not None:
            seen(info)


def _ms(values: list, q: float) -> float:
    return round(1e3 * float(np.quantile(values, q)), 2) if values else float("nan")


def streams(levels, seconds: float, spread: float, info_every: float, checkout, log) -> list:
    from flappy_dist.replay.client import ReplayClient

    ctx = mp.get_context("spawn")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data_path = os.path.join(tmp, "episodes.npz")
        np.savez(data_path, **WORKLOADS["flappy"].record(8, CHUNK))
        with server_process(tmp, max_size=20_000, checkout=checkout) as (server, address):
            with ReplayClient(address, timeout=30) as client:
                first_id = 1
                # Fill the table first (20,000 items, then FIFO), so that the memory growth of
                # each level is its streams', not its data's; the fill is not a result.
                for level in (None, *levels):
                    filling, level = level is None, level or PROCESSES
                    processes = min(PROCESSES, level)
                    shares = [
                        level // processes + (p < level % processes) for p in range(processes)
                    ]
                    rss_before = proc_rss_bytes(server.pid)
                    results, go = ctx.Queue(), ctx.Event()
                    opened = [ctx.Event() for _ in shares]
                    workers = []
                    for share, event in zip(shares, opened, strict=True):
                        args = (address, share, seconds, spread, first_id, data_path)
                        args += (event, go, results)
                        workers.append(ctx.Process(target=stream_load, args=args))
                        first_id += share
                    for worker in workers:
                        worker.start()
                    for event in opened:
                        event.wait(120)
                    rss_open = proc_rss_bytes(server.pid)
                    go.set()
                    time.sleep(spread)
                    stop, latencies = threading.Event(), []
                    poller = threading.Thread(
                        target=_poll_info, args=(client, stop, latencies, info_every)
                    )
                    poller.start()  # during the streams' measured seconds
                    time.sleep(seconds)
                    stop.set()
                    poller.join()
                    done = [results.get(timeout=120) for _ in workers]
                    for worker in workers:
                        worker.join()
                    rtts = [r for d in done for r in d["rtts"]]
                    row = {
                        "streams": level,
                        "processes": processes,
                        "start_spread_s": spread,
                        "inserts_per_s": round(sum(d["items"] / d["seconds"] for d in done)),
                        "insert_rtt_p50_ms": _ms(rtts, 0.5),
                        "insert_rtt_p99_ms": _ms(rtts, 0.99),
                        "server_rss_mb": round(rss_open / 2**20, 1),
                        "server_kb_per_stream": round((rss_open - rss_before) / 1024 / level, 1),
                        "server_info_p50_ms": _ms(latencies, 0.5),
                        "server_info_p99_ms": _ms(latencies, 0.99),
                        "server_info_max_ms": _ms(latencies, 1.0),
                    }
                    if not filling:
                        print(f"  {row}", file=log, flush=True)
                        rows.append(row)
    return rows


def _child(args: list[str], log_path: pathlib.Path) -> subprocess.Popen:
    log = open(log_path, "w")  # noqa: SIM115 (the child keeps it)
    return children.start(args, stdout=log, stderr=subprocess.STDOUT)


def fleet(config: str, actors: int, envs: int, seconds: float, log) -> dict:
    """Server, ``actors`` actors and a learner for ``seconds`` once all are playing."""
    from flappy_dist.children import free_port
    from flappy_dist.replay.client import ReplayClient

    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        port = free_port()
        address = f"127.0.0.1:{port}"
        children = [_child(["server", "--config", config, "--port", str(port)], tmp / "server")]
        try:
            with ReplayClient(address, timeout=60) as client:
                for i in range(actors):
                    args = ["actor", "--server", address, "--config", config, "--envs", str(envs)]
                    children.append(_child([*args, "--seed", str(1000 * i)], tmp / f"actor-{i}"))
                learner = ["learner", "--server", address, "--config", config]
                children.append(_child([*learner, "--run-dir", str(tmp / "run")], tmp / "learner"))
                print(f"  waiting for {actors} actors and the learner ...", file=log, flush=True)
                deadline = time.monotonic() + 300
                while True:
                    info = client.server_info()
                    playing = sum(a.env_steps > 0 for a in info.actors)
                    step = published.parse(info.params).train_step
                    if playing == actors and step > 0:
                        break
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"{playing} of {actors} actors playing, step {step}")
                    time.sleep(1)
                samples: list[tuple[float, dict, int]] = []

                def seen(info) -> None:
                    steps = {a.name: a.env_steps for a in info.actors}
                    samples.append(
                        (time.monotonic(), steps, published.parse(info.params).train_step)
                    )

                stop, latencies = threading.Event(), []
                poller = threading.Thread(
                    target=_poll_info, args=(client, stop, latencies, 0.5, seen)
                )
                poller.start()
                time.sleep(seconds)
                stop.set()
                poller.join()
                (table,) = [t for t in client.server_info().tables if t.name == "experience"]
        finally:  # the actors and the learner first, while the server is still there
            for group in (children[1:], children[:1]):
                for child in group:
                    child.terminate()
                for child in group:
                    try:
                        child.wait(30)
                    except subprocess.TimeoutExpired:
                        child.kill()
    (t0, first, step0), (t1, last, step1) = samples[0], samples[-1]
    rates, stalls = [], []
    for name in first:
        rates.append((last.get(name, 0) - first[name]) / (t1 - t0))
        changes = [
            t
            for (t, s, _), (_, p, _) in zip(samples[1:], samples, strict=False)
            if s.get(name) != p.get(name)
        ]
        moments = [t0, *changes, t1]
        stalls.append(max(b - a for a, b in zip(moments, moments[1:], strict=False)))
    updates = (step1 - step0) / (t1 - t0)
    spi = table.samples_per_insert
    return {
        "config": config,
        "actors": actors,
        "envs_per_actor": envs,
        "seconds": round(t1 - t0, 1),
        "env_steps_per_s": round(sum(rates)),
        "actor_env_steps_per_s_min": round(min(rates), 1),
        "actor_env_steps_per_s_max": round(max(rates), 1),
        "actor_longest_gap_s": round(max(stalls), 1),
        "learner_updates_per_s": round(updates, 1),
        "limiter_admits_env_steps_per_s": round(updates * _batch_size(config) / spi),
        "server_info_p50_ms": _ms(latencies, 0.5),
        "server_info_p99_ms": _ms(latencies, 0.99),
        "server_info_max_ms": _ms(latencies, 1.0),
    }


def _batch_size(config: str) -> int:
    from flappy_dist.config import load

    return load(config).learner.batch_size


def run(args, log=sys.stderr) -> dict:
    """``args``: bench scale's options."""
    print("insert streams ...", file=log, flush=True)
    rows = streams(
        args.streams, args.seconds, args.start_spread, args.info_every, args.server_from, log
    )
    result = {"streams": rows}
    if args.actors:
        fleet_of = f"{args.actors} actors of {args.actor_envs} envs"
        print(f"fleet: {fleet_of} and a learner ...", file=log, flush=True)
        result["fleet"] = fleet(args.config, args.actors, args.actor_envs, args.fleet_seconds, log)
    return result


def format_table(result: dict) -> str:
    rows = result["streams"]
    keys = list(rows[0])
    lines = ["  ".join(f"{k:>18}" for k in keys)]
    lines += ["  ".join(f"{row[k]:>18,}" for k in keys) for row in rows]
    if "fleet" in result:
        lines.append("")
        lines += [f"{key:32s} {value!s:>14}" for key, value in result["fleet"].items()]
    return "\n".join(lines)
