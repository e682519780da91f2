"""The wire format of `python -m cast_jax.serve`: binary msgpack messages carrying numpy arrays over a websocket.

Arrays use openpi-client's msgpack-numpy encoding (`{b"__ndarray__": True, b"data", b"dtype", b"shape"}`,
scalars `{b"__npgeneric__": True, b"data", b"dtype"}`), so openpi's `WebsocketClientPolicy` talks to cast_jax
unchanged. This module needs only numpy and msgpack: the light client imports it.

Session: on connect the server sends its metadata (one binary message, `metadata`); then each binary request
gets one reply: a binary response, or a text frame naming what was wrong with the request (openpi's client
raises on text frames). Authentication is the HTTP header `Authorization: Api-Key <token>` of the handshake.

Request (a map; unknown keys are ignored, so openpi observations with extra fields pass):
    image | observation/image   uint8 [H, W, 3] (VLA; any size, resized as in training) or [C, h, w, 3] (the
                                atomic policy's context frames, oldest first), or JPEG/PNG bytes (a list of
                                them for context frames)
    instruction | prompt        str (UTF-8): the instruction, or the atomic command
    image_mask                  optional bool [C]: False for context frames that do not exist (atomic)
    seed                        optional int in [0, 2**31): the atomic policy's sampling seed (default 0)
Response:
    actions     float32 [H, D]  the chunk in the policy's units (waypoint-spacing units for navigation)
    actions_m   float32 [H, D]  the chunk in metres, where the run says how many metres a unit is
    valid       bool [H, D]     False where the model emitted no action token (value NaN)
    tokens      int32 [H*D]     the VLA's action tokens
    server_timing  {"infer_ms": the batch's policy call, "queue_ms": waiting for it, "batch_size": B}
"""

from __future__ import annotations

import dataclasses
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
API_KEY_SCHEME = "Api-Key"  # Authorization: Api-Key <token> (openpi-client's header)
IMAGE_KEYS = ("image", "observation/image")
INSTRUCTION_KEYS = ("instruction", "prompt")
# dtypes an array on the wire may have: plain numbers and booleans. Object and void arrays would be built from
# raw bytes (pointers), so they are refused on both ends.
ALLOWED_KINDS = frozenset("biuf")


class ProtocolError(ValueError):
    """A message that breaks the protocol; the text names the problem and is sent back to the client."""


