"""Protocol v1 of ``schemas/PROTOCOL.md``: MessagePack with named fields,
arrays as ``{dtype, shape, data}``, reply envelopes, error codes and keys.

Messages are plain dicts with the documented field names; this module
encodes and checks them, and nothing here does I/O.
"""

from __future__ import annotations

import re
from typing import Any, Dict, Optional, Sequence

import msgpack
import numpy as np

PROTOCOL_VERSION = 1

#: Every error code a peer may answer with.
ERROR_CODES = (
    "version_mismatch",
    "malformed",
    "unknown_task",
    "unknown_session",
    "invalid_shape",
    "invalid_value",
    "too_many_envs",
    "too_large",
    "bad_state",
    "internal",
    "unknown_elite",
    "unsupported",
)

_DTYPES = {
    "f32": np.dtype("<f4"),
    "f64": np.dtype("<f8"),
    "i32": np.dtype("<i4"),
    "i64": np.dtype("<i8"),
    "u8": np.dtype("u1"),
    "bool": np.dtype("?"),
}
_NAMES = {v: k for k, v in _DTYPES.items()}


class ProtocolError(Exception):
    """A message that breaks the protocol; ``code`` is the error code to answer with."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class RemoteError(Exception):
    """A peer answered with a typed error reply."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def pack(msg: Any) -> bytes:
    """Any message as MessagePack (dicts become maps with named fields)."""
    return msgpack.packb(msg, use_bin_type=True)


def unpack(data: bytes) -> Any:
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as e:  # msgpack raises several types
        raise ProtocolError("malformed", f"not MessagePack: {e}") from e


def encode_array(a: Any, dtype: Optional[str] = None) -> Dict[str, Any]:
    """A numpy array (or nested sequence) as a protocol Array."""
    arr = np.asarray(a)
    if dtype is not None:
        arr = arr.astype(_DTYPES[dtype])
    elif arr.dtype == np.float64 or arr.dtype == np.float32:
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    dt = _NAMES.get(arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype)
    if dt is None:
        raise ProtocolError("invalid_shape", f"dtype {arr.dtype} has no protocol name")
    return {
        "dtype": dt,
        "shape": [int(s) for s in arr.shape],
        "data": np.ascontiguousarray(arr, dtype=_DTYPES[dt]).tobytes(),
    }


def decode_array(d: Any) -> np.ndarray:
    """A protocol Array as a numpy array; checks dtype, shape and byte length."""
    if not isinstance(d, dict) or not {"dtype", "shape", "data"} <= d.keys():
        raise ProtocolError("malformed", "an array is a map with dtype, shape and data")
    dt = _DTYPES.get(d["dtype"])
    if dt is None:
        raise ProtocolError("invalid_shape", f"unknown dtype {d['dtype']!r}")
    shape = tuple(int(s) for s in d["shape"])
    data = d["data"]
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError("malformed", "array data must be binary")
    n = int(np.prod(shape)) if shape else 1
    if len(data) != n * dt.itemsize:
        raise ProtocolError(
            "invalid_shape", f"{len(data)} bytes for shape {list(shape)} of {d['dtype']}"
        )
    if d["dtype"] == "bool" and any(b not in (0, 1) for b in data):
        raise ProtocolError("invalid_shape", "bool bytes must be 0 or 1")
    return np.frombuffer(bytes(data), dtype=dt).reshape(shape).copy()


def ok(payload: Any) -> bytes:
    """An encoded ``{"ok": payload}`` reply."""
    return pack({"ok": payload})


def error(code: str, message: str) -> bytes:
    """An encoded ``{"error": {code, message}}`` reply."""
    assert code in ERROR_CODES, code
    return pack({"error": {"code": code, "message": message}})


def unwrap_reply(data: bytes) -> Any:
    """The payload of a reply envelope, or :class:`RemoteError`."""
    env = unpack(data)
    if not isinstance(env, dict) or len(env) != 1:
        raise ProtocolError("malformed", "a reply is a map with exactly one key")
    if "ok" in env:
        return env["ok"]
    if "error" in env:
        e = env["error"]
        raise RemoteError(e.get("code", "internal"), e.get("message", ""))
    raise ProtocolError("malformed", f"unknown reply key {next(iter(env))!r}")


def decode_request(data: bytes) -> Dict[str, Any]:
    """A request map, checking ``protocol_version`` before anything else."""
    msg = unpack(data)
    if not isinstance(msg, dict):
        raise ProtocolError("malformed", "a request is a map")
    v = msg.get("protocol_version")
    if not isinstance(v, int):
        raise ProtocolError("malformed", "no protocol_version field")
    if v != PROTOCOL_VERSION:
        raise ProtocolError(
            "version_mismatch",
            f"protocol version mismatch: peer speaks {v}, this side speaks {PROTOCOL_VERSION}",
        )
    return msg


# Key expressions (keys.rs).
ENV_PREFIX = "ccqd/env"
ENV_ALIVE_PREFIX = "ccqd/alive/env"
POLICY_PREFIX = "ccqd/policy"
POLICY_ALIVE_PREFIX = "ccqd/alive/policy"
ENV_OPS = ("spec", "open", "reset", "step", "close", "rollout")
POLICY_OPS = ("list", "params", "act")
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")


def valid_id(server_id: str) -> bool:
    """Is this usable as a server or run id (one key chunk)?"""
    return bool(_ID.match(server_id))


def env_key(server_id: str, op: str) -> str:
    return f"{ENV_PREFIX}/{server_id}/{op}"


def env_alive_key(server_id: str) -> str:
    return f"{ENV_ALIVE_PREFIX}/{server_id}"


def policy_key(run_id: str, op: str) -> str:
    return f"{POLICY_PREFIX}/{run_id}/{op}"


def box_space(low: Sequence[float], high: Sequence[float], shape=None, dtype: str = "f32"):
    """A BoxSpace map."""
    low, high = list(map(float, low)), list(map(float, high))
    return {
        "shape": list(shape) if shape is not None else [len(low)],
        "low": low,
        "high": high,
        "dtype": dtype,
    }


def task_spec(
    name: str,
    observation_space: Dict[str, Any],
    action_space: Dict[str, Any],
    descriptor: Dict[str, Any],
    reward_offset: float,
    default_episode_len: int,
    dt: float,
    description: str = "",
) -> Dict[str, Any]:
    """A TaskSpec map (see PROTOCOL.md). ``descriptor``: kind
    (``feet_contact`` or ``body_xy``), dim, low, high, names."""
    for k in ("kind", "dim", "low", "high", "names"):
        if k not in descriptor:
            raise ValueError(f"descriptor needs {k!r}")
    if descriptor["kind"] not in ("feet_contact", "body_xy"):
        raise ValueError("descriptor kind is feet_contact or body_xy")
    return {
        "name": name,
        "description": description,
        "observation_space": observation_space,
        "action_space": action_space,
        "descriptor": {
            "kind": descriptor["kind"],
            "dim": int(descriptor["dim"]),
            "low": [float(v) for v in descriptor["low"]],
            "high": [float(v) for v in descriptor["high"]],
            "names": list(descriptor["names"]),
        },
        "reward_offset": float(reward_offset),
        "default_episode_len": int(default_episode_len),
        "dt": float(dt),
    }
