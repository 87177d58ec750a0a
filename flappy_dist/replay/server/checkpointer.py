"""The replay server's checkpoints in its ``--checkpoint-dir``: the newest valid one loaded at
start (torn or corrupt ones passed over, and said so), one written on request, on a timer and
at stop, the newest KEEP_CHECKPOINTS kept, and what happened to them, for ServerInfo.

A checkpoint that cannot be written (a full disk, a folder gone read-only) leaves nothing
behind (checkpoint.write removes its temporary file) and the server serves on: the failure is
logged, counted and named in ServerInfo (``stats``), and the next try, once there is room,
writes a whole one.
"""

import os
import pathlib
import threading
import time

from flappy_dist.proto import replay_pb2
from flappy_dist.replay.server import checkpoint

KEEP_CHECKPOINTS = 3


class Checkpointer:
    def __init__(self, directory, snapshot, log=print):
        """``snapshot()``: (table snapshots, params) of the server now."""
        self.directory = directory
        self.snapshot = snapshot
        self.log = log
        self.written = self.failed = 0
        self.last_error = ""
        self.last_written = None  # monotonic time of the last success
        self.restored = ""
        self.skipped: list[str] = []
        self._lock = threading.Lock()  # the RPC, the timer and SIGTERM may overlap

    def load(self):
        """The newest valid checkpoint's (snapshots, params), or None; the bad ones newer
        than it are logged and listed in ``skipped``."""

        def skip(message: str) -> None:
            self.skipped.append(message)
            self.log(message)

        for partial in pathlib.Path(self.directory).glob(f".*{checkpoint.SUFFIX}.tmp"):
            self.log(f"removing {partial}: a checkpoint cut short while it was written")
            partial.unlink()
        found = checkpoint.newest_valid(self.directory, skip)
        if found is None:
            self.log(f"no checkpoint in {self.directory}: starting empty")
            return None
        path, snapshots, params = found
        self.restored = str(path)
        return snapshots, params

    def write(self):
        """Write a checkpoint; keep the newest KEEP_CHECKPOINTS. Returns its path; an OSError
        (counted and logged) leaves no file behind."""
        with self._lock:
            snapshots, params = self.snapshot()
            try:
                path = checkpoint.write(self.directory, snapshots, params)
            except OSError as error:
                self.failed += 1
                self.last_error = f"{error.strerror or error} ({self.directory})"
                self.log(
                    f"checkpoint failed: {self.last_error}; nothing left behind, the server "
                    f"serves on and tries again at the next one (failures: {self.failed})"
                )
                raise
            self.written += 1
            self.last_error = ""
            self.last_written = time.monotonic()
            for old in sorted(path.parent.glob(f"*{checkpoint.SUFFIX}"))[:-KEEP_CHECKPOINTS]:
                old.unlink()
            return path

    def every(self, seconds: float, stopping: threading.Event) -> None:
        """Write one every ``seconds`` until ``stopping`` is set (a thread's loop)."""
        while not stopping.wait(seconds):
            try:
                self.log(f"checkpoint written to {self.write()}")
            except OSError:
                pass  # logged and counted; the next period tries again

    def info(self) -> replay_pb2.CheckpointInfo:
        try:
            stat = os.statvfs(self.directory)
            free = stat.f_bavail * stat.f_frsize
        except OSError:
            free = 0
        age = -1.0 if self.last_written is None else time.monotonic() - self.last_written
        return replay_pb2.CheckpointInfo(
            directory=str(self.directory),
            written=self.written,
            failed=self.failed,
            last_error=self.last_error,
            last_written_age_seconds=age,
            restored=self.restored,
            skipped=self.skipped,
            free_bytes=free,
        )
