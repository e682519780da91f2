"""The websocket policy server: authentication, health checks, limits, dynamic batching, draining on SIGTERM.

One coroutine per connection reads a request, waits for its batch (`Batcher`) and sends the reply; nothing a
connection does (sending slowly, stalling mid-message, not reading replies) holds up the batcher or the other
connections. Each connection has one request in flight at a time, and incoming frames queue at most
`MAX_QUEUED_FRAMES` deep, so a flooding client slows itself down, not the server.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hmac
import ipaddress
import logging
import signal
import threading
import time
from http import HTTPStatus
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request as HTTPRequest
from websockets.http11 import Response

from cast_jax.errors import InputError
from cast_jax.serving.batcher import Batcher
from cast_jax.serving.protocol import API_KEY_SCHEME, Limits, ProtocolError, packb, parse_request, unpackb
from cast_jax.serving.runner import PolicyRunner

log = logging.getLogger("cast_jax.serve")
HEALTH_PATH = "/healthz"
MAX_QUEUED_FRAMES = 4


class InsecureBindError(InputError, ValueError):
    """Listening beyond loopback without an auth token."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name (or "" = every interface): not provably local


def check_bind(host: str, token: str | None) -> None:
    """Refuses a non-loopback address without a token (the policy would be open to the network)."""
    if not is_loopback(host) and not token:
        raise InsecureBindError(
            f"--host={host or '(all interfaces)'} listens beyond this machine and needs an auth token: "
            "--token_file=PATH or the CAST_JAX_SERVE_TOKEN environment variable (clients send "
            f"'Authorization: {API_KEY_SCHEME} <token>')")


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000  # 0 = a free port
    token: str | None = dataclasses.field(default=None, repr=False)  # never printed
    max_batch: int = 16
    max_wait_s: float = 0.002
    max_connections: int = 64
    drain_timeout_s: float = 30.0
    limits: Limits = dataclasses.field(default_factory=Limits)


