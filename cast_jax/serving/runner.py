"""A loaded policy as the server calls it: its metadata, and a batch function over decoded requests.

Everything model-specific is the policy's own code (`cast_jax.policies`): its image and prompt preprocessing,
its input checks and its batched act (`act_batch`, bit for bit `act` per item). This module only checks each
request with those checks first, so that one bad request fails alone instead of failing its batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.models.atomic import encode_commands
from cast_jax.policies import AtomicPolicy, VLAPolicy
from cast_jax.serving.protocol import PROTOCOL_VERSION, Limits, ProtocolError, Request


class PolicyRunner:
    """Wraps a VLAPolicy or an AtomicPolicy. `run_batch(requests)` -> one response map or exception each."""

    def __init__(self, policy: VLAPolicy | AtomicPolicy, run: dict[str, Any] | None = None, exact: bool = True,
                 metres_per_unit: float | None = None, limits: Limits | None = None, max_batch: int = 16):
        """run: the run's identity for the metadata (workdir, step); exact: bit-identical batching (see
        `VLAPolicy.act_tokens_batch`); metres_per_unit: overrides the run's (atomic runs store none)."""
        if not isinstance(policy, VLAPolicy | AtomicPolicy):
            raise TypeError(f"can serve a VLAPolicy or an AtomicPolicy, not {type(policy).__name__}")
        self.policy, self.exact = policy, exact
        self.kind = "vla" if isinstance(policy, VLAPolicy) else "atomic"
        if metres_per_unit is None and isinstance(policy, VLAPolicy):
            metres_per_unit = policy.metres_per_unit
        self.metres_per_unit = metres_per_unit
        self.metadata = self._metadata(run or {}, limits or Limits(), max_batch)

    def _metadata(self, run: dict[str, Any], limits: Limits, max_batch: int) -> dict[str, Any]:
        p = self.policy
        if isinstance(p, VLAPolicy):
            a = p.action_tokenizer
            shape = {"action_horizon": a.horizon, "action_dim": a.action_dim, "image_size": [p.image_size] * 2,
                     "context": 1, "image_resized": True, "instructions": "free text",
                     "model": {"family": "paligemma", "config": p.model_config.to_dict(), "decoding": p.decoding,
                               "num_bins": a.num_bins}}
        else:
            c = p.config
            shape = {"action_horizon": c.horizon, "action_dim": c.action_dim, "image_size": list(c.input_size),
                     "context": c.context, "image_resized": False,
                     "instructions": [str(a) for a in ATOMIC_COMMANDS] if c.command_encoder == "embedding"
                     else "free text",
                     "model": {"family": "atomic_diffusion", "config": c.to_dict()}}
        return {"protocol": PROTOCOL_VERSION, "policy": self.kind, **shape,
                "units": "waypoint spacings per step (robot frame, x forward, y left)",
                "metres_per_unit": self.metres_per_unit, "exact_batching": self.exact, "max_batch": max_batch,
                "limits": limits.to_dict(), "run": run}

    def warm_up(self, max_batch: int) -> None:
        """Compiles the batched call for every padded batch size up to `max_batch`, so no request waits for it."""
        from cast_jax.policies.batching import bucket

        if isinstance(self.policy, VLAPolicy):
            size = self.policy.image_size
            request = Request(np.zeros((size, size, 3), np.uint8), "stop")
        else:
            c = self.policy.config
            request = Request(np.zeros((c.context, *c.input_size, 3), np.uint8), self.metadata["instructions"][0]
                              if isinstance(self.metadata["instructions"], list) else "stop")
        sizes = sorted({bucket(n) for n in range(1, max_batch + 1)}) if self.exact else range(1, max_batch + 1)
        for n in sizes:
            for response in self.run_batch([request] * n):
                if isinstance(response, BaseException):
                    raise response

    def _prepare(self, request: Request) -> tuple[Any, Request]:
        """The request's observation as the policy's batched act takes it; ValueError naming what is wrong."""
        p = self.policy
        if isinstance(p, VLAPolicy):
            image = request.image
            if isinstance(image, np.ndarray) and image.ndim == 4:
                if image.shape[0] != 1:
                    raise ValueError(f"image: this VLA takes one frame [H, W, 3], got {image.shape[0]} frames")
                image = image[0]
            if isinstance(image, list):
                if len(image) != 1:
                    raise ValueError(f"image: this VLA takes one frame, got {len(image)} encoded frames")
                image = image[0]
            return p.preprocess_image(image), request
        observation = p.observation(request.image)
        encode_commands([request.instruction], p.config)  # an unknown command fails here, alone
        if request.image_mask is not None and (request.image_mask.shape != (p.config.context,)
                                               or not request.image_mask[-1]):
            raise ValueError(f"image_mask: expected bool [{p.config.context}] with the current (last) frame True, "
                             f"got {list(request.image_mask.shape)}")
        return observation, request

    def run_batch(self, requests: Sequence[Request]) -> list[dict[str, Any] | BaseException]:
        """Checks each request, then runs the good ones in one batched call (in the policy's worker thread)."""
        out: list[dict[str, Any] | BaseException | None] = [None] * len(requests)
        good: list[tuple[int, Any, Request]] = []
        for i, request in enumerate(requests):
            try:
                observation, request = self._prepare(request)
                good.append((i, observation, request))
            except ValueError as err:
                out[i] = ProtocolError(str(err))
        if good:
            for (i, _, _), response in zip(good, self._act([o for _, o, _ in good], [r for _, _, r in good]),
                                           strict=True):
                out[i] = response
        return out  # type: ignore[return-value]

    def _act(self, observations: list[Any], requests: list[Request]) -> list[dict[str, Any]]:
        p, instructions = self.policy, [r.instruction for r in requests]
        tokens: np.ndarray | None = None
        if isinstance(p, VLAPolicy):
            tokens = p.act_tokens_batch(observations, instructions, exact=self.exact)
            actions, valid = p.decode_tokens(tokens)
        else:
            actions = p.act_batch(observations, instructions, [r.seed for r in requests],
                                  [r.image_mask for r in requests], exact=self.exact).astype(np.float32)
            valid = np.isfinite(actions)
        responses = []
        for i in range(len(requests)):
            response: dict[str, Any] = {"actions": actions[i], "valid": valid[i]}
            if self.metres_per_unit is not None:
                response["actions_m"] = (actions[i] * np.float32(self.metres_per_unit)).astype(np.float32)
            if tokens is not None:
                response["tokens"] = tokens[i].astype(np.int32)
            responses.append(response)
        return responses

