"""``flappy-dist bench env``: steps per second of our envs against flappy-bird-gymnasium 0.4.0.

All three are measured in one process pinned to one core, driven by the scripted policy that
survives (random play dies at step 50, which would measure resets, not play). The reference and
our single env replay the same recorded actions, so they play the very same game; the policy's
own time is never counted.
"""

import os
import sys
import time

import numpy as np

from flappy_dist.env import FlappyBirdEnv, FlappyBirdVectorEnv
from flappy_dist.env.scripted import ScriptedPolicy

PRIVATE_ZONE = 30  # the value the reference hard-codes, so that both play the same game


def pin_to_one_core() -> int | None:
    """Pin this process to the last CPU it may use; return that CPU (None where unsupported)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def record_actions(steps: int, seed: int) -> list[int | None]:
    """Scripted actions for ``steps`` steps of one env; None marks a reset after an episode ends."""
    env = FlappyBirdEnv(private_zone=PRIVATE_ZONE)
    env.reset(seed=seed)
    policy = ScriptedPolicy()
    actions: list[int | None] = []
    while len(actions) < steps:
        action = int(policy(env.game)[0])
        actions.append(action)
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            actions.append(None)
            env.reset()
    return actions


def time_replay(env, actions, seed: int) -> tuple[float, int]:
    """Seconds spent in env.step/env.reset replaying ``actions``, and the env steps taken."""
    env.reset(seed=seed)
    steps = 0
    start = time.perf_counter()
    for action in actions:
        if action is None:
            env.reset()
        else:
            env.step(action)
            steps += 1
    return time.perf_counter() - start, steps


def time_vector(num_envs: int, steps: int, seed: int) -> tuple[float, int, int]:
    """Seconds spent in FlappyBirdVectorEnv.step over ``steps`` steps, env steps, pipes passed."""
    env = FlappyBirdVectorEnv(num_envs, private_zone=PRIVATE_ZONE)
    env.reset(seed=seed)
    policy = ScriptedPolicy()
    pipes = 0
    elapsed = 0.0
    for _ in range(steps):
        actions = policy(env.game)
        start = time.perf_counter()
        _, rewards, _, _, _ = env.step(actions)
        elapsed += time.perf_counter() - start
        pipes += int((rewards == 1.0).sum())
    return elapsed, num_envs * steps, pipes


def make_reference():
    try:
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import flappy_bird_gymnasium  # noqa: F401  (registers FlappyBird-v0)
        import gymnasium
    except ImportError as error:
        raise SystemExit(
            f"flappy-dist bench env: the reference env is not installed ({error}); "
            "install it with: pip install flappy-bird-gymnasium==0.4.0 (part of the dev extra)"
        ) from None
    return gymnasium.make("FlappyBird-v0").unwrapped


def run(steps: int, vector_steps: int, num_envs: int, seed: int, log=sys.stderr) -> dict:
    cpu = pin_to_one_core()
    print(f"pinned to cpu {cpu}; recording {steps} scripted actions", file=log)
    actions = record_actions(steps, seed)
    print("timing the reference env ...", file=log)
    ref_s, ref_steps = time_replay(make_reference(), actions, seed)
    print(f"  {ref_steps / ref_s:,.0f} steps/s; timing our single env ...", file=log)
    single_s, single_steps = time_replay(FlappyBirdEnv(private_zone=PRIVATE_ZONE), actions, seed)
    print(f"  {single_steps / single_s:,.0f} steps/s; timing our vector env ...", file=log)
    vec_s, vec_steps, pipes = time_vector(num_envs, vector_steps, seed)
    print(f"  {vec_steps / vec_s:,.0f} steps/s", file=log)
    reference = ref_steps / ref_s
    return {
        "reference_steps_per_s": round(reference, 1),
        "single_steps_per_s": round(single_steps / single_s, 1),
        "vector_steps_per_s": round(vec_steps / vec_s, 1),
        "num_envs": num_envs,
        "single_vs_reference": round(single_steps / single_s / reference, 2),
        "vector_vs_reference": round(vec_steps / vec_s / reference, 2),
        "steps": ref_steps,
        "vector_steps": vec_steps,
        "vector_pipes_passed": pipes,
        "cpu": cpu,
        "numpy": np.__version__,
    }


def format_table(result: dict) -> str:
    ref = result["reference_steps_per_s"]
    rows = [
        ("reference (flappy-bird-gymnasium 0.4.0)", ref, 1.0),
        ("FlappyBirdEnv", result["single_steps_per_s"], result["single_vs_reference"]),
        (
            f"FlappyBirdVectorEnv({result['num_envs']})",
            result["vector_steps_per_s"],
            result["vector_vs_reference"],
        ),
    ]
    lines = [f"{'env':42s} {'steps/s':>12s} {'vs reference':>13s}"]
    lines += [f"{name:42s} {rate:12,.0f} {ratio:12.2f}x" for name, rate, ratio in rows]
    lines.append(f"(one core: cpu {result['cpu']}; scripted policy; private_zone={PRIVATE_ZONE})")
    return "\n".join(lines)
