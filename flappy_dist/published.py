"""The learner -> actor contract of the server's parameter table.

The learner publishes its EMA weights every few updates as a new version, with two metadata
entries: ``train_step`` (its update count) and ``stop`` ("1" once its budget is spent: actors
stop). Actors pull newer versions and read ``stop``; ``run``, ``chaos`` and ``bench`` read the
train step of what the server holds. This module is the one place that writes and reads them.
"""

import dataclasses
from collections.abc import Mapping

TRAIN_STEP = "train_step"
STOP = "stop"


@dataclasses.dataclass(frozen=True)
class Published:
    """What the server holds: ``version`` 0 and ``train_step`` 0 before any publish."""

    version: int
    train_step: int
    stop: bool


def _parse(version: int, metadata: Mapping[str, str]) -> Published:
    return Published(version, int(metadata.get(TRAIN_STEP, "0")), metadata.get(STOP) == "1")


def parse(params_info) -> Published:
    """A ParamsInfo (``ServerInfo().params``, the answer to an actor's report) read."""
    return _parse(params_info.version, params_info.metadata)


def publish(client, blob: bytes, version: int, train_step: int, stop: bool = False) -> None:
    """Set ``blob`` as ``version`` of the weights, trained ``train_step`` updates."""
    client.set_params(blob, version, {TRAIN_STEP: str(train_step), STOP: "1" if stop else "0"})


def pull(client, newer_than: int) -> tuple[Published, bytes] | None:
    """The weights the server holds if newer than ``newer_than``, else None (cheap)."""
    newer = client.get_params(newer_than=newer_than)
    if newer is None:
        return None
    version, blob, metadata = newer
    return _parse(version, metadata), blob