@dataclasses.dataclass(frozen=True)
class Limits:
    """What one request may hold. `max_message_bytes` is enforced by the websocket layer (close code 1009)."""

    max_message_bytes: int = 16 * 2**20
    max_image_side: int = 2048
    max_context_frames: int = 16
    max_instruction_bytes: int = 1024

    def to_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind not in ALLOWED_KINDS:
        raise TypeError(f"unsupported dtype on the wire: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _dtype(code: Any) -> np.dtype:
    try:
        dtype = np.dtype(code.decode() if isinstance(code, bytes) else code)
    except (TypeError, ValueError, UnicodeDecodeError):
        raise ProtocolError(f"array: unknown dtype {code!r}") from None
    if dtype.kind not in ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise ProtocolError(f"array: dtype {dtype} is not allowed (numbers and booleans only)")
    return dtype


def _unpack_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        data, shape = obj.get(b"data"), obj.get(b"shape")
        dtype = _dtype(obj.get(b"dtype"))
        if not isinstance(data, bytes):
            raise ProtocolError("array: 'data' must be bytes")
        if not isinstance(shape, list | tuple) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise ProtocolError(f"array: 'shape' must be a list of non-negative ints, got {shape!r}")
        expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if expected != len(data):
            raise ProtocolError(f"array: shape {list(shape)} of {dtype} needs {expected} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        dtype = _dtype(obj.get(b"dtype"))
        try:
            return dtype.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError):
            raise ProtocolError(f"scalar: {obj.get(b'data')!r} is not a {dtype}") from None
    return obj


def packb(obj: Any) -> bytes:
    """A message (maps, lists, str, bytes, numbers, numpy arrays and scalars) -> msgpack bytes."""
    return msgpack.packb(obj, default=_pack_default)


def unpackb(data: bytes) -> Any:
    """msgpack bytes -> the message, arrays as read-only numpy arrays; ProtocolError for anything malformed."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except UnicodeDecodeError:
        raise ProtocolError("a string in the message is not valid UTF-8") from None
    except msgpack.ExtraData:
        raise ProtocolError("not one msgpack message: extra bytes after it") from None
    except (ValueError, TypeError, msgpack.UnpackException) as err:
        raise ProtocolError(f"not a valid msgpack message ({type(err).__name__}: {err})") from None


@dataclasses.dataclass(frozen=True)
class Request:
    """One decoded observation: `image` uint8 [H, W, 3] / [C, h, w, 3] or encoded bytes (a list for context
    frames), `instruction`, and the atomic policy's optional `image_mask` bool [C] and `seed`."""

    image: np.ndarray | bytes | list[bytes]
    instruction: str
    image_mask: np.ndarray | None = None
    seed: int = 0


def _field(message: dict, names: tuple[str, ...]) -> Any:
    for name in names:
        if name in message:
            return message[name]
    alias = f" (or {names[1]!r})" if len(names) > 1 else ""
    raise ProtocolError(f"missing field {names[0]!r}{alias}; the request has {sorted(map(str, message))}")


def _image(value: Any, limits: Limits) -> np.ndarray | bytes | list[bytes]:
    if isinstance(value, bytes):
        if not value:
            raise ProtocolError("image: empty bytes")
        return value
    if isinstance(value, list):
        if not value or len(value) > limits.max_context_frames or not all(isinstance(v, bytes) and v for v in value):
            raise ProtocolError(f"image: a list must hold 1 to {limits.max_context_frames} encoded frames (bytes)")
        return value
    if not isinstance(value, np.ndarray):
        raise ProtocolError(f"image: expected a uint8 array or JPEG/PNG bytes, got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise ProtocolError(f"image: expected dtype uint8, got {value.dtype}")
    if value.ndim not in (3, 4) or value.shape[-1] != 3:
        raise ProtocolError(f"image: expected shape [H, W, 3] or [C, H, W, 3], got {list(value.shape)}")
    h, w = value.shape[-3:-1]
    if min(h, w) < 1 or max(h, w) > limits.max_image_side:
        raise ProtocolError(f"image: {h} x {w} pixels; each side must lie in [1, {limits.max_image_side}]")
    if value.ndim == 4 and not 1 <= value.shape[0] <= limits.max_context_frames:
        raise ProtocolError(f"image: {value.shape[0]} context frames; at most {limits.max_context_frames}")
    return value


def parse_request(message: Any, limits: Limits) -> Request:
    """A decoded message -> Request, or ProtocolError naming the first problem."""
    if not isinstance(message, dict):
        raise ProtocolError(f"a request must be a map with 'image' and 'instruction', got {type(message).__name__}")
    image = _image(_field(message, IMAGE_KEYS), limits)
    instruction = _field(message, INSTRUCTION_KEYS)
    if isinstance(instruction, bytes):
        try:
            instruction = instruction.decode("utf-8")
        except UnicodeDecodeError:
            raise ProtocolError("instruction: not valid UTF-8") from None
    if isinstance(instruction, np.ndarray) and instruction.ndim == 0 and instruction.dtype.kind in "SU":
        instruction = str(instruction)
    if not isinstance(instruction, str):
        raise ProtocolError(f"instruction: expected a string, got {type(instruction).__name__}")
    size = len(instruction.encode("utf-8", "surrogatepass"))
    if size > limits.max_instruction_bytes:
        raise ProtocolError(f"instruction: {size} bytes; at most {limits.max_instruction_bytes}")
    mask = message.get("image_mask")
    if mask is not None and (not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.ndim != 1):
        raise ProtocolError("image_mask: expected a bool array [C]")
    seed = message.get("seed", 0)
    if isinstance(seed, np.integer):
        seed = int(seed)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**31:
        raise ProtocolError(f"seed: expected an int in [0, 2**31), got {seed!r}")
    return Request(image, instruction, mask, seed)


def encode_request(image: np.ndarray | bytes | list[bytes], instruction: str, **extra: Any) -> dict[str, Any]:
    """The request map for an observation (what the client sends); extra: image_mask, seed."""
    return {"image": image, "instruction": instruction, **{k: v for k, v in extra.items() if v is not None}}
