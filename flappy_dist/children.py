"""Child processes of our commands (`run`, `chaos`, `bench`, the in-run evaluation) that end
with their parent: one killed with -9 (an OOM kill, a closed terminal's hard kill) leaves no
server, learner or actor behind holding ports and cores. The kernel sends each child SIGTERM
when its parent dies (Linux's PR_SET_PDEATHSIG), and it stops as it does on a Ctrl-C of the
parent: the learner and the server checkpoint first.

The child asks for that itself, first thing in ``flappy-dist``'s main (``PARENT_VARIABLE``
names the parent), not between fork and exec: nothing runs in a forked copy of a process
with gRPC's threads."""

import ctypes
import os
import queue
import signal
import socket
import subprocess
import sys
import threading

PARENT_VARIABLE = "FLAPPY_DIST_PARENT_PID"
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def set_on_signals(event: threading.Event, signums=(signal.SIGTERM, signal.SIGINT)) -> None:
    """Set ``event`` when one of ``signums`` comes. Not in the handler itself: Event.set takes
    the event's lock, which the main thread holds for a moment in each ``event.wait``, and a
    handler run in that moment waited for it for ever (a server that a run's kill -9 sent
    SIGTERM stayed up, seen once). The handler only puts into a SimpleQueue (safe in a
    handler), and a thread of its own sets the event."""
    signalled: queue.SimpleQueue = queue.SimpleQueue()

    def relay() -> None:
        signalled.get()
        event.set()

    threading.Thread(target=relay, daemon=True, name="signals").start()
    for signum in signums:
        signal.signal(signum, lambda *_: signalled.put(None))


def free_port() -> int:
    """A port of 127.0.0.1 that is free now, for a child server to listen on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args: list[str], prefix: list[str] = (), **popen) -> subprocess.Popen:
    """``python -m flappy_dist ARGS`` as a child that ends when this process does;
    ``prefix``: a program that execs it (``ip netns exec NAME``: on another host)."""
    return start_program([*prefix, sys.executable, "-m", "flappy_dist", *args], **popen)


def start_program(argv: list[str], **popen) -> subprocess.Popen:
    """A child program that calls ``end_with_parent()`` first: it ends when this process does."""
    env = {**popen.pop("env", os.environ), PARENT_VARIABLE: str(os.getpid())}
    return subprocess.Popen(argv, env=env, **popen)


def end_with_parent(parent: int | None = None) -> None:
    """In a child: SIGTERM to it when its parent ends, and an exit now if the parent has ended
    already. ``parent``: the parent's pid (a multiprocessing worker gives its
    ``parent_process().pid``); default: the one ``start`` named, if any (a command a user
    started: nothing). Not on Linux: nothing. The variable is not passed on to this process's
    own children."""
    named = os.environ.pop(PARENT_VARIABLE, None)
    parent = parent if parent is not None else named
    if parent is None or not sys.platform.startswith("linux"):
        return
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != int(parent):  # it died before the request: no signal will come
        sys.exit(f"flappy-dist: the process that started this one ({parent}) has ended")
