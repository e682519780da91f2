"""Through the websocket: bit-for-bit equality with act (batched and not), malformed input, auth, health,
reconnects, stalled clients, openpi-client, the benchmark through ws://, and the robot loop."""

from __future__ import annotations

import io
import json
import socket
import threading
import time
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
from PIL import Image
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from cast_jax.client import AuthError, PolicyClient, ServerError
from cast_jax.serving.protocol import Limits, packb, unpackb
from cast_jax.serving.runner import PolicyRunner
from cast_jax.serving.server import BackgroundServer, InsecureBindError, PolicyServer, ServerConfig

from .conftest import INSTRUCTIONS, context_frames, images

TOKEN = "a-test-token-0123456789abcdef"


def serve(policy, **config) -> BackgroundServer:
    limits = config.pop("limits", Limits())
    return BackgroundServer(PolicyRunner(policy, {"workdir": "test"}, limits=limits),
                            ServerConfig(port=config.pop("port", 0), limits=limits, **config)).start()


@pytest.fixture(scope="module")
def server(vla_policy):
    s = serve(vla_policy, max_batch=8, max_wait_s=0.3, limits=Limits(max_message_bytes=2**16, max_image_side=64))
    yield s
    s.stop()


def test_metadata_on_connect_and_healthz(server, vla_policy):
    with PolicyClient("127.0.0.1", server.port) as client:
        m = client.metadata
    assert (m["policy"], m["action_horizon"], m["action_dim"], m["context"]) == ("vla", 8, 2, 1)
    assert m["image_size"] == [vla_policy.image_size] * 2 and m["metres_per_unit"] == vla_policy.metres_per_unit
    assert m["run"] == {"workdir": "test"} and m["model"]["family"] == "paligemma"
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as reply:
        assert reply.status == 200 and reply.read() == b"ok\n"


def test_unbatched_requests_equal_act_bit_for_bit(server, vla_policy):
    with PolicyClient("127.0.0.1", server.port) as client:
        for image, instruction in zip(images(3), INSTRUCTIONS, strict=False):
            reply = client.infer({"image": image, "instruction": instruction})
            np.testing.assert_array_equal(reply["actions"], vla_policy.act(image, instruction))
            np.testing.assert_array_equal(reply["tokens"], vla_policy.act_tokens(image, instruction))
            np.testing.assert_array_equal(reply["actions_m"], reply["actions"] * np.float32(vla_policy.metres_per_unit))
            assert reply["valid"].all() and reply["server_timing"]["batch_size"] == 1
        png = io.BytesIO()
        Image.fromarray(images(1)[0]).save(png, format="PNG")
        np.testing.assert_array_equal(client.act(png.getvalue(), "stop"), vla_policy.act(images(1)[0], "stop"))


def test_concurrent_requests_are_batched_and_equal_act(server, vla_policy):
    n = 6
    ims, replies, barrier = images(n, seed=1), [None] * n, threading.Barrier(n)
    clients = [PolicyClient("127.0.0.1", server.port) for _ in range(n)]

    def ask(i: int) -> None:
        barrier.wait()
        replies[i] = clients[i].infer({"image": ims[i], "instruction": INSTRUCTIONS[i]})

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    for c in clients:
        c.close()
    assert max(r["server_timing"]["batch_size"] for r in replies) > 1  # they did share calls
    for i, reply in enumerate(replies):
        np.testing.assert_array_equal(reply["actions"], vla_policy.act(ims[i], INSTRUCTIONS[i]))


def _forged_array(dtype: str, data: bytes, shape: list[int]) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


