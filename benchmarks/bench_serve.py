"""Serving latency and throughput: `python -m cast_jax.serve`'s server and client against in-process `act`.

    python benchmarks/bench_serve.py [--models=demo,bench] [--requests=8] [--clients=1,4,16] [--vectorized]

For each model, a random-init VLAPolicy (the tokenizer and layout of nav:tiny's metadata; `demo` is nav:demo's
model, 56 px; `bench` the PaliGemma `bench` config of bench_paligemma.py, 224 px with the full 257,152-row
vocabulary and 128 action bins) is timed in-process (`policy.act`, one observation at a time), then served on a
loopback port (BackgroundServer, max batch 16, max wait 2 ms, every batch size compiled first) while 1, 4 and 16
client threads (`cast_jax.client.PolicyClient`, one connection each) send `--requests` requests each, back to
back. Prints p50 / p99 latency per request and requests/s. Images are 128 px frames, resized by the policy as the
benchmark's are. `--vectorized` serves with one vectorized forward per batch instead of the bit-exact loop.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time

import jax
import numpy as np

from cast_jax.client import PolicyClient
from cast_jax.models.paligemma import init_params
from cast_jax.policies import VLAPolicy
from cast_jax.serving.runner import PolicyRunner
from cast_jax.serving.server import BackgroundServer, ServerConfig
from cast_jax.tasks.vla import VLATask
from cast_jax.train.config_loading import config_from_args

MODELS = ("demo", "bench")
INSTRUCTIONS = ["move to the blue garbage bin", "turn left", "go past the red chair and stop", "follow the corridor"]


def make_policy(name: str, cache: str) -> VLAPolicy:
    """nav:demo's model, or bench_paligemma.BENCH with its 128 action bins after the full vocabulary (the small
    trained tokenizer's ids are valid rows of it), on nav:tiny's tokenizer metadata."""
    overrides = [("cache_dir", cache), ("workdir", f"{cache}/run")]
    if name == "demo":
        overrides.append(("model.vision.image_size", "56"))
    metadata = VLATask(config_from_args("nav:tiny", overrides)).metadata()
    if name == "bench":
        from bench_paligemma import BENCH  # this folder is on sys.path when a script in it runs

        metadata["model"] = BENCH.to_dict()
        metadata["tokenizer"]["action"].update(num_bins=BENCH.vocab.num_action_tokens,
                                               first_token_id=BENCH.vocab.first_action_id)
    policy = VLAPolicy.from_metadata(metadata, params=None)
    policy.params = init_params(policy.model_config, jax.random.key(0))
    return policy


def percentiles(seconds: list[float]) -> tuple[float, float]:
    ms = 1e3 * np.asarray(seconds)
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def frames(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (128, 128, 3), np.uint8) for _ in range(n)]


def in_process(policy: VLAPolicy, requests: int) -> tuple[float, float, float]:
    ims = frames(requests)
    policy.act(ims[0], INSTRUCTIONS[0])  # compile
    times = []
    start = time.perf_counter()
    for i, im in enumerate(ims):
        t = time.perf_counter()
        policy.act(im, INSTRUCTIONS[i % len(INSTRUCTIONS)])
        times.append(time.perf_counter() - t)
    return (*percentiles(times), requests / (time.perf_counter() - start))


def served(port: int, clients: int, requests: int) -> tuple[float, float, float, float]:
    """(p50 ms, p99 ms, requests/s, mean batch size) with `clients` concurrent connections."""
    ims, times, batches = frames(requests), [], []
    lock, barrier = threading.Lock(), threading.Barrier(clients + 1)
    conns = [PolicyClient("127.0.0.1", port) for _ in range(clients)]

    def work(client: PolicyClient, k: int) -> None:
        barrier.wait()
        for i in range(requests):
            t = time.perf_counter()
            reply = client.infer({"image": ims[i], "instruction": INSTRUCTIONS[(i + k) % len(INSTRUCTIONS)]})
            with lock:
                times.append(time.perf_counter() - t)
                batches.append(reply["server_timing"]["batch_size"])

    threads = [threading.Thread(target=work, args=(c, k)) for k, c in enumerate(conns)]
    for t in threads:
        t.start()
    barrier.wait()
    start = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    for c in conns:
        c.close()
    return (*percentiles(times), len(times) / wall, float(np.mean(batches)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", default="demo,bench")
    parser.add_argument("--requests", type=int, default=8, help="requests per client (and in-process calls)")
    parser.add_argument("--clients", default="1,4,16")
    parser.add_argument("--vectorized", action="store_true")
    args = parser.parse_args()
    clients = [int(c) for c in args.clients.split(",")]
    print(f"device: {jax.devices()[0].device_kind}; {'vectorized' if args.vectorized else 'exact'} batching")
    with tempfile.TemporaryDirectory() as cache:
        for name in args.models.split(","):
            policy = make_policy(name, cache)
            size = sum(x.size for x in jax.tree.leaves(policy.params))
            print(f"\n{name}: {size / 1e6:.1f}M parameters, {policy.image_size} px, "
                  f"{policy.action_tokenizer.num_tokens} action tokens")
            p50, p99, rate = in_process(policy, args.requests)
            print(f"{'':>22} {'p50 ms':>9} {'p99 ms':>9} {'req/s':>8} {'batch':>6}")
            print(f"{'in-process act':>22} {p50:9.1f} {p99:9.1f} {rate:8.2f} {1:6.1f}")
            runner = PolicyRunner(policy, exact=not args.vectorized, max_batch=16)
            runner.warm_up(16)
            with BackgroundServer(runner, ServerConfig(port=0, max_batch=16, max_wait_s=0.002)) as server:
                for c in clients:
                    p50, p99, rate, batch = served(server.port, c, args.requests)
                    print(f"{f'server, {c} client(s)':>22} {p50:9.1f} {p99:9.1f} {rate:8.2f} {batch:6.1f}")


if __name__ == "__main__":
    main()
