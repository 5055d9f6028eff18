"""The golden files of schemas/golden/ decode to their documented values."""

import json

import numpy as np
import pytest

from ccqd_client import protocol as p
from conftest import GOLDEN

NAMES = sorted(f.stem for f in GOLDEN.glob("*.msgpack"))


def _from_json(v):
    """The JSON twin's value with ``"bin:<hex>"`` strings as bytes."""
    if isinstance(v, str) and v.startswith("bin:"):
        return bytes.fromhex(v[4:])
    if v in ("inf", "-inf", "nan"):
        return float(v)  # the twin writes non-finite floats as strings
    if isinstance(v, list):
        return [_from_json(x) for x in v]
    if isinstance(v, dict):
        return {k: _from_json(x) for k, x in v.items()}
    return v


def test_every_golden_file_is_checked():
    assert len(NAMES) >= 17, NAMES
    assert {"step_reply", "act_request", "list_reply", "error_reply"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_golden_file_decodes_to_its_json_twin(name):
    msg = p.unpack((GOLDEN / f"{name}.msgpack").read_bytes())
    twin = json.loads((GOLDEN / f"{name}.json").read_text())
    assert msg == _from_json(twin)


def test_replies_unwrap_and_arrays_decode():
    step = p.unwrap_reply((GOLDEN / "step_reply.msgpack").read_bytes())
    obs = p.decode_array(step["observations"])
    rewards = p.decode_array(step["rewards"])
    assert obs.dtype == np.float32 and obs.ndim == 2
    assert rewards.dtype == np.float64 and rewards.shape == (obs.shape[0],)
    assert p.decode_array(step["terminated"]).dtype == np.bool_
    params = p.unwrap_reply((GOLDEN / "params_reply.msgpack").read_bytes())
    np.testing.assert_array_equal(
        p.decode_array(params["params"]), np.array([0.5, -0.5, 0.25, 1.0, 0.0, 0.1, 1.0, -1.0, 0.0], np.float32)
    )
    act = p.unpack((GOLDEN / "act_request.msgpack").read_bytes())
    assert act["elite"] == {"nearest": [pytest.approx(0.3)]}
    with pytest.raises(p.RemoteError) as e:
        p.unwrap_reply((GOLDEN / "error_reply.msgpack").read_bytes())
    assert e.value.code in p.ERROR_CODES


def test_requests_encode_like_the_golden_files():
    # Requests without floats re-encode byte for byte (same field order).
    for name in ("spec_request", "reset_request", "close_request", "list_request", "params_request"):
        raw = (GOLDEN / f"{name}.msgpack").read_bytes()
        assert p.pack(p.unpack(raw)) == raw, name


def test_bad_arrays_are_protocol_errors():
    with pytest.raises(p.ProtocolError) as e:
        p.decode_array({"dtype": "f32", "shape": [2, 2], "data": b"\0" * 12})
    assert e.value.code == "invalid_shape"
    with pytest.raises(p.ProtocolError):
        p.decode_array({"dtype": "bool", "shape": [1], "data": b"\x02"})
    with pytest.raises(p.ProtocolError) as e:
        p.decode_request(p.pack({"protocol_version": 2}))
    assert e.value.code == "version_mismatch"
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    np.testing.assert_array_equal(p.decode_array(p.encode_array(a)), a)
