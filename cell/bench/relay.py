"""A TCP relay that delays what it forwards: a network link with latency, for tests and benches.

The kernels here have no `tc netem`, so a link's delay is made in user space: every chunk
read on one side is written on the other `delay` ± `jitter` seconds later, in order (a
chunk never overtakes the one before it). One process serves several listen → target
pairs; it prints `ready` once all of them listen, and stops when its stdin closes or
on SIGTERM.

    python -m cell.bench.relay --pair 10.0.0.1:7501=127.0.0.1:7447 --delay 0.010 --jitter 0.002
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import random
import signal
import sys


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float,
                jitter: float, rng: random.Random) -> None:
    """Forward one direction, each chunk `delay` ± `jitter` late, in order."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[tuple[float, bytes | None]] = asyncio.Queue()

    async def send() -> None:
        while True:
            due, data = await queue.get()
            wait = due - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            if data is None:
                break
            writer.write(data)
            await writer.drain()

    sender = asyncio.create_task(send())
    last = 0.0
    try:
        while data := await reader.read(65536):
            last = max(loop.time() + delay + rng.uniform(-jitter, jitter), last)
            queue.put_nowait((last, data))
    except ConnectionError:
        pass
    queue.put_nowait((last, None))
    with contextlib.suppress(ConnectionError):
        await sender
    writer.close()


async def _serve(pairs: list[tuple[tuple[str, int], tuple[str, int]]], delay: float,
                 jitter: float, seed: int) -> None:
    rng = random.Random(seed)
    servers = []
    for listen, target in pairs:
        async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                            target: tuple[str, int] = target) -> None:
            try:
                up_reader, up_writer = await asyncio.open_connection(*target)
            except OSError:
                writer.close()
                return
            await asyncio.gather(_pump(reader, up_writer, delay, jitter, rng),
                                 _pump(up_reader, writer, delay, jitter, rng))

        servers.append(await asyncio.start_server(on_client, *listen))
    print("ready", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGTERM, stop.set)

    def on_stdin() -> None:
        if not sys.stdin.read(1):  # closed: whoever started us is gone
            stop.set()

    loop.add_reader(sys.stdin.fileno(), on_stdin)
    await stop.wait()
    for server in servers:
        server.close()


def main() -> None:
    """Parse the pairs and relay until stopped."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", action="append", required=True, metavar="LISTEN=TARGET")
    parser.add_argument("--delay", type=float, default=0.010, help="seconds, each way")
    parser.add_argument("--jitter", type=float, default=0.002, help="seconds, uniform ±")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    pairs = [(_address(p.split("=")[0]), _address(p.split("=")[1])) for p in args.pair]
    asyncio.run(_serve(pairs, args.delay, args.jitter, args.seed))


if __name__ == "__main__":
    main()
