"""``flappy-dist bench learner``: what the distributed plumbing costs the learner.

Per config: train-step updates/s on batches already in memory (``bare``), against updates/s of
the same learner fed as in production (``served``): a ``flappy-dist server`` in its own
process holding transitions of real LIDAR frames (the scripted policy's, as in bench replay),
the learner's sampler pulling batches over gRPC (``open_learner_sampler``: a sampler process
on the CPU, a thread that decodes on the device on a GPU). The table uses a MinSize
limiter so that no ratio throttles the measurement. Also the actor's loop (vector env, frame
memory, batched inference with the config's model) in env steps/s at 1, 16 and 64 envs and at
the config's ``actor.envs``, and what the bare speed asks of the rest: sampled items/s, inserts/s
at the table's samples per insert, and how many such actors give them.
The learner uses the config's ``learner.threads`` torch threads, the actor loop one, as in a run,
and trains on the config's ``learner.device`` (or ``--device``), with its bf16 and compile
switches; on CUDA, batches are decoded on the GPU.
"""

import copy
import dataclasses
import itertools
import math
import pathlib
import sys
import tempfile
import time

import numpy as np
import torch

from flappy_dist.agent.memory import FrameMemory
from flappy_dist.agent.model import MotionTransformer
from flappy_dist.agent.policy import boltzmann
from flappy_dist.bench.replay import server_process
from flappy_dist.bench.workloads import WORKLOADS
from flappy_dist.config import load
from flappy_dist.env import FlappyBirdVectorEnv
from flappy_dist.learner import Learner, open_learner_sampler, pick_device
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.writer import Writer

ACTOR_ENVS = (1, 16, 64)


def timed(step, seconds: float) -> float:
    """Calls of ``step`` per second over ``seconds`` (after one warm-up call)."""
    step()
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        count += 1
    return count / (time.perf_counter() - start)


def fill(address: str, data: dict) -> None:
    with ReplayClient(address, timeout=60) as client:
        writer = Writer(client, "experience", chunk_length=64)
        frames, actions = data["frames"], data["actions"]
        for e in range(len(frames)):
            writer.begin_episode(frames[e, 0])
            for k in range(actions.shape[1]):
                writer.step(
                    actions[e, k], data["rewards"][e, k], data["terminals"][e, k], frames[e, k + 1]
                )
            writer.end_episode()
        writer.close()


def actor_steps_per_s(model: MotionTransformer, envs: int, seconds: float) -> float:
    env = FlappyBirdVectorEnv(envs, private_zone=15)
    obs, _ = env.reset(seed=0)
    memory = FrameMemory(envs, model.config.frames)
    memory.reset(slice(None), obs)
    rng = np.random.default_rng(0)

    def step():
        with torch.no_grad():
            q = model(torch.from_numpy(memory.frames)).numpy()
        memory.push(env.step(boltzmann(q, 0.01, rng))[0])

    return envs * timed(step, seconds)


def bench_config(path: str, seconds: float, data: dict, device: str | None, log) -> dict:
    config = load(path)
    batch_size = config.learner.batch_size
    device = pick_device(device or config.learner.device)
    with tempfile.TemporaryDirectory() as tmp:
        horizon = config.learner.n_step
        workload = dataclasses.replace(WORKLOADS["flappy"], stack=config.model.frames)
        with server_process(tmp, 200_000, workload, horizon=horizon) as (_, address):
            fill(address, data)
            torch.manual_seed(0)
            torch.set_num_threads(config.learner.threads)
            learner = Learner(config, device)
            with ReplayClient(address, timeout=60) as client:
                sampler = open_learner_sampler(client, config.learner, device, 60.0)
                batches = [sampler.next() for _ in range(8)]
                held = itertools.cycle(batches)
                log(f"{path}: bare train steps for {seconds:g} s ...")
                bare = timed(lambda: learner.train_step(next(held)), seconds)
                log(f"{path}: served train steps for {seconds:g} s ...")
                served = timed(lambda: learner.train_step(sampler.next()), seconds)
                sampler.close()
    torch.set_num_threads(1)
    model = copy.deepcopy(learner.ema).cpu().eval()  # actors infer on their CPU
    actor = {}
    for envs in sorted({*ACTOR_ENVS, config.actor.envs}):
        log(f"{path}: actor loop with {envs} envs ...")
        actor[str(envs)] = round(actor_steps_per_s(model, envs, seconds / 3), 1)
    items = bare * batch_size
    inserts = items / config.tables[0].rate_limiter.samples_per_insert
    return {
        "device": str(device),
        "bf16": config.learner.bf16,
        "compile": config.learner.compile,
        "batch_size": batch_size,
        "n_step": config.learner.n_step,
        "double": config.learner.double,
        "threads": config.learner.threads,
        "parameters": sum(p.numel() for p in model.parameters()),
        "bare_updates_per_s": round(bare, 2),
        "served_updates_per_s": round(served, 2),
        "ratio": round(served / bare, 3),
        "actor_env_steps_per_s": actor,
        "sampled_items_per_s_needed": round(items),
        "inserts_per_s_needed": round(inserts),
        "actor_envs": config.actor.envs,
        "actors_needed": math.ceil(inserts / actor[str(config.actor.envs)]),
    }


def run(
    configs: list[str],
    seconds: float,
    device: str | None = None,
    log=lambda line: print(line, file=sys.stderr),
):
    log("recording 16 x 1000 scripted LIDAR steps ...")
    data = WORKLOADS["flappy"].record(16, 1000)
    return {
        pathlib.Path(path).stem: bench_config(path, seconds, data, device, log) for path in configs
    }


def format_table(result: dict) -> str:
    lines = []
    for name, r in result.items():
        actor = ", ".join(f"{n} envs {v:,.0f}" for n, v in r["actor_env_steps_per_s"].items())
        switches = "".join(f", {k}" for k in ("bf16", "compile", "double") if r[k])
        switches += f", {r['n_step']}-step" if r["n_step"] > 1 else ""
        lines += [
            f"{name} ({r['parameters']:,} parameters, batch {r['batch_size']}, on {r['device']}"
            f"{switches}, {r['threads']} torch threads):",
            f"  bare   {r['bare_updates_per_s']:8.2f} updates/s",
            f"  served {r['served_updates_per_s']:8.2f} updates/s   ratio {r['ratio']:.3f}",
            f"  actor env steps/s: {actor}",
            f"  at the bare speed: {r['sampled_items_per_s_needed']:,} sampled items/s, "
            f"{r['inserts_per_s_needed']:,} inserts/s: {r['actors_needed']} actors of "
            f"{r['actor_envs']} envs",
        ]
    return "\n".join(lines)
