"""A simulator served from Python, optimized by the Rust optimizer."""

import sys
from pathlib import Path

import numpy as np
import pytest

from ccqd_client import EnvClient, RemoteError, open_session, serve
from conftest import SMALL, ccqd, free_port

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import serve_gymnasium_hopper as hopper  # noqa: E402


@pytest.fixture
def python_server():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = serve(hopper.make_env, hopper.spec(episode_len=100), hopper.foot_contact, server_id="py-hopper-test", listen=[endpoint], max_envs=64)
    yield endpoint, server
    server.close()
    server.zenoh.close()


def test_the_rust_optimizer_trains_against_a_python_served_gymnasium_env(python_server, tmp_path):
    endpoint, _ = python_server
    out = tmp_path / "run"
    r = ccqd(
        "run", "--task", "gym_hopper", "--algo", "me", "--budget", "6000", "--seed", "1",
        "--out", out, "--env-server", endpoint, "--set", "episode_len=100", *SMALL,
    )
    assert r.returncode == 0, r.stderr
    rows = (out / "metrics.csv").read_text().splitlines()[1:]
    assert len(rows) >= 3, rows
    qd = [float(l.split(",")[3]) for l in rows]
    assert qd[-1] > qd[0], qd
    assert (out / "archive.msgpack").exists()


def test_asked_for_server_side_rollouts_the_optimizer_steps_a_python_server_instead(python_server, tmp_path):
    endpoint, _ = python_server
    args = ["run", "--task", "gym_hopper", "--algo", "me", "--budget", "2000", "--seed", "2",
            "--env-server", endpoint, "--set", "episode_len=100", *SMALL]
    stepped = ccqd(*args, "--out", tmp_path / "stepped")
    asked = ccqd(*args, "--out", tmp_path / "asked", "--server-rollouts")
    assert stepped.returncode == 0 and asked.returncode == 0, asked.stderr
    # The server answers `unsupported`; the run goes on step by step, unchanged.
    assert (tmp_path / "asked" / "archive.msgpack").read_bytes() == (tmp_path / "stepped" / "archive.msgpack").read_bytes()
    session = open_session(connect=[endpoint])
    c = EnvClient(session, "py-hopper-test", timeout=5.0)
    with pytest.raises(RemoteError) as e:
        c.rollout("gym_hopper", [11, 3], np.zeros((1, 36)), [1])
    assert e.value.code == "unsupported"
    session.close()


def test_the_python_server_answers_bad_input_with_typed_errors(python_server):
    endpoint, server = python_server
    session = open_session(connect=[endpoint])
    c = EnvClient(session, "py-hopper-test", timeout=5.0)
    info = c.info()
    assert info["tasks"][0]["name"] == "gym_hopper"
    for bad, code in [
        (lambda: c.open("nope", 1), "unknown_task"),
        (lambda: c.open("gym_hopper", 10_000), "too_many_envs"),
        (lambda: c.step(999, np.zeros((1, 3))), "unknown_session"),
    ]:
        with pytest.raises(RemoteError) as e:
            bad()
        assert e.value.code == code
    s = c.open("gym_hopper", 2, seed=3)["session_id"]
    with pytest.raises(RemoteError) as e:
        c.step(s, np.zeros((2, 3)))
    assert e.value.code == "bad_state"
    obs, feats = c.reset(s, seeds=[1, 2])
    assert obs.shape == (2, 11) and feats.shape == (2, 1)
    with pytest.raises(RemoteError) as e:
        c.step(s, np.zeros((2, 2)))
    assert e.value.code == "invalid_shape"
    with pytest.raises(RemoteError) as e:
        c.step(s, np.array([[np.inf, 0, 0], [0, 0, 0]]))
    assert e.value.code == "invalid_value"
    from ccqd_client import protocol as p

    with pytest.raises(RemoteError) as e:
        p.unwrap_reply(c.call_raw("step", b"\xc1 not msgpack"))
    assert e.value.code == "malformed"
    with pytest.raises(RemoteError) as e:
        p.unwrap_reply(c.call_raw("step", p.pack({"protocol_version": 9})))
    assert e.value.code == "version_mismatch"
    r = c.step(s, np.zeros((2, 3)))
    assert r["active"].all(), "the session survived the bad requests"
    c.close(s)
    session.close()