GOOD = {"image": np.zeros((28, 28, 3), np.uint8), "instruction": "stop"}
MALFORMED = [
    ("text frame", "not json either", "got a text frame"),
    ("not msgpack", b"\xc1\xc1", "not a valid msgpack message"),
    ("not a map", packb([1, 2]), "must be a map"),
    ("missing image", packb({"instruction": "stop"}), "missing field 'image'"),
    ("missing instruction", packb({"image": GOOD["image"]}), "missing field 'instruction'"),
    ("wrong dtype", packb({**GOOD, "image": GOOD["image"].astype(np.float32)}), "expected dtype uint8"),
    ("wrong shape", packb({**GOOD, "image": np.zeros((28, 28), np.uint8)}), "expected shape"),
    ("wrong size", packb({**GOOD, "image": np.zeros((65, 20, 3), np.uint8)}), "each side must lie in"),
    ("two frames for a VLA", packb({**GOOD, "image": np.zeros((2, 28, 28, 3), np.uint8)}), "takes one frame"),
    ("object array", msgpack.packb({"image": _forged_array("|O", b"\0" * 8, [1]), "instruction": "x"}),
     "not allowed"),
    ("short array data", msgpack.packb({"image": _forged_array("|u1", b"\0" * 5, [2, 1, 3]), "instruction": "x"}),
     "needs 6 bytes"),
    ("non-UTF-8 text", b"\x82\xa5image" + packb(GOOD["image"]) + b"\xabinstruction\xa2\xff\xfe", "not valid UTF-8"),
    ("non-UTF-8 bytes", packb({**GOOD, "instruction": b"\xff"}), "instruction: not valid UTF-8"),
    ("oversized text", packb({**GOOD, "instruction": "go " * 400}), "at most 1024"),
    ("not an image", packb({**GOOD, "image": b"GIF89a...."}), "do not decode as JPEG or PNG"),
]


