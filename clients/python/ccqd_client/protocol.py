"""Protocol v1 of ``schemas/PROTOCOL.md``: MessagePack with named fields,
arrays as ``{dtype, shape, data}``, reply envelopes, error codes and keys.

Messages are plain dicts with the documented field names; this module
encodes and checks them, and nothing here does I/O.
"""

from __future__ import annotations

import hashlib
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


class RequestTooLarge(ValueError):
    """A request refused before sending: its encoded size is over the limit
    the server advertised (ServerInfo ``max_request_bytes``). The server
    would answer ``too_large``, or, far enough over the limit, drop it in
    the transport and leave the client to time out; ``code`` is
    ``"too_large"`` as a :class:`RemoteError`'s would be."""

    code = "too_large"

    def __init__(self, key: str, request_bytes: int, limit: int):
        super().__init__(
            f"request to {key} is {request_bytes} bytes, over the server's limit of {limit} bytes "
            "(its max_request_bytes): not sent. Send fewer envs or policies per request (a smaller "
            "num_envs, or the rollout's batch in parts), or raise the server's limit "
            "(ccqd-envserver --max-request-bytes, serve(..., max_request_bytes=N))"
        )
        self.key = key
        self.request_bytes = request_bytes
        self.limit = limit
        self.message = str(self)


def pack(msg: Any) -> bytes:
    """Any message as MessagePack (dicts become maps with named fields)."""
    return msgpack.packb(msg, use_bin_type=True)


def task_spec_hash(spec: Dict[str, Any]) -> str:
    """PROTOCOL.md's task spec hash: the lowercase hex SHA-256 of the
    TaskSpec encoded as messages are (fields in the documented order, as
    :func:`task_spec` builds them; floats as float 64). Archives record the
    hash of the spec their elites were scored on (``task_spec_hash``)."""
    order = ("name", "description", "observation_space", "action_space", "descriptor",
             "reward_offset", "default_episode_len", "dt")
    box = ("shape", "low", "high", "dtype")
    desc = ("kind", "dim", "low", "high", "names")
    if set(spec) != set(order):
        raise ValueError(f"a TaskSpec has the fields {', '.join(order)}")
    m = {k: spec[k] for k in order}
    for k in ("observation_space", "action_space"):
        m[k] = {f: m[k][f] for f in box}
        m[k]["low"] = [float(v) for v in m[k]["low"]]
        m[k]["high"] = [float(v) for v in m[k]["high"]]
    m["descriptor"] = {f: m["descriptor"][f] for f in desc}
    m["descriptor"]["low"] = [float(v) for v in m["descriptor"]["low"]]
    m["descriptor"]["high"] = [float(v) for v in m["descriptor"]["high"]]
    m["reward_offset"], m["dt"] = float(m["reward_offset"]), float(m["dt"])
    return hashlib.sha256(pack(m)).hexdigest()


def unpack(data: bytes) -> Any:
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as e:  # msgpack raises several types
        raise ProtocolError("malformed", f"not MessagePack: {e}") from e


def numpy_dtype(name: str) -> np.dtype:
    """The numpy dtype of a protocol dtype name (``"f32"``, ``"u8"``, ...)."""
    if name not in _DTYPES:
        raise ProtocolError("invalid_shape", f"unknown dtype {name!r}")
    return _DTYPES[name]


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


# Key expressions (schemas/src/wire/keys.rs).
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
    low, high = list(map(float, np.ravel(low))), list(map(float, np.ravel(high)))
    return {
        "shape": [int(d) for d in shape] if shape is not None else [len(low)],
        "low": low,
        "high": high,
        "dtype": dtype,
    }


def image_space(shape: Sequence[int]) -> Dict[str, Any]:
    """An observation space of ``u8`` images (e.g. ``[4, 84, 84]`` stacked
    grayscale frames), each element in ``[0, 255]``."""
    n = int(np.prod(shape))
    return box_space([0.0] * n, [255.0] * n, shape=shape, dtype="u8")


