"""A trained VLA as a tabletop policy (`cast_jax.policies.tabletop.VLAActFn`) and `--policy=WORKDIR` of the
evaluation CLI."""

from __future__ import annotations

import types

import numpy as np
import pytest

from cast_jax.errors import InputError
from cast_jax.policies.tabletop import VLAActFn
from cast_jax.tabletop.evaluation import check_action, main, resolve_policy, run_trial
from cast_jax.tabletop.policies import BUILTIN_POLICIES, OraclePolicy
from cast_jax.tabletop.tasks import build_trial


class FakeVLA:
    """What VLAActFn reads of a VLAPolicy: the action tokenizer's shape and act(image, instruction) -> [H, D]."""

    def __init__(self, action, horizon: int = 1, action_dim: int = 7) -> None:
        self.action_tokenizer = types.SimpleNamespace(horizon=horizon, action_dim=action_dim)
        self.action = np.asarray(action, np.float32)
        self.calls: list[tuple[tuple[int, ...], str]] = []

    def act(self, image, instruction):
        self.calls.append((np.asarray(image).shape, instruction))
        return self.action.reshape(1, -1)


def test_one_step_chunk_becomes_the_action_with_the_gripper_snapped():
    vla = FakeVLA([0.01, -0.02, 0.03, 0.0, 0.1, -0.1, 0.7])
    policy = VLAActFn(vla)
    action = policy(np.zeros((16, 16, 3), np.uint8), "pick up the red block")
    np.testing.assert_allclose(action[:6], [0.01, -0.02, 0.03, 0.0, 0.1, -0.1], atol=1e-6)
    assert action[6] == 1.0 and check_action(action, "t").shape == (7,)
    assert vla.calls == [((16, 16, 3), "pick up the red block")]
    vla.action[6] = 0.3
    assert policy(np.zeros((16, 16, 3), np.uint8), "x")[6] == 0.0


def test_a_chunked_or_navigation_vla_is_refused():
    with pytest.raises(ValueError, match=r"one 7-D action per step; this VLA gives chunks of 8 x 2"):
        VLAActFn(FakeVLA(np.zeros(16), horizon=8, action_dim=2))


def test_the_adapter_drives_a_closed_loop_trial():
    vla = FakeVLA(np.zeros(7))
    result = run_trial(VLAActFn(vla), build_trial("pick/block/clean", 0, 0), image_size=16)
    assert result.steps == build_trial("pick/block/clean", 0, 0).max_steps and not result.success
    assert {shape for shape, _ in vla.calls} == {(16, 16, 3)}


def test_resolve_policy_and_the_command_line_policy_argument(tmp_path):
    assert isinstance(resolve_policy("oracle"), OraclePolicy)
    assert set(BUILTIN_POLICIES) == {"oracle", "guess", "mean", "random"}
    with pytest.raises(InputError, match=r"--policy=nowhere: neither a built-in policy .* nor a folder"):
        main(["--policy=nowhere", "--tasks=pick/block/clean", "--trials=1"])
    with pytest.raises(InputError, match=r"no checkpoint in"):
        main([f"--policy={tmp_path}", "--tasks=pick/block/clean", "--trials=1"])
