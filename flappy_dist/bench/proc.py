"""A process's memory and CPU time from /proc (standard library only: the Reverb peer, which
runs in Reverb's own venv, reads them too)."""

import os
import pathlib
import random
import time


def proc_rss_bytes(pid: int) -> int:
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


def proc_cpu_seconds(pid: int) -> float:
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def priority_updates_for(
    seconds: float, keys, keys_per_call: int, mutate, finish=lambda: None
) -> dict:
    """Time ``mutate(updates)`` for ``seconds``, then ``finish()`` (a stream's wait for its last
    answers): 64 prepared calls of ``keys_per_call`` of ``keys`` (ints) each, random
    priorities in [0.1, 1.1), cycled; the same calls (seed 0) for ours and for the Reverb peer.
    Returns {"updates", "seconds"}."""
    rng = random.Random(0)
    calls = [
        {key: 0.1 + rng.random() for key in rng.sample(keys, keys_per_call)} for _ in range(64)
    ]
    start, done = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        mutate(calls[done % len(calls)])
        done += 1
    finish()
    return {"updates": done * keys_per_call, "seconds": time.perf_counter() - start}