class PolicyServer:
    """Serves one PolicyRunner. `await run(stop)` serves until `stop` is set (or SIGTERM/SIGINT in the main
    thread), then drains: no new requests, in-flight ones answered, connections closed with 1001."""

    def __init__(self, runner: PolicyRunner, config: ServerConfig):
        check_bind(config.host, config.token)
        self.runner, self.config = runner, config
        self._expected = f"{API_KEY_SCHEME} {config.token}".encode() if config.token else None
        self.port: int | None = None
        self.draining = False
        self.in_flight = 0
        self.connections = 0
        self.batcher: Batcher | None = None

    # --- handshake ------------------------------------------------------------------------------------

    def _process_request(self, connection: ServerConnection, request: HTTPRequest) -> Response | None:
        if request.path.split("?")[0] == HEALTH_PATH:
            if self.draining:
                return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "draining\n")
            return connection.respond(HTTPStatus.OK, "ok\n")
        if self._expected is not None:
            given = request.headers.get("Authorization", "").encode("utf-8", "replace")
            if not hmac.compare_digest(given, self._expected):
                log.warning("refused %s: missing or wrong API key", _peer(connection))
                return connection.respond(HTTPStatus.UNAUTHORIZED,
                                          f"missing or wrong API key (send 'Authorization: {API_KEY_SCHEME} ...')\n")
        if self.draining:
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "the server is shutting down\n")
        if self.connections >= self.config.max_connections:
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"too many connections (at most {self.config.max_connections})\n")
        return None

    # --- one connection -------------------------------------------------------------------------------

    async def _handle(self, ws: ServerConnection) -> None:
        self.connections += 1
        peer = _peer(ws)
        log.info("connected %s", peer)
        try:
            await ws.send(packb(self.runner.metadata))
            async for message in ws:
                reply = await self._reply(message)
                try:
                    await ws.send(reply)
                finally:
                    if isinstance(reply, bytes):
                        self.in_flight -= 1
        except ConnectionClosed:
            pass
        finally:
            self.connections -= 1
            log.info("disconnected %s", peer)

    async def _reply(self, message: str | bytes) -> str | bytes:
        """The reply to one message: a binary response (in_flight is then counted until it is sent), or a text
        error naming the problem."""
        if isinstance(message, str):
            return "error: expected a binary msgpack message, got a text frame"
        if self.draining:
            return "error: the server is shutting down"
        try:
            request = parse_request(unpackb(message), self.config.limits)
        except ProtocolError as err:
            return f"error: {err}"
        assert self.batcher is not None
        self.in_flight += 1
        try:
            response, timing = await self.batcher.submit(request)
        except ProtocolError as err:
            self.in_flight -= 1
            return f"error: {err}"
        except Exception as err:
            self.in_flight -= 1
            log.error("request failed: %s: %s", type(err).__name__, err)
            return f"error: the policy failed on this request ({type(err).__name__})"
        return packb({**response, "server_timing": {"infer_ms": 1e3 * timing.infer_s,
                                                    "queue_ms": 1e3 * timing.queue_s,
                                                    "batch_size": timing.batch_size}})

    # --- lifecycle ------------------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event | None = None, ready: threading.Event | None = None) -> None:
        stop = stop or asyncio.Event()
        loop = asyncio.get_running_loop()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, stop.set)
        self.batcher = Batcher(self.runner.run_batch, self.config.max_batch, self.config.max_wait_s)
        self.batcher.start()
        c = self.config
        server: Server = await serve(
            self._handle, c.host, c.port, process_request=self._process_request, compression=None,
            max_size=c.limits.max_message_bytes, max_queue=MAX_QUEUED_FRAMES, open_timeout=10, ping_interval=20,
            ping_timeout=20, close_timeout=5, server_header=None)
        self.port = server.sockets[0].getsockname()[1]
        log.info("serving %s policy on ws://%s:%d (batch <= %d, wait <= %.1f ms, auth %s)", self.runner.kind,
                 c.host, self.port, c.max_batch, 1e3 * c.max_wait_s, "on" if c.token else "off")
        if ready is not None:
            ready.set()
        await stop.wait()
        await self._drain(server)

    async def _drain(self, server: Server) -> None:
        self.draining = True
        log.info("draining: %d request(s) in flight", self.in_flight)
        server.close(close_connections=False)  # stop listening; open connections stay until answered
        deadline = time.monotonic() + self.config.drain_timeout_s
        while self.in_flight and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        assert self.batcher is not None
        await self.batcher.stop()
        await asyncio.gather(*(ws.close(1001, "server shutting down") for ws in list(server.connections)))
        await server.wait_closed()
        log.info("stopped")


def _peer(ws: ServerConnection) -> str:
    address: Any = ws.remote_address
    return f"{address[0]}:{address[1]}" if isinstance(address, tuple) else str(address)


class BackgroundServer:
    """A PolicyServer on its own event loop in a daemon thread (tests, benchmarks, notebooks).

        with BackgroundServer(runner, ServerConfig(port=0)) as server:
            PolicyClient("127.0.0.1", server.port).act(image, "stop")
    """

    def __init__(self, runner: PolicyRunner, config: ServerConfig):
        self.server = PolicyServer(runner, config)
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, daemon=True, name="policy-server")

    def _main(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._stop = asyncio.Event()
        try:
            self._loop.run_until_complete(self.server.run(self._stop, self._ready))
        except BaseException as err:
            self._error = err
            self._ready.set()

    @property
    def port(self) -> int:
        assert self.server.port is not None
        return self.server.port

    def start(self, timeout: float = 60.0) -> BackgroundServer:
        """Starts serving (once; a started server is returned as it is)."""
        if not self._thread.is_alive() and self.server.port is None:
            self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise RuntimeError(f"the server did not start: {self._error!r}")
        return self

    def stop(self, timeout: float = 60.0) -> None:
        if self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)

    def __enter__(self) -> BackgroundServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
