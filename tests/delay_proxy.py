"""A TCP proxy that delays what it forwards: a link with latency and loss, where the kernel has
no netem. Every read is delivered ``delay`` seconds later, in order; with probability ``loss``
a read is held ``stall`` seconds longer, which is what TCP makes of a lost segment (the
stream waits for its retransmission; bytes are never dropped or reordered).

    python tests/delay_proxy.py LISTEN_HOST:PORT UPSTREAM_HOST:PORT --delay 0.05 --loss 0.02
"""

import argparse
import asyncio
import random


async def pump(reader, writer, delay: float, loss: float, stall: float, rng) -> None:
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue = asyncio.Queue()

    async def deliver() -> None:
        while True:
            due, data = await queue.get()
            if data is None:
                break
            await asyncio.sleep(max(0.0, due - loop.time()))
            writer.write(data)
            await writer.drain()
        writer.close()

    sender = asyncio.create_task(deliver())
    last_due = 0.0
    try:
        while data := await reader.read(65536):
            extra = stall if rng.random() < loss else 0.0
            last_due = max(last_due, loop.time() + delay + extra)
            queue.put_nowait((last_due, data))
    except ConnectionError:
        pass
    queue.put_nowait((0.0, None))
    try:
        await sender
    except ConnectionError:
        pass


async def serve(listen: str, upstream: str, delay: float, loss: float, stall: float) -> None:
    rng = random.Random(0)
    up_host, _, up_port = upstream.rpartition(":")

    async def handle(client_reader, client_writer) -> None:
        try:
            up_reader, up_writer = await asyncio.wait_for(
                asyncio.open_connection(up_host, int(up_port)), timeout=5
            )
        except (OSError, asyncio.TimeoutError):
            client_writer.close()
            return
        await asyncio.gather(
            pump(client_reader, up_writer, delay, loss, stall, rng),
            pump(up_reader, client_writer, delay, loss, stall, rng),
        )

    host, _, port = listen.rpartition(":")
    server = await asyncio.start_server(handle, host, int(port))
    print(f"proxy listening on {listen}", flush=True)
    async with server:
        await server.serve_forever()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("listen")
    parser.add_argument("upstream")
    parser.add_argument("--delay", type=float, default=0.05, help="seconds each way")
    parser.add_argument("--loss", type=float, default=0.02, help="share of reads stalled")
    parser.add_argument("--stall", type=float, default=0.2, help="seconds a stalled read waits")
    args = parser.parse_args()
    asyncio.run(serve(args.listen, args.upstream, args.delay, args.loss, args.stall))
