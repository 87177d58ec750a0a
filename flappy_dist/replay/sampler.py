"""The learner's side of sampling: batches decoded into tensors on its device, ahead of use."""

import contextlib
import queue
import threading

import grpc
import numpy as np
import torch

from flappy_dist.proto import replay_pb2
from flappy_dist.replay.client import ReplayError, _error, from_tensor
from flappy_dist.replay.codebook import ESCAPE
from flappy_dist.replay.decode import codebook_tensor, decode_windows, to_device
from flappy_dist.replay.table import CodedBatch


class Sampler:
    """Batches of a table as tensors on ``device``, fetched and decoded by a background thread
    ahead of use.

    ``next()`` returns ``{"obs": (B, T, 180), "next_obs": ..., "action": (B,), ...}``. The
    thread decodes with torch ops, which let go of the GIL, so that a train step in the main
    thread goes on meanwhile; for CUDA, the coded bytes go to pinned memory, then to the device
    without blocking, and are decoded there on a stream of the sampler's own.
    """

    def __init__(self, client, table: str, batch_size: int, prefetch: int, timeout, device="cpu"):
        self.client, self.timeout = client, timeout
        self.device = torch.device(device)
        self._queue: queue.Queue = queue.Queue(maxsize=prefetch)
        request = replay_pb2.SampleRequest(table=table, batch_size=batch_size, timeout_s=timeout)
        self._call = client.stub.SampleStream(request)
        self._codebook = np.zeros(0)
        self._codebook_tensor = None
        self._closing = False
        self._thread = threading.Thread(target=self._fetch, daemon=True, name="sampler")
        self._thread.start()

    def _fetch(self) -> None:
        # One thread for this thread's ops (the setting is per thread): the train step keeps
        # the learner's threads to itself.
        torch.set_num_threads(1)
        cuda = self.device.type == "cuda"
        stream = torch.cuda.Stream(self.device) if cuda else None
        try:
            with torch.cuda.stream(stream) if cuda else contextlib.nullcontext():
                for response in self._call:
                    batch = self._decode(response)
                    if cuda:
                        stream.synchronize()  # the sampler's own work only
                    self._queue.put(batch)
        except grpc.RpcError as error:
            if not self._closing:
                self._queue.put(_error(self.client.address, error))
        except ReplayError as error:
            self._call.cancel()
            self._queue.put(error)

    def _decode(self, response: replay_pb2.SampleResponse) -> dict[str, torch.Tensor]:
        added = from_tensor(response.codebook)
        if (
            response.codebook_start != len(self._codebook)
            or len(self._codebook) + len(added) > ESCAPE
        ):
            raise ReplayError(
                f"replay server {self.client.address} sent codebook codes from "
                f"{response.codebook_start}, this sampler holds {len(self._codebook)}: "
                "a server of another version? open a new sampler"
            )
        if len(added) or self._codebook_tensor is None:
            self._codebook = np.concatenate([self._codebook.astype(added.dtype), added])
            self._codebook_tensor = codebook_tensor(self._codebook, self.device)
        batch = CodedBatch(
            response.mask, response.codes, response.escapes, response.items, response.window, {}
        )
        frames = decode_windows(
            batch, self._codebook_tensor, added.dtype, tuple(response.row_shape)
        )
        fields = {
            name: to_device(from_tensor(t), self.device) for name, t in response.fields.items()
        }
        return {"obs": frames[:, :-1], "next_obs": frames[:, 1:], **fields}

    def next(self) -> dict[str, np.ndarray]:
        item = self.poll(self.timeout + 1.0)
        if item is None:
            raise ReplayError(
                f"no batch from {self.client.address} within {self.timeout + 1:g} s", None
            )
        return item

    def poll(self, timeout: float) -> dict[str, np.ndarray] | None:
        """The next batch, or None if none came within ``timeout`` s (for callers that check
        something else between waits)."""
        try:
            item = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        if isinstance(item, ReplayError):
            raise item
        if self.device.type == "cuda":  # made on the sampler's stream, used on this one
            for tensor in item.values():
                tensor.record_stream(torch.cuda.current_stream(self.device))
        return item

    def close(self) -> None:
        self._closing = True
        self._call.cancel()
        self._thread.join(timeout=5)
