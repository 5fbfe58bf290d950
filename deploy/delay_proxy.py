"""A TCP proxy that delays every chunk by a fixed time, in both directions (stdlib asyncio only).

    python deploy/delay_proxy.py --listen 10.77.0.1:7448 --upstream 10.77.0.1:7447 --delay-ms 20

Each accepted connection gets its own connection to ``--upstream``; bytes read on one side are
written to the other ``--delay-ms`` later, in order, so a round trip through the proxy costs
2 x delay on top of the network. Used by ``deploy/netns-testbed.sh`` where the kernel has no
netem. Prints ``LISTENING host:port`` once it accepts connections; stops on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import socket
import sys

CHUNK = 65536
QUEUE = 1024  # chunks in flight per direction before reading pauses (TCP backpressure)


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        raise argparse.ArgumentTypeError(f"want HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


async def _forward(
    reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float
) -> None:
    """Copy reader to writer, each chunk ``delay`` seconds after it was read."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue(QUEUE)

    async def read() -> None:
        try:
            while data := await reader.read(CHUNK):
                await queue.put((loop.time() + delay, data))
        finally:
            await queue.put((loop.time() + delay, b""))

    async def write() -> None:
        while True:
            due, data = await queue.get()
            if (wait := due - loop.time()) > 0:
                await asyncio.sleep(wait)
            if not data:
                with contextlib.suppress(OSError):
                    writer.write_eof()
                return
            writer.write(data)
            await writer.drain()

    reading = asyncio.ensure_future(read())
    try:
        await write()
    finally:
        reading.cancel()
        with contextlib.suppress(asyncio.CancelledError, OSError):
            await reading


async def _serve_one(
    client_r: asyncio.StreamReader,
    client_w: asyncio.StreamWriter,
    upstream: tuple[str, int],
    delay: float,
) -> None:
    try:
        up_r, up_w = await asyncio.open_connection(*upstream)
    except OSError as exc:
        print(f"delay_proxy: upstream {upstream[0]}:{upstream[1]}: {exc}", file=sys.stderr)
        client_w.close()
        return
    _nodelay(client_w)
    _nodelay(up_w)
    tasks = [
        asyncio.ensure_future(_forward(client_r, up_w, delay)),
        asyncio.ensure_future(_forward(up_r, client_w, delay)),
    ]
    try:
        # one side closing or failing ends the connection
        await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
    finally:
        for task in tasks:
            task.cancel()
        for w in (client_w, up_w):
            w.close()
        await asyncio.gather(*tasks, return_exceptions=True)


async def serve(listen: tuple[str, int], upstream: tuple[str, int], delay_ms: float) -> None:
    """Accept on ``listen`` until SIGTERM/SIGINT."""
    delay = max(0.0, delay_ms) / 1000.0
    server = await asyncio.start_server(
        lambda r, w: _serve_one(r, w, upstream, delay), *listen, reuse_address=True
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    host, port = server.sockets[0].getsockname()[:2]
    print(f"LISTENING {host}:{port} -> {upstream[0]}:{upstream[1]} (+{delay_ms:g} ms each way)",
          flush=True)  # fmt: skip
    async with server:
        await stop.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="delay_proxy", description=__doc__.split("\n\n")[0])
    ap.add_argument("--listen", type=_address, required=True, help="HOST:PORT to accept on")
    ap.add_argument("--upstream", type=_address, required=True, help="HOST:PORT to connect to")
    ap.add_argument("--delay-ms", type=float, default=20.0, help="added delay per direction")
    args = ap.parse_args(argv)
    asyncio.run(serve(args.listen, args.upstream, args.delay_ms))
    return 0


if __name__ == "__main__":
    sys.exit(main())
