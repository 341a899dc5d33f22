#!/usr/bin/env python3
"""A TCP relay that delays every byte by DELAY ± JITTER ms each way, for `make rehearsal` on a
kernel without `sch_netem` (deploy/rehearsal.sh).

    delay_relay.py LISTEN_HOST:PORT UPSTREAM_HOST:PORT DELAY_MS JITTER_MS

It starts passing bytes through at once; SIGUSR1 turns the delay on, SIGUSR2 off. Each chunk
read from one side is written to the other at its arrival time plus the delay, drawn uniformly
in [DELAY − JITTER, DELAY + JITTER], and never before the chunk ahead of it (a stream keeps its
order, as TCP over a jittered link does). A bounded queue per direction passes back-pressure on.
It delays the streams, not packets: TCP's own round trips on the relayed leg are not stretched
(the kernel's loss on that leg is, by the rehearsal's iptables rules). Prints one line when
listening and runs until killed.
"""

import asyncio
import random
import signal
import sys

CHUNK = 64 * 1024
QUEUED_CHUNKS = 256


class Link:
    def __init__(self, delay_ms: float, jitter_ms: float):
        self.delay, self.jitter, self.on = delay_ms / 1000.0, jitter_ms / 1000.0, False

    def draw(self) -> float:
        return max(0.0, self.delay + random.uniform(-self.jitter, self.jitter)) if self.on else 0.0


async def pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, link: Link) -> None:
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue = asyncio.Queue(QUEUED_CHUNKS)

    async def deliver() -> None:
        while True:
            due, data = await queue.get()
            if data is None:
                break
            wait = due - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
        if writer.can_write_eof():
            writer.write_eof()

    sender = asyncio.create_task(deliver())
    last = 0.0
    try:
        while data := await reader.read(CHUNK):
            last = max(loop.time() + link.draw(), last)
            await queue.put((last, data))
        await queue.put((last, None))
        await sender
    finally:
        sender.cancel()


async def serve(listen: str, upstream: str, link: Link) -> None:
    up_host, up_port = upstream.rsplit(":", 1)

    async def relay(down_r: asyncio.StreamReader, down_w: asyncio.StreamWriter) -> None:
        try:
            up_r, up_w = await asyncio.open_connection(up_host, int(up_port))
        except OSError:
            down_w.close()
            return
        try:
            await asyncio.gather(pump(down_r, up_w, link), pump(up_r, down_w, link))
        except (OSError, asyncio.IncompleteReadError):
            pass
        finally:
            for w in (up_w, down_w):
                w.close()

    host, port = listen.rsplit(":", 1)
    server = await asyncio.start_server(relay, host, int(port))
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGUSR1, lambda: setattr(link, "on", True))
    loop.add_signal_handler(signal.SIGUSR2, lambda: setattr(link, "on", False))
    print(f"relay listening on {listen} -> {upstream}", flush=True)
    async with server:
        await server.serve_forever()


def main() -> None:
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    listen, upstream, delay, jitter = sys.argv[1:]
    try:
        link = Link(float(delay), float(jitter))
    except ValueError:
        sys.exit(f"delay_relay: DELAY_MS and JITTER_MS must be numbers, got {delay!r} and {jitter!r}")
    if link.jitter > link.delay:
        sys.exit("delay_relay: the jitter must not exceed the delay")
    asyncio.run(serve(listen, upstream, link))


if __name__ == "__main__":
    main()
