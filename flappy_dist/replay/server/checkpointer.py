"""The replay server's checkpoints in its ``--checkpoint-dir``: the newest valid one loaded at
start (torn or corrupt ones passed over, and said so), one written on request, on a timer and
at stop, the newest KEEP_CHECKPOINTS kept, and what happened to them, for ServerInfo.

A checkpoint that cannot be written (a full disk, a folder gone read-only) leaves nothing
behind (checkpoint.write removes its temporary file) and the server serves on: the failure is
logged, counted and named in ServerInfo (``stats``), and the next try, once there is room,
writes a whole one.

A folder too small for the checkpoints it keeps (a small volume, say) makes room: before a
write that the last checkpoint's size says will not fit, and again after a write that ran out
of space, the oldest checkpoints go, one at a time (ones the start found torn first), but never
the newest valid one (the last this server wrote, or the one it started from), so that a
restart always has one. Each removal is logged and counted in ServerInfo; a folder that cannot
hold a new checkpoint beside that one says so at once.
"""

import errno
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
        self.last_path: pathlib.Path | None = None  # the newest this server wrote
        self.last_bytes = 0  # its size
        self.removed_for_room = 0  # older checkpoints removed to make room
        self._torn: set[pathlib.Path] = set()  # ones the start passed over
        self._lock = threading.Lock()  # the RPC, the timer and SIGTERM may overlap

    def load(self):
        """The newest valid checkpoint's (snapshots, params), or None; the bad ones newer
        than it are logged and listed in ``skipped``."""

        def skip(message: str) -> None:
            self.skipped.append(message)
            self.log(message)
            path = message.removeprefix("skipping checkpoint ").split(": ", 1)[0]
            self._torn.add(pathlib.Path(path))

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
            while self.last_bytes > self._free_bytes() and self._remove_one_for_room():
                pass  # the last checkpoint's size would not fit: make room first
            while True:
                try:
                    path = checkpoint.write(self.directory, snapshots, params)
                    break
                except OSError as error:
                    no_room = error.errno in (errno.ENOSPC, errno.EDQUOT)
                    if no_room and self._remove_one_for_room():
                        continue
                    self._failed(error, no_room)
                    raise
            self.written += 1
            self.last_error = ""
            self.last_written = time.monotonic()
            self.last_path, self.last_bytes = path, path.stat().st_size
            for old in self._kept()[:-KEEP_CHECKPOINTS]:
                old.unlink()
            return path

    def _kept(self) -> list[pathlib.Path]:
        """The checkpoints in the folder, oldest first."""
        return sorted(pathlib.Path(self.directory).glob(f"*{checkpoint.SUFFIX}"))

    def _free_bytes(self) -> int:
        try:
            stat = os.statvfs(self.directory)
        except OSError:
            return 0
        return stat.f_bavail * stat.f_frsize

    def _remove_one_for_room(self) -> bool:
        """Remove the oldest checkpoint that may go (a torn one first; never the newest valid
        one); False if none may."""
        newest_valid = self.last_path or (pathlib.Path(self.restored) if self.restored else None)
        kept = [p for p in self._kept() if p != newest_valid]
        if not kept:
            return False
        old = min(kept, key=lambda p: (p not in self._torn, p.name))
        size = old.stat().st_size
        old.unlink()
        self.removed_for_room += 1
        self.log(
            f"checkpoint folder {self.directory} is short of room ({self._free_bytes() >> 20} MB "
            f"free after removing {old.name}, {size >> 20} MB; the last checkpoint took "
            f"{self.last_bytes >> 20} MB): removed {old.name} to make room "
            f"({self.removed_for_room} removed so far)"
        )
        return True

    def _failed(self, error: OSError, no_room: bool) -> None:
        self.failed += 1
        self.last_error = f"{error.strerror or error} ({self.directory})"
        if no_room:
            kept = "only the newest valid checkpoint left in it" if self._kept() else "empty"
            self.last_error += (
                f": too small for a checkpoint ({self._free_bytes() >> 20} MB free, {kept}; "
                f"the last took {self.last_bytes >> 20} MB): give it more room"
            )
        self.log(
            f"checkpoint failed: {self.last_error}; nothing left behind, the server "
            f"serves on and tries again at the next one (failures: {self.failed})"
        )

    def every(self, seconds: float, stopping: threading.Event) -> None:
        """Write one every ``seconds`` until ``stopping`` is set (a thread's loop)."""
        while not stopping.wait(seconds):
            try:
                self.log(f"checkpoint written to {self.write()}")
            except OSError:
                pass  # logged and counted; the next period tries again

    def info(self) -> replay_pb2.CheckpointInfo:
        free = self._free_bytes()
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
            last_bytes=self.last_bytes,
            removed_for_room=self.removed_for_room,
        )