def discrete_space(n: int) -> Dict[str, Any]:
    """An action space of ``n`` discrete actions: shape ``[1]``, bounds
    ``[0, n - 1]``, dtype ``i64``; actions travel as ``[envs, 1]`` i64 arrays."""
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"a discrete space needs at least 1 action, not {n!r}")
    return box_space([0.0], [float(n - 1)], dtype="i64")


#: The dtypes a space's arrays may travel in, per role.
OBSERVATION_DTYPES = ("f32", "u8")
ACTION_DTYPES = ("f32", "i64")


def check_space(space: Any, role: str) -> Dict[str, Any]:
    """Checks a BoxSpace map as the ``role`` ("observation" or "action")
    space of a task; raises ``ValueError`` saying what is wrong.

    Observations are ``f32`` vectors or ``u8`` images (bounds within
    ``[0, 255]``); actions are ``f32`` (continuous, clipped to the bounds)
    or ``i64`` (discrete: shape ``[1]``, low ``[0]``, high ``[n - 1]``)."""
    if not isinstance(space, dict) or not {"shape", "low", "high", "dtype"} <= set(space):
        raise ValueError(f"the {role} space must be a map with shape, low, high and dtype")
    allowed = OBSERVATION_DTYPES if role == "observation" else ACTION_DTYPES
    dtype = space["dtype"]
    if dtype not in allowed:
        raise ValueError(
            f"the {role} space's dtype {dtype!r} is not one of {', '.join(allowed)} "
            "(the optimizer's networks are f32: give f32 bounds and values)"
        )
    shape = space["shape"]
    if isinstance(shape, tuple):
        shape = list(shape)
    if not isinstance(shape, list) or not shape or not all(is_uint(d) and d > 0 for d in shape):
        raise ValueError(f"the {role} space's shape {shape!r} must list positive integers")
    n = int(np.prod(shape))
    low = np.asarray(space["low"], dtype=np.float64)
    high = np.asarray(space["high"], dtype=np.float64)
    if low.shape != (n,) or high.shape != (n,):
        raise ValueError(
            f"the {role} space's low and high must have {n} values (shape {shape}), not {low.size} and {high.size}"
        )
    if np.any(np.isnan(low)) or np.any(np.isnan(high)) or np.any(low > high):
        raise ValueError(f"the {role} space's bounds must be numbers with low <= high")
    if dtype == "u8" and (np.any(low < 0) or np.any(high > 255)):
        raise ValueError(f"the {role} space is u8: its bounds must lie in [0, 255]")
    if dtype == "i64":
        k = high[0] + 1 if n == 1 else 0
        if shape != [1] or low[0] != 0 or not (np.isfinite(k) and k == int(k) and k >= 1):
            raise ValueError(
                f"a discrete {role} space has shape [1], low [0] and high [n - 1] (n actions; see discrete_space)"
            )
    return space


def is_uint(v) -> bool:
    """An unsigned integer (not a bool)."""
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


#: Descriptor kinds (DescriptorSpec ``kind``) and how the optimizer makes an
#: episode's descriptor of the per-step features a server returns (each
#: step's features are read from the state before the step and clipped to
#: the descriptor's ``[low, high]`` by the server).
DESCRIPTOR_KINDS = {
    "feet_contact": "one 0/1 value per foot (touching the floor); episode descriptor = mean over the valid steps",
    "body_xy": "a body's xy position; episode descriptor = value at the last valid step",
    "mean": "named features of any kind; episode descriptor = their mean over the valid steps",
    "last": "named features; episode descriptor = their value at the last valid step",
    "max": "named features; episode descriptor = their maximum over the valid steps",
    "min": "named features; episode descriptor = their minimum over the valid steps",
}


