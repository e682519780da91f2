"""Serve a trained run's policy to robots over a websocket.

    python -m cast_jax.serve --workdir=W [--step=N] [--host=127.0.0.1] [--port=8000] [--max_batch=16]
        [--max_wait_ms=2] [--token_file=PATH] [--vectorized]

Loads the run with `cast_jax.policies.load` (a VLA or an atomic-policy run), then serves it on
ws://HOST:PORT (protocol: cast_jax/serving/protocol.py; clients: cast_jax.client.PolicyClient or openpi-client's
WebsocketClientPolicy) with `GET /healthz` on the same port. Listening beyond loopback requires a token
(--token_file, or the CAST_JAX_SERVE_TOKEN environment variable); clients send `Authorization: Api-Key <token>`.
SIGTERM (or Ctrl-C) drains: requests in flight are answered, then the server exits.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from cast_jax import cli
from cast_jax.serving.protocol import Limits
from cast_jax.serving.server import ServerConfig, check_bind

TOKEN_ENV = "CAST_JAX_SERVE_TOKEN"
MIN_TOKEN_CHARS = 16


def read_token(token_file: str | None) -> str | None:
    """The auth token from --token_file (whitespace stripped) or $CAST_JAX_SERVE_TOKEN; None when neither."""
    if token_file:
        try:
            token = Path(token_file).read_text().strip()
        except OSError as err:
            raise cli.UsageError(f"--token_file={token_file}: cannot read it ({err.strerror})") from None
        source = f"--token_file={token_file}"
    else:
        token, source = os.environ.get(TOKEN_ENV, "").strip(), f"${TOKEN_ENV}"
        if not token:
            return None
    if len(token) < MIN_TOKEN_CHARS or any(ch.isspace() or not ch.isprintable() for ch in token):
        raise cli.UsageError(f"{source}: the token must be at least {MIN_TOKEN_CHARS} printable characters without "
                             "spaces (e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))')")
    return token


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True, help="a trained run (VLA or atomic policy)")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on; non-loopback needs a token")
    parser.add_argument("--port", type=int, default=8000, help="0 = a free port (printed)")
    parser.add_argument("--max_batch", type=int, default=16, help="most requests batched into one call")
    parser.add_argument("--max_wait_ms", type=float, default=2.0,
                        help="how long the first request of a batch waits for others")
    parser.add_argument("--token_file", default=None, help=f"file holding the auth token (else ${TOKEN_ENV})")
    parser.add_argument("--vectorized", action="store_true",
                        help="one vectorized forward per batch (faster on accelerators; equal to act up to float "
                             "rounding) instead of the bit-exact per-item loop")
    parser.add_argument("--max_message_mb", type=float, default=Limits.max_message_bytes / 2**20)
    parser.add_argument("--max_connections", type=int, default=64)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    token = read_token(args.token_file)
    check_bind(args.host, token)  # before loading anything: a refused bind fails fast
    if args.max_batch < 1 or args.max_wait_ms < 0:
        raise cli.UsageError("--max_batch must be >= 1 and --max_wait_ms >= 0")
    # Its own handler: the model stack's imports configure the root logger (absl) at WARNING.
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    logger = logging.getLogger("cast_jax.serve")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False

    import asyncio

    from cast_jax import policies  # deferred: the model stack
    from cast_jax.serving.runner import PolicyRunner
    from cast_jax.serving.server import PolicyServer

    run = policies.open_run(args.workdir, args.step)
    policy = policies.load(args.workdir, run.step)
    limits = Limits(max_message_bytes=int(args.max_message_mb * 2**20))
    runner = PolicyRunner(policy, {"workdir": str(args.workdir), "step": run.step}, exact=not args.vectorized,
                          limits=limits, max_batch=args.max_batch)
    logger.info("compiling batch sizes up to %d", args.max_batch)
    runner.warm_up(args.max_batch)
    config = ServerConfig(host=args.host, port=args.port, token=token, max_batch=args.max_batch,
                          max_wait_s=args.max_wait_ms / 1e3, max_connections=args.max_connections, limits=limits)
    server = PolicyServer(runner, config)
    asyncio.run(server.run())


if __name__ == "__main__":
    sys.exit(cli.run(main))
