"""Where metrics go (stdout, <workdir>/metrics.jsonl, TensorBoard, wandb) and throughput/MFU arithmetic.

Only process 0 writes. Every logged step is one JSON line ``{"step": ..., "loss": ..., ...}``; validation
metrics carry a ``val/`` prefix and go to the same file, on their own lines.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from typing import Any

import jax
import ml_collections
from etils import epath
from tqdm import tqdm

from cast_jax import fs

# Dense bf16 peak FLOP/s per device, for the MFU estimate (override with config.metrics.peak_flops).
PEAK_FLOPS = {
    "TPU v4": 275e12,
    "TPU v5 lite": 197e12,
    "TPU v5e": 197e12,
    "TPU v5p": 459e12,
    "TPU v6 lite": 918e12,
    "NVIDIA H100": 989e12,
    "NVIDIA H200": 989e12,
    "NVIDIA A100": 312e12,
}


def peak_flops(device: jax.Device, override: float = 0.0) -> float | None:
    """The device's dense peak, None when unknown (MFU is then not reported, e.g. on CPU)."""
    if override > 0:
        return override
    kind = device.device_kind
    return next((v for k, v in PEAK_FLOPS.items() if kind.startswith(k)), None)


def train_flops_per_token(trained_params: int, frozen_params: int) -> float:
    """Matmul FLOPs per processed token: 6 per trained parameter (forward + both backward products), 2 per
    frozen one (forward only). Attention score FLOPs are left out: an estimate, as is customary."""
    return 6.0 * trained_params + 2.0 * frozen_params


class Throughput:
    """steps/s, examples/s, tokens/s and MFU over the interval since the last call."""

    def __init__(self, batch_size: int, tokens_per_example: int, flops_per_token: float, peak: float | None,
                 num_devices: int):
        self.batch_size, self.tokens_per_example = batch_size, tokens_per_example
        self.flops_per_token, self.peak, self.num_devices = flops_per_token, peak, num_devices
        self._time, self._step = None, None

    def start(self, step: int) -> None:
        self._time, self._step = time.perf_counter(), step

    def measure(self, step: int) -> dict[str, float]:
        now = time.perf_counter()
        steps, elapsed = step - self._step, now - self._time
        self._time, self._step = now, step
        if steps <= 0 or elapsed <= 0:
            return {}
        sps = steps / elapsed
        tokens = sps * self.batch_size * self.tokens_per_example
        out = {"steps_per_s": sps, "examples_per_s": sps * self.batch_size, "tokens_per_s": tokens}
        if self.peak:
            out["mfu"] = tokens * self.flops_per_token / (self.peak * self.num_devices)
        return out


class EventFileWriter:
    """TensorBoard scalars without the tensorboard package: an event file is a TFRecord file of Event
    protos (TensorFlow's own writer, tf.summary, needs tensorboard installed)."""

    def __init__(self, logdir: str):
        import socket

        import tensorflow as tf
        from tensorflow.core.util import event_pb2

        tf.config.set_visible_devices([], "GPU")
        self._event_pb2 = event_pb2
        epath.Path(logdir).mkdir(parents=True, exist_ok=True)
        path = f"{logdir}/events.out.tfevents.{int(time.time())}.{socket.gethostname()}"
        self._writer = tf.io.TFRecordWriter(path)
        self._write(event_pb2.Event(wall_time=time.time(), file_version="brain.Event:2"))

    def _write(self, event) -> None:
        self._writer.write(event.SerializeToString())

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        from tensorflow.core.framework import summary_pb2

        summary = summary_pb2.Summary(value=[summary_pb2.Summary.Value(tag=k, simple_value=v)
                                             for k, v in values.items()])
        self._write(self._event_pb2.Event(wall_time=time.time(), step=step, summary=summary))
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


class MetricWriter:
    """stdout + metrics.jsonl + TensorBoard (+ wandb); a no-op on every process but 0."""

    def __init__(self, workdir: str, config: ml_collections.ConfigDict, resumed_from: int | None = None):
        self.active = jax.process_index() == 0
        self._tb = self._wandb = None
        if not self.active:
            return
        root = epath.Path(workdir)
        root.mkdir(parents=True, exist_ok=True)
        # tf.io.gfile's GFile for a remote workdir: epath's open() of a gs:// path is a context manager only.
        self._jsonl = fs.open_file(fs.join(workdir, "metrics.jsonl"), "a")
        if resumed_from is not None:
            self._truncate_note(resumed_from)
        if config.metrics.tensorboard:
            self._tb = EventFileWriter(str(root / "tensorboard"))
        if config.metrics.wandb:
            try:
                import wandb
            except ImportError as e:
                raise ImportError("config.metrics.wandb=True needs the wandb package (`pip install wandb`)") from e
            self._wandb = wandb.init(project=config.metrics.wandb_project, name=root.name,
                                     config=json.loads(config.to_json_best_effort()), resume="allow")

    def _truncate_note(self, step: int) -> None:
        """Marks the resume point, so readers can drop lines of steps after it that a killed run logged."""
        self._jsonl.write(json.dumps({"step": step, "event": "resumed"}) + "\n")
        self._jsonl.flush()

    def write(self, step: int, metrics: Mapping[str, Any], prefix: str = "") -> None:
        if not self.active:
            return
        values = {f"{prefix}{k}": float(v) for k, v in metrics.items()}
        shown = " ".join(f"{k}={_fmt(v)}" for k, v in values.items())
        tqdm.write(f"[step {step}] {shown}")  # above the progress bar, not through it
        self._jsonl.write(json.dumps({"step": step, **values}) + "\n")
        self._jsonl.flush()
        if self._tb is not None:
            self._tb.scalars(step, values)
        if self._wandb is not None:
            self._wandb.log(values, step=step)

    def close(self) -> None:
        if not self.active:
            return
        self._jsonl.close()
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()


def _fmt(v: float) -> str:
    if math.isnan(v) or v == 0 or 1e-3 <= abs(v) < 1e5:
        return f"{v:.4g}"
    return f"{v:.3e}"


def read_jsonl(workdir: str) -> list[dict[str, Any]]:
    """The metrics of a run with, for every step, the line logged last (a resumed run re-logs steps that the
    killed one had logged after its last checkpoint). Event lines are dropped."""
    by_step: dict[tuple[int, bool], dict[str, Any]] = {}
    for line in (epath.Path(workdir) / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if "event" in row:
            continue
        is_val = any(k.startswith("val/") for k in row)
        by_step[(row["step"], is_val)] = row
    return [by_step[k] for k in sorted(by_step)]