@pytest.mark.parametrize(("name", "message", "problem"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_messages_are_named_and_others_are_served(server, vla_policy, name, message, problem):
    with connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as bad:
        bad.recv(timeout=10)  # metadata
        bad.send(message)
        reply = bad.recv(timeout=60)
        assert isinstance(reply, str) and problem in reply, reply
        bad.send(packb(GOOD))  # the same connection still works
        assert isinstance(bad.recv(timeout=60), bytes)
        with PolicyClient("127.0.0.1", server.port) as other:  # and so does a second one
            np.testing.assert_array_equal(other.act(GOOD["image"], "stop"), vla_policy.act(GOOD["image"], "stop"))


def test_an_oversized_message_closes_its_connection_only(server, vla_policy):
    with connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as bad:
        bad.recv(timeout=10)
        bad.send(packb({**GOOD, "image": np.zeros((64, 64, 3), np.uint8), "pad": b"\0" * 2**16}))
        with pytest.raises(ConnectionClosed) as closed:
            bad.recv(timeout=30)
    assert closed.value.rcvd.code == 1009  # message too big
    with PolicyClient("127.0.0.1", server.port) as other:
        np.testing.assert_array_equal(other.act(GOOD["image"], "stop"), vla_policy.act(GOOD["image"], "stop"))


def test_a_stalled_client_does_not_block_the_others(server):
    stalled = socket.create_connection(("127.0.0.1", server.port))  # half a handshake, then silence
    stalled.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
    half = connect(f"ws://127.0.0.1:{server.port}", compression=None, legacy=True)
    half.recv(timeout=10)
    half.socket.sendall(b"\x82\xfe\x10\x00")  # a binary frame header announcing 4 KiB, then nothing
    try:
        with PolicyClient("127.0.0.1", server.port) as other:
            start = time.perf_counter()
            other.act(GOOD["image"], "stop")
            assert time.perf_counter() - start < 5
    finally:
        stalled.close()
        half.socket.close()


def test_a_non_loopback_bind_needs_a_token(vla_policy):
    runner = PolicyRunner(vla_policy)
    for host in ("0.0.0.0", "", "192.168.1.10", "robot.local"):
        with pytest.raises(InsecureBindError, match="needs an auth token"):
            PolicyServer(runner, ServerConfig(host=host))
    PolicyServer(runner, ServerConfig(host="0.0.0.0", token=TOKEN))  # with one it may


def test_the_token_is_checked(vla_policy):
    with serve(vla_policy, token=TOKEN) as s:
        with pytest.raises(AuthError):
            PolicyClient("127.0.0.1", s.port, api_key="wrong-token-0123456789abcdef")
        with pytest.raises(AuthError):
            PolicyClient("127.0.0.1", s.port)
        with PolicyClient("127.0.0.1", s.port, api_key=TOKEN) as client:
            assert client.act(GOOD["image"], "stop").shape == (8, 2)
        with urllib.request.urlopen(f"http://127.0.0.1:{s.port}/healthz", timeout=10) as reply:
            assert reply.status == 200  # liveness needs no token
        assert TOKEN not in repr(s.server.config)


def test_the_client_reconnects_after_a_restart(vla_policy):
    first = serve(vla_policy)
    port = first.port
    client = PolicyClient("127.0.0.1", port)
    expected = client.act(GOOD["image"], "stop")
    first.stop()
    second = serve(vla_policy, port=port)
    try:
        np.testing.assert_array_equal(client.act(GOOD["image"], "stop"), expected)
    finally:
        client.close()
        second.stop()


def test_atomic_policy_through_the_server(atomic_policy):
    obs = context_frames(atomic_policy, 3)
    masks = [np.array([False, True]), None, np.array([True, True])]
    with serve(atomic_policy, max_batch=4, max_wait_s=0.3) as s, PolicyClient("127.0.0.1", s.port) as client:
        assert client.metadata["policy"] == "atomic" and client.metadata["context"] == 2
        assert "turn left" in client.metadata["instructions"]
        for i, (o, m) in enumerate(zip(obs, masks, strict=True)):
            reply = client.infer({"image": o, "instruction": "turn left", "seed": i, "image_mask": m})
            np.testing.assert_array_equal(reply["actions"], atomic_policy.act(o, "turn left", seed=i,
                                                                              image_mask=m))
        with pytest.raises(ServerError, match="images: expected uint8"):
            client.act(obs[0][:, :16], "stop")  # frames of the wrong size
        with pytest.raises(ServerError, match="image_mask"):
            client.act(obs[0], "stop", image_mask=np.array([True, False]))
        with pytest.raises(ServerError):
            client.act(obs[0], "fly to the moon")  # not an atomic command


@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
def test_openpi_client_works_unchanged(vla_policy):
    wcp = pytest.importorskip("openpi_client.websocket_client_policy")
    with serve(vla_policy, token=TOKEN) as s:
        policy = wcp.WebsocketClientPolicy("127.0.0.1", s.port, api_key=TOKEN)
        assert policy.get_server_metadata()["policy"] == "vla"
        image = images(1)[0]
        out = policy.infer({"observation/image": image, "prompt": "turn left", "observation/state": np.zeros(3)})
        assert out["actions"].shape == (8, 2) and out["actions"].dtype == np.float32
        np.testing.assert_array_equal(out["actions"], vla_policy.act(image, "turn left"))
        with pytest.raises(RuntimeError, match="expected dtype uint8"):
            policy.infer({"observation/image": image.astype(np.float64), "prompt": "turn left"})


def test_evaluate_through_ws_equals_in_process(vla_run, tmp_path):
    from cast_jax import evaluate, policies

    args = ["--tasks=office/garbage_bin,kitchen/left_of_pillar", "--trials=1"]
    local = evaluate.main([f"--policy={vla_run}", f"--out={tmp_path / 'local'}", *args])
    with serve(policies.load(vla_run)) as s:
        served = evaluate.main([f"--policy=ws://127.0.0.1:{s.port}", f"--out={tmp_path / 'served'}", *args])
    drop = lambda r: json.dumps({k: v for k, v in r.items() if k != "policy"}, sort_keys=True)
    assert drop(served) == drop(local)
    assert (tmp_path / "served" / "results.md").exists()


def test_robot_loop_drives_the_shared_pd_controller(server, vla_policy):
    from cast_jax.robot_loop import RobotLoop, SimulatedRobot
    from cast_jax.sim.controller import PDController

    robot, sent = SimulatedRobot(image_size=28), []
    frames = []

    def camera() -> np.ndarray:
        frames.append(robot.camera())
        return frames[-1]

    def base(v: float, w: float) -> None:
        sent.append((v, w))
        robot.base(v, w)

    with PolicyClient("127.0.0.1", server.port) as client:
        steps = RobotLoop(client, camera, base).run("go forward", 3, realtime=False)
    pd = PDController()
    expected = [pd.command(vla_policy.act(f, "go forward"), vla_policy.metres_per_unit) for f in frames]
    assert [(s.speed, s.turn_rate) for s in steps] == expected and sent == [*expected, (0.0, 0.0)]


def test_healthz_is_unavailable_while_draining(vla_policy):
    s = serve(vla_policy)
    s.server.draining = True
    try:
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"http://127.0.0.1:{s.port}/healthz", timeout=10)
        assert err.value.code == 503
    finally:
        s.server.draining = False
        s.stop()


def test_unpack_of_server_reply_keeps_dtypes(server):
    with connect(f"ws://127.0.0.1:{server.port}", compression=None) as ws:
        ws.recv(timeout=10)
        ws.send(packb(GOOD))
        reply = unpackb(ws.recv(timeout=60))
    assert reply["actions"].dtype == np.float32 and reply["valid"].dtype == np.bool_
    assert reply["tokens"].dtype == np.int32
