"""Flow control of sampling, over a real server: a sampler's stream runs at most max_in_flight
items ahead of what its caller took, so the server's sample count and a samples_per_insert
limiter count what the learner took (within that); a client that grants no credit, or
malformed credit, is refused with a clear status and the server serves on."""

import contextlib
import threading

import grpc
import numpy as np
import pytest
from replay_helpers import ServerProcess, wait_until

from flappy_dist.proto import replay_pb2
from flappy_dist.replay.client import ReplayClient
from flappy_dist.replay.protocol import ReplayError
from flappy_dist.replay.sampler import Sampler
from flappy_dist.replay.writer import Writer, WriterCancelled

CONFIG = """
replay:
  tables:
    - name: steps
      max_size: 100000
      rate_limiter: {rate_limiter}
      signature:
        stacked: null
        fields:
          obs: {{dtype: float32, shape: [4]}}
          action: {{dtype: int64}}
"""


def server_for(tmp_path, rate_limiter="{min_size_to_sample: 1}") -> ServerProcess:
    return ServerProcess(tmp_path, config_text=CONFIG.format(rate_limiter=rate_limiter))


def write_steps(client, count: int, cancel=None) -> None:
    writer = Writer(client, "steps", cancel=cancel)
    try:
        for k in range(count):
            writer.append(obs=np.full(4, k, np.float32), action=k, env=k % 4)
    finally:
        writer.close()


def keep_writing(client, stop: threading.Event) -> None:
    with contextlib.suppress(WriterCancelled):  # stopped while the limiter held it back
        write_steps(client, 10**6, stop)


def samples(client) -> int:
    return client.server_info().tables[0].samples


@pytest.mark.parametrize("max_in_flight", [None, 160])
def test_the_server_samples_at_most_max_in_flight_beyond_what_next_handed_out(
    tmp_path, max_in_flight
):
    server = server_for(tmp_path)
    try:
        with ReplayClient(server.address) as client:
            write_steps(client, 2000)
            sampler = Sampler(client, "steps", 32, max_in_flight=max_in_flight)
            for _ in range(10):
                assert sampler.next()["obs"].shape == (32, 4)
            ahead = 64 if max_in_flight is None else max_in_flight
            # the stream has had time to run ahead as far as it may, and stops there
            assert wait_until(lambda: samples(client) == 320 + ahead, timeout=5), samples(client)
            threading.Event().wait(0.5)
            assert samples(client) == 320 + ahead
            sampler.close()
        assert server.stop() == 0
    finally:
        server.stop()


def test_a_samples_per_insert_ratio_holds_over_the_samples_the_learner_took(tmp_path):
    # 4 samples per insert, 100 items first, within 64 samples: samples - 4 x (inserts - 100)
    # stays within +-64 over what the server counted, +-(64 + 64) over what was taken
    server = server_for(
        tmp_path, "{samples_per_insert: 4, min_size_to_sample: 100, error_buffer: 64}"
    )
    stop = threading.Event()
    try:
        with ReplayClient(server.address) as client:
            writer = threading.Thread(target=keep_writing, args=(client, stop), daemon=True)
            writer.start()
            sampler = Sampler(client, "steps", 32)  # 64 items in flight at most
            taken = 0
            for _ in range(60):
                sampler.next()
                taken += 32
                info = client.server_info().tables[0]
                assert taken <= info.samples <= taken + 64 + 32, (taken, info.samples)
                off = taken - 4 * (info.inserts - 100)
                assert -64 - 64 - 32 <= off <= 64 + 32, (taken, info.inserts)
            sampler.close()
            stop.set()
            writer.join(30)
    finally:
        stop.set()
        server.stop()


def test_a_stream_without_credit_or_with_malformed_credit_is_refused_and_the_server_serves_on(
    tmp_path,
):
    server = server_for(tmp_path)
    try:
        with ReplayClient(server.address) as client:
            write_steps(client, 100)
            first = replay_pb2.SampleRequest(table="steps", batch_size=8, credit=8)
            cases = [
                ([replay_pb2.SampleRequest(table="steps", batch_size=8)], "update flappy-dist"),
                ([first, replay_pb2.SampleRequest(credit=0)], "granted credit 0"),
                ([first, replay_pb2.SampleRequest(credit=1 << 62)], "grant from 1 item"),
            ]
            for requests, message in cases:
                with pytest.raises(grpc.RpcError) as caught:
                    for _ in client.stub.SampleStream(iter(requests), timeout=10):
                        pass
                assert caught.value.code() == grpc.StatusCode.INVALID_ARGUMENT
                assert message in caught.value.details(), caught.value.details()
            # half-closed with credit for 3 batches: exactly 3 come, then the stream ends
            three = replay_pb2.SampleRequest(table="steps", batch_size=8, credit=24)
            assert len(list(client.stub.SampleStream(iter([three]), timeout=10))) == 3
            with pytest.raises(ValueError, match="at least one batch"):
                Sampler(client, "steps", 32, max_in_flight=31)
            sampler = Sampler(client, "steps", 8)
            assert sampler.next()["obs"].shape == (8, 4)
            sampler.close()
            with pytest.raises(ReplayError, match="NOT_FOUND"):
                Sampler(client, "nope", 8).next()
    finally:
        server.stop()