def descriptor_spec(
    kind: str, low: Sequence[float], high: Sequence[float], names: Sequence[str], dim: Optional[int] = None
) -> Dict[str, Any]:
    """A checked DescriptorSpec map; raises ``ValueError`` saying what is wrong.

    ``kind`` is one of :data:`DESCRIPTOR_KINDS`:

    * ``"feet_contact"``: one 0/1 value per foot; the episode descriptor is
      the mean over the episode's valid steps (as ``"mean"``);
    * ``"body_xy"``: a body's xy; the episode descriptor is the value at
      the last valid step (as ``"last"``);
    * ``"mean"``, ``"last"``, ``"max"``, ``"min"``: any named per-step
      features; the episode descriptor is their mean, value at the last
      valid step, maximum or minimum over the valid steps.

    ``low``/``high``: finite bounds per dimension with ``low < high``; every
    step's features are clipped to them. ``names``: one string per
    dimension. ``dim`` (default ``len(low)``) must be at least 1 and agree
    with the lengths.
    """
    if kind not in DESCRIPTOR_KINDS:
        raise ValueError(f"descriptor kind {kind!r} is not one of {', '.join(DESCRIPTOR_KINDS)}")
    try:
        low = [float(v) for v in low]
        high = [float(v) for v in high]
    except (TypeError, ValueError) as e:
        raise ValueError(f"descriptor low and high must be sequences of numbers: {e}") from None
    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise ValueError("descriptor names must be a list of strings, one per dimension")
    names = list(names)
    if dim is None:
        dim = len(low)
    if isinstance(dim, bool) or int(dim) != dim:
        raise ValueError(f"descriptor dim must be an integer, not {dim!r}")
    dim = int(dim)
    if dim < 1:
        raise ValueError(f"descriptor dim must be at least 1, not {dim}")
    if len(low) != dim or len(high) != dim or len(names) != dim:
        raise ValueError(
            f"descriptor dim {dim} but {len(low)} low, {len(high)} high and {len(names)} names"
        )
    for n, lo, hi in zip(names, low, high):
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ValueError(f"descriptor {n!r}: bounds [{lo}, {hi}] must be finite with low < high")
    return {"kind": kind, "dim": dim, "low": low, "high": high, "names": names}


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
    """A TaskSpec map (see PROTOCOL.md), checked.

    ``observation_space``, ``action_space``: BoxSpace maps
    (:func:`box_space`, :func:`image_space`, :func:`discrete_space`; see
    :func:`check_space` for what each may be).
    ``descriptor``: a map with ``kind``, ``low``, ``high``, ``names`` and
    optionally ``dim`` (see :func:`descriptor_spec` for the kinds: per-step
    features averaged (``feet_contact``, ``mean``), taken at the last valid
    step (``body_xy``, ``last``), or their ``max`` / ``min``).
    ``reward_offset``: per step, so that ``fitness + reward_offset *
    episode_len >= 0`` for every episode. ``default_episode_len``: the
    episode length runs use unless they set one. ``dt``: simulated seconds
    per step. Raises ``ValueError`` naming the bad field.
    """
    if not isinstance(descriptor, dict):
        raise ValueError("descriptor must be a map with kind, low, high and names")
    for k in ("kind", "low", "high", "names"):
        if k not in descriptor:
            raise ValueError(f"descriptor needs {k!r}")
    unknown = set(descriptor) - {"kind", "dim", "low", "high", "names"}
    if unknown:
        raise ValueError(f"descriptor has unknown fields {sorted(unknown)} (kind, dim, low, high, names)")
    desc = descriptor_spec(
        descriptor["kind"], descriptor["low"], descriptor["high"], descriptor["names"], descriptor.get("dim")
    )
    if not isinstance(name, str) or not name:
        raise ValueError(f"task name must be a non-empty string, not {name!r}")
    check_space(observation_space, "observation")
    check_space(action_space, "action")
    reward_offset = float(reward_offset)
    if not np.isfinite(reward_offset):
        raise ValueError(f"reward_offset {reward_offset} must be finite")
    if isinstance(default_episode_len, bool) or int(default_episode_len) != default_episode_len or default_episode_len < 1:
        raise ValueError(f"default_episode_len {default_episode_len!r} must be an integer >= 1")
    dt = float(dt)
    if not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt {dt} must be finite and > 0")
    return {
        "name": name,
        "description": description,
        "observation_space": observation_space,
        "action_space": action_space,
        "descriptor": desc,
        "reward_offset": reward_offset,
        "default_episode_len": int(default_episode_len),
        "dt": dt,
    }
