"""Serving trained policies over a websocket (`python -m cast_jax.serve`); the light client is `cast_jax.client`.

    protocol.py   the wire format (msgpack + numpy, openpi-client compatible), request checks, limits
    batcher.py    dynamic batching of concurrent requests into one call
    runner.py     a loaded policy as the server calls it: metadata and the batch function (the policy's own code)
    server.py     the websocket server: auth, /healthz, limits, draining on SIGTERM

Only `protocol` is light (numpy and msgpack); this package's __init__ imports nothing, so the client can use it.
"""
