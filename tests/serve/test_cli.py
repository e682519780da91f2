"""python -m cast_jax.serve as a process: a refused bind fails before loading anything; SIGTERM drains."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from cast_jax.client import PolicyClient
from tests.train.conftest import REPO, subprocess_env


def test_a_non_loopback_bind_without_a_token_is_refused(tmp_path, monkeypatch):
    env = {k: v for k, v in subprocess_env().items() if k != "CAST_JAX_SERVE_TOKEN"}
    out = subprocess.run([sys.executable, "-m", "cast_jax.serve", f"--workdir={tmp_path}", "--host=0.0.0.0"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "needs an auth token" in out.stderr, out.stderr
    (tmp_path / "token").write_text("short\n")
    out = subprocess.run([sys.executable, "-m", "cast_jax.serve", f"--workdir={tmp_path}", "--host=0.0.0.0",
                          f"--token_file={tmp_path / 'token'}"], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and "at least 16 printable characters" in out.stderr and "short" not in out.stderr


@pytest.mark.slow
def test_sigterm_drains_in_flight_requests(vla_run, vla_policy, tmp_path):
    env = subprocess_env()
    log = tmp_path / "serve.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "cast_jax.serve", f"--workdir={vla_run}", "--port=0",
                                 "--max_batch=2", "--max_wait_ms=1500"], cwd=REPO, env=env, stdout=out,
                                stderr=subprocess.STDOUT)
    try:
        deadline, port = time.monotonic() + 300, None
        while port is None and time.monotonic() < deadline and proc.poll() is None:
            found = re.search(r"on ws://127\.0\.0\.1:(\d+)", log.read_text())
            port = int(found.group(1)) if found else None
            time.sleep(0.2)
        assert port is not None, log.read_text()
        client = PolicyClient("127.0.0.1", port)
        image, reply = np.zeros((28, 28, 3), np.uint8), {}
        asking = threading.Thread(target=lambda: reply.update(client.infer({"image": image, "instruction": "stop"})))
        asking.start()
        time.sleep(0.5)  # the request now waits in its batch (max_wait 1.5 s)
        proc.send_signal(signal.SIGTERM)
        asking.join(60)
        assert proc.wait(60) == 0, log.read_text()
        vla_params = policies_params(vla_run)
        np.testing.assert_array_equal(reply["actions"], vla_params.act(image, "stop"))
        assert "draining: 1 request(s) in flight" in log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()


def policies_params(workdir):
    from cast_jax import policies

    return policies.load(workdir)
