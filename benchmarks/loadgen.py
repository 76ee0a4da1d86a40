"""A lean HTTP/1.1 load generator for the serving benchmarks: keep-alive connections on one asyncio
loop, each posting pre-encoded request bodies back to back, as wrk does.

Why not httpx threads: on this 2-core host the load generator shares the cores with the server. 16
httpx client threads cost 4.3-4.8 core-ms per request (GIL hand-offs, httpx's request building),
more than half of what the server spends serving it, so a concurrency ratio measured with them
says as much about the client as about the server. This client costs a few tens of microseconds
per request, and its own CPU time is reported next to every measurement (`client_core_ms`).

Only what the benchmarks need: POST with a JSON body, a response with Content-Length (uvicorn's
JSONResponse), keep-alive. Anything else raises.
"""

from __future__ import annotations

import asyncio
import json
import socket
import time
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit


def encode_post(url: str, path: str, body: dict[str, Any]) -> bytes:
    """One POST request, head and JSON body, as bytes."""
    host = urlsplit(url).netloc
    data = json.dumps(body, separators=(",", ":")).encode()
    head = (
        f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(data)}\r\n\r\n"
    )
    return head.encode() + data


def _parse_head(head: bytes) -> tuple[int, int, str]:
    """(status, Content-Length, status line) of a response head."""
    status_line, *lines = head.decode("latin-1").split("\r\n")
    length = None
    for line in lines:
        name, _, value = line.partition(":")
        if name.strip().lower() == "content-length":
            length = int(value)
    if length is None:
        raise RuntimeError(f"response without Content-Length: {status_line}")
    return int(status_line.split(" ", 2)[1]), length, status_line


class Conn:
    """One blocking keep-alive connection, for latency samples taken one at a time."""

    def __init__(self, url: str):
        u = urlsplit(url)
        self._sock = socket.create_connection((u.hostname, u.port))
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._buf = b""

    def _read_until(self, n: int | None) -> bytes:
        while (n is None and b"\r\n\r\n" not in self._buf) or (n is not None and len(self._buf) < n):
            chunk = self._sock.recv(65536)
            if not chunk:
                raise RuntimeError("the server closed the connection")
            self._buf += chunk
        if n is None:
            i = self._buf.index(b"\r\n\r\n") + 4
        else:
            i = n
        out, self._buf = self._buf[:i], self._buf[i:]
        return out

    def post(self, request: bytes) -> bytes:
        """Send one request made by `encode_post`; the response body (a non-200 raises)."""
        self._sock.sendall(request)
        status, length, line = _parse_head(self._read_until(None))
        body = self._read_until(length)
        if status != 200:
            raise RuntimeError(f"{line}: {body[:300]!r}")
        return body

    def close(self) -> None:
        self._sock.close()


async def _exchange(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, request: bytes) -> bytes:
    writer.write(request)
    status, length, line = _parse_head(await reader.readuntil(b"\r\n\r\n"))
    body = await reader.readexactly(length)
    if status != 200:
        raise RuntimeError(f"{line}: {body[:300]!r}")
    return body


@dataclass
class Run:
    requests: int
    wall_s: float
    client_core_s: float  # this process's CPU time over the run
    latencies_s: list[float]

    @property
    def rps(self) -> float:
        return self.requests / self.wall_s

    @property
    def client_core_ms(self) -> float:
        """The load generator's own CPU per request, in core-milliseconds."""
        return 1e3 * self.client_core_s / self.requests


async def _run(url: str, requests: list[list[bytes]]) -> Run:
    u = urlsplit(url)
    conns = [await asyncio.open_connection(u.hostname, u.port) for _ in requests]
    lat: list[float] = []

    async def client(conn: tuple[asyncio.StreamReader, asyncio.StreamWriter], mine: list[bytes]) -> None:
        for req in mine:
            t0 = time.perf_counter()
            await _exchange(*conn, req)
            lat.append(time.perf_counter() - t0)

    try:
        c0, t0 = time.process_time(), time.perf_counter()
        await asyncio.gather(*(client(c, mine) for c, mine in zip(conns, requests)))
        wall, core = time.perf_counter() - t0, time.process_time() - c0
    finally:
        for _, w in conns:
            w.close()
    return Run(sum(map(len, requests)), wall, core, lat)


def run(url: str, requests: list[list[bytes]]) -> Run:
    """One keep-alive connection per inner list, each sending its requests one after another, all
    connections at once (connections are opened before the clock starts)."""
    return asyncio.run(_run(url, requests))
