"""A TCP proxy that makes a link slow and lossy, for the fault tests and benchmarks (issue 35):
this kernel has no netem qdisc, so the faults are made between a Zenoh client and its router.

    proxy = FaultProxy(listen_port, target_port, latency_s=0.2, rate_bps=10e6, reset_per_s=0.01)
    proxy.start() ... proxy.stop()        # or: python tests/fault_proxy.py LISTEN TARGET ...

Each direction of each connection delivers its bytes in order, `latency_s` after they arrived,
no faster than `rate_bps` (a token bucket per direction), and each connection is reset (both
sockets closed, as a router or a switch dropping it) with probability `reset_per_s` in every
second it lives, and at accept with probability `reset_at_accept`. Loopback only; the proxy's
counters (`stats`) say what it did. It runs its own asyncio loop in a thread."""

from __future__ import annotations

import argparse
import asyncio
import random
import threading
import time
from collections import Counter
from dataclasses import dataclass, field


@dataclass
class FaultProxy:
    listen_port: int
    target_port: int
    latency_s: float = 0.0
    rate_bps: float = 0.0
    """Bits per second per direction; 0: no cap."""
    reset_per_s: float = 0.0
    reset_at_accept: float = 0.0
    seed: int = 0
    stats: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._server: asyncio.base_events.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    def start(self) -> FaultProxy:
        self._thread.start()
        fut = asyncio.run_coroutine_threadsafe(self._serve(), self._loop)
        fut.result(10)
        return self

    def stop(self) -> None:
        async def close() -> None:
            if self._server is not None:
                self._server.close()
            for t in list(self._tasks):
                t.cancel()

        asyncio.run_coroutine_threadsafe(close(), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)

    async def _serve(self) -> None:
        self._server = await asyncio.start_server(self._accept, "127.0.0.1", self.listen_port)

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.stats["connections"] += 1
        if self._rng.random() < self.reset_at_accept:
            self.stats["resets"] += 1
            writer.transport.abort()
            return
        try:
            up_r, up_w = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            self.stats["target_refused"] += 1
            writer.transport.abort()
            return
        pipes = [
            asyncio.ensure_future(self._pipe(reader, up_w, "up")),
            asyncio.ensure_future(self._pipe(up_r, writer, "down")),
            asyncio.ensure_future(self._reset_later()),
        ]
        self._tasks.update(pipes)
        await asyncio.wait(pipes, return_when=asyncio.FIRST_COMPLETED)
        for p in pipes:
            p.cancel()
            self._tasks.discard(p)
        for w in (writer, up_w):
            w.transport.abort()

    async def _reset_later(self) -> None:
        """Returns (and so resets the connection) at a random second, `reset_per_s` a second."""
        if self.reset_per_s <= 0:
            await asyncio.Event().wait()
        while self._rng.random() >= self.reset_per_s:
            await asyncio.sleep(1.0)
        self.stats["resets"] += 1

    async def _pipe(self, r: asyncio.StreamReader, w: asyncio.StreamWriter, way: str) -> None:
        """Copy r to w: each block `latency_s` after it arrived, at most `rate_bps`."""
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def deliver() -> None:
            free_at = time.monotonic()
            while True:
                due, data = await queue.get()
                if not data:
                    return
                now = time.monotonic()
                if self.rate_bps > 0:  # the link is busy until the previous block has gone
                    free_at = max(free_at, now) + len(data) * 8 / self.rate_bps
                    due = max(due, free_at)
                if due > now:
                    await asyncio.sleep(due - now)
                w.write(data)
                await w.drain()
                self.stats[f"bytes_{way}"] += len(data)

        sender = asyncio.ensure_future(deliver())
        try:
            while data := await r.read(65536):
                await queue.put((time.monotonic() + self.latency_s, data))
            await queue.put((0.0, b""))
            await sender
        finally:
            sender.cancel()


def main() -> None:
    ap = argparse.ArgumentParser(description="A slow, lossy TCP proxy on loopback.")
    ap.add_argument("listen", type=int)
    ap.add_argument("target", type=int)
    ap.add_argument("--latency-s", type=float, default=0.2)
    ap.add_argument("--rate-mbps", type=float, default=10.0)
    ap.add_argument("--reset-per-s", type=float, default=0.01)
    args = ap.parse_args()
    proxy = FaultProxy(
        args.listen, args.target, args.latency_s, args.rate_mbps * 1e6, args.reset_per_s
    ).start()
    try:
        while True:
            time.sleep(10)
            print(dict(proxy.stats), flush=True)
    except KeyboardInterrupt:
        proxy.stop()


if __name__ == "__main__":
    main()
