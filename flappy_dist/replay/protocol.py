"""What both ends of the replay service agree on, beside replay.proto: the service's name,
metadata keys, message sizes, the error a client sees, and tensors in messages.

A leaf: it imports only grpc, numpy and the generated stubs, so that the writer, the sampler
and the server can share it without importing one another.
"""

import grpc
import numpy as np

from flappy_dist.proto import replay_pb2

SERVICE = "flappy_dist.v1.Replay"
# The calls the server also serves on its control port (replay/server/process.py), and that clients
# send there once they know it: none waits behind insert traffic
CONTROL_METHODS = ("ServerInfo", "Checkpoint", "GetParams", "SetParams")
HEALTH_SERVICE = "grpc.health.v1.Health"
TOKEN_METADATA = "authorization"  # 'Bearer <token>' (replay/server/auth.py)
ACTOR_METADATA = "flappy-actor"  # an insert stream's metadata: the actor's name, for the fleet
MAX_MESSAGE_BYTES = 64 << 20  # gRPC's default of 4 MiB is less than a batch of 256 items
PARAMS_PIECE_BYTES = 1 << 20  # a parameter blob travels in pieces of this size
MAX_MUTATIONS = 1 << 16  # keys one MutatePriorities request may carry (updates and deletes)


class ReplayError(RuntimeError):
    """The server refused a call, or could not be reached; ``code`` is the gRPC status."""

    def __init__(self, message: str, code: grpc.StatusCode | None = None):
        super().__init__(message)
        self.code = code

    def __reduce__(self):  # keeps the code when a sampler process sends one to the learner
        return ReplayError, (str(self), self.code)


def replay_error(address: str, error: grpc.RpcError) -> ReplayError:
    """A failed call as the ReplayError that names the server and what it said."""
    code = error.code()
    if code == grpc.StatusCode.UNAVAILABLE:
        return ReplayError(f"replay server {address} is unavailable: {error.details()}", code)
    return ReplayError(f"replay server {address}: {code.name}: {error.details()}", code)


def from_tensor(tensor: replay_pb2.Tensor) -> np.ndarray:
    return np.frombuffer(tensor.data, dtype=np.dtype(tensor.dtype)).reshape(tuple(tensor.shape))


def fill_tensor(tensor: replay_pb2.Tensor, array: np.ndarray) -> None:
    """Write ``array`` into a message's tensor field in place: passing a Tensor to a message's
    constructor would copy its megabytes once more (2.9 ms, not 0.8 ms, for a batch of 256)."""
    array = np.ascontiguousarray(array)
    tensor.dtype, tensor.data = array.dtype.str, array.tobytes()
    tensor.shape[:] = array.shape
