"""The robot-side client of `python -m cast_jax.serve`: numpy, websockets and msgpack only (no jax, no TensorFlow).

    client = PolicyClient("127.0.0.1", 8000)              # api_key=... when the server requires a token
    client.metadata["action_horizon"]                      # what the server said on connect
    chunk = client.act(image_uint8_hw3, "move to the red chair")   # float32 [H, D], waypoint-spacing units
    reply = client.infer({"image": frames, "instruction": "turn left", "seed": 3})   # the whole response

A dropped connection (the server restarted, the network blinked) is reopened and the request sent again, for up
to `reconnect_timeout` seconds: requests are stateless, so a resend is safe. A request the server rejects raises
ServerError with its message; a refused API key raises AuthError at once.
"""

from __future__ import annotations

import inspect
import time
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import websockets.sync.client
from websockets.exceptions import ConnectionClosed, InvalidStatus, InvalidURI

from cast_jax.serving.protocol import API_KEY_SCHEME, encode_request, packb, unpackb

# websockets >= 17 wants connect() as a context manager unless told this is a long-lived connection.
_DIRECT = {"legacy": True} if "legacy" in inspect.signature(websockets.sync.client.connect).parameters else {}


class ServerError(RuntimeError):
    """The server rejected a request; the message names the problem."""


class AuthError(ServerError):
    """The server refused the API key (HTTP 401)."""


class PolicyClient:
    """A synchronous client; one request at a time per client (use one client per thread)."""

    def __init__(self, host: str = "127.0.0.1", port: int | None = 8000, api_key: str | None = None, *,
                 reconnect_timeout: float = 30.0, request_timeout: float | None = 60.0):
        self.uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        if port is not None:
            self.uri += f":{port}"
        self._headers = {"Authorization": f"{API_KEY_SCHEME} {api_key}"} if api_key else None
        self.reconnect_timeout, self.request_timeout = reconnect_timeout, request_timeout
        self._ws: websockets.sync.client.ClientConnection | None = None
        self.metadata: dict[str, Any] = {}
        self._connect()

    @classmethod
    def from_url(cls, url: str, api_key: str | None = None, **kwargs: Any) -> PolicyClient:
        """ws://HOST:PORT (or wss://) -> a client."""
        parts = urlsplit(url)
        if parts.scheme not in ("ws", "wss") or not parts.hostname:
            raise ValueError(f"expected ws://HOST:PORT, got {url!r}")
        return cls(url, None, api_key, **kwargs)

    def _connect(self) -> None:
        """Opens the connection (retrying while the server is down) and reads the metadata it sends first."""
        deadline = time.monotonic() + self.reconnect_timeout
        delay = 0.05
        while True:
            try:
                ws = websockets.sync.client.connect(self.uri, compression=None, max_size=None,
                                                    additional_headers=self._headers, open_timeout=10,
                                                    **_DIRECT)
                metadata = ws.recv(timeout=10)
                break
            except InvalidStatus as err:
                status = err.response.status_code
                if status == 401:
                    raise AuthError(f"{self.uri}: the server refused the API key") from None
                if status != 503 or time.monotonic() > deadline:  # 503: shutting down or full; retry
                    raise ConnectionError(f"{self.uri}: HTTP {status} on connect") from None
            except InvalidURI:
                raise
            except (OSError, ConnectionClosed, TimeoutError) as err:
                if time.monotonic() > deadline:
                    raise ConnectionError(f"{self.uri}: no policy server ({err})") from err
            time.sleep(delay)
            delay = min(2 * delay, 1.0)
        if isinstance(metadata, str):
            ws.close()
            raise ServerError(metadata)
        self._ws, self.metadata = ws, unpackb(metadata)

    def infer(self, request: dict[str, Any]) -> dict[str, Any]:
        """One request map (protocol.py) -> the response map; reconnects and resends once the connection drops."""
        data = packb(request)
        for attempt in range(2):
            try:
                if self._ws is None:
                    self._connect()
                assert self._ws is not None
                self._ws.send(data)
                reply = self._ws.recv(timeout=self.request_timeout)
                break
            except (ConnectionClosed, OSError):
                self.close()
                if attempt:
                    raise
        if isinstance(reply, str):
            raise ServerError(reply)
        return unpackb(reply)

    def act(self, image: np.ndarray | bytes | list[bytes], instruction: str, **extra: Any) -> np.ndarray:
        """An observation (uint8 [H, W, 3], context frames [C, h, w, 3], or JPEG/PNG bytes) and its instruction ->
        the action chunk float32 [H, D]; extra: `image_mask`, `seed` (atomic policies)."""
        return self.infer(encode_request(image, instruction, **extra))["actions"]

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
