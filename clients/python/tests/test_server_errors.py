"""serve(): features checked and clipped on every reset and step, and the
user's code failing (features, env.reset, env.step, make_env) logged with
its traceback and answered with a typed error, the server serving on."""

import logging
import math
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from ccqd_client import EnvClient, RemoteError, open_session, serve
from conftest import free_port

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import serve_pendulum as pendulum  # noqa: E402

HERE = Path(__file__).resolve().parent


class Faulty(gym.Wrapper):
    """Pendulum whose reset/step raise while the test says so."""

    fail_reset = False
    fail_step = False

    def reset(self, **kw):
        if Faulty.fail_reset:
            raise RuntimeError("the simulator could not reset")
        return self.env.reset(**kw)

    def step(self, action):
        if Faulty.fail_step:
            raise FloatingPointError("the simulator blew up")
        return self.env.step(action)


@pytest.fixture
def served():
    """Serves Pendulum with ``features`` set per test: ``(client, state, envs, endpoint)``."""
    Faulty.fail_reset = Faulty.fail_step = False
    envs, state = [], {"features": pendulum.features, "make_fails": False}

    def make_env():
        if state["make_fails"]:
            raise OSError("no licence for this simulator")
        envs.append(Faulty(pendulum.make_env()))
        return envs[-1]

    def features(env, obs, info):
        return state["features"](env, obs, info)

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = serve(make_env, pendulum.spec(), features, server_id="py-faults", listen=[endpoint], max_envs=16)
    session = open_session(connect=[endpoint])
    client = EnvClient(session, "py-faults", timeout=10.0)
    yield client, state, envs, endpoint
    session.close()
    server.close()
    server.zenoh.close()


def still_serves(client, n=2):
    sid = client.open("pendulum", n, seed=1)["session_id"]
    obs, feats = client.reset(sid)
    r = client.step(sid, np.zeros((n, 1)))
    client.close(sid)
    assert r["active"].all() and np.isfinite(r["features"]).all()
    np.testing.assert_allclose(feats[:, 0], obs[:, 0])


def test_features_are_clipped_to_the_descriptor_bounds_at_reset_and_step(served):
    client, state, _, _ = served
    state["features"] = lambda env, obs, info: [5.0, -100.0]
    sid = client.open("pendulum", 3, seed=0)["session_id"]
    _, feats = client.reset(sid)
    np.testing.assert_array_equal(feats, [[1.0, -8.0]] * 3)
    state["features"] = lambda env, obs, info: [-3.0, 1e39]  # beyond f32, still finite
    client.step(sid, np.zeros((3, 1)))
    r = client.step(sid, np.zeros((3, 1)))
    np.testing.assert_array_equal(r["features"], [[-1.0, 8.0]] * 3)
    state["features"] = lambda env, obs, info: [0.25, -7.5]  # within bounds: unchanged
    client.step(sid, np.zeros((3, 1)))
    np.testing.assert_array_equal(client.step(sid, np.zeros((3, 1)))["features"], [[0.25, -7.5]] * 3)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_feature_at_reset_is_an_internal_error_naming_feature_env_and_value(served, bad, caplog):
    client, state, envs, _ = served
    state["features"] = lambda env, obs, info: [obs[0], bad if env is envs[1] else obs[2]]
    sid = client.open("pendulum", 3)["session_id"]
    with caplog.at_level(logging.ERROR, logger="ccqd_client.server"):
        with pytest.raises(RemoteError) as e:
            client.reset(sid)
    assert e.value.code == "internal"
    m = e.value.message
    assert f"features() returned {bad} for feature 'theta_dot' of env 1" in m, m
    assert "features() must return finite values" in m
    assert any(r.name == "ccqd_client.server" and "theta_dot" in r.getMessage() for r in caplog.records)
    # The session needs a reset; once features are finite again it works.
    with pytest.raises(RemoteError) as e:
        client.step(sid, np.zeros((3, 1)))
    assert e.value.code == "bad_state"
    state["features"] = pendulum.features
    client.reset(sid)
    assert client.step(sid, np.zeros((3, 1)))["active"].all()
    still_serves(client)


def test_a_non_finite_feature_at_step_is_an_internal_error_and_the_session_needs_a_reset(served):
    client, state, envs, _ = served
    sid = client.open("pendulum", 2)["session_id"]
    client.reset(sid)
    client.step(sid, np.zeros((2, 1)))
    state["features"] = lambda env, obs, info: [math.nan if env is envs[0] else obs[0], obs[2]]
    with pytest.raises(RemoteError) as e:
        client.step(sid, np.zeros((2, 1)))
    assert e.value.code == "internal"
    assert "features() returned nan for feature 'cos_theta' of env 0" in e.value.message
    with pytest.raises(RemoteError) as e:
        client.step(sid, np.zeros((2, 1)))
    assert e.value.code == "bad_state" and "the last reset or step failed" in e.value.message
    state["features"] = pendulum.features
    client.reset(sid)
    assert client.step(sid, np.zeros((2, 1)))["active"].all()


def test_features_returning_the_wrong_count_is_an_internal_error(served):
    client, state, _, _ = served
    state["features"] = lambda env, obs, info: [obs[0]]
    sid = client.open("pendulum", 1)["session_id"]
    with pytest.raises(RemoteError) as e:
        client.reset(sid)
    assert e.value.code == "internal"
    assert "features() returned 1 values for env 0; the descriptor has 2 ('cos_theta', 'theta_dot')" in e.value.message


def user_features_with_a_bug(env, obs, info):
    named = {"cos_theta": obs[0]}
    return [named["cos_theta"], named["missing"]]


def test_a_raising_features_function_is_logged_with_its_traceback_and_answered(served, caplog):
    client, state, _, _ = served
    state["features"] = user_features_with_a_bug
    sid = client.open("pendulum", 2)["session_id"]
    start = time.monotonic()
    with caplog.at_level(logging.ERROR, logger="ccqd_client.server"):
        with pytest.raises(RemoteError) as e:
            client.reset(sid)
    # The logged traceback (kept by caplog) reaches the zenoh callback's
    # frame; the reply still comes at once, not at the client's timeout.
    assert time.monotonic() - start < 3.0
    assert e.value.code == "internal"
    assert e.value.message == "features() for env 0 raised KeyError: 'missing'"
    [rec] = [r for r in caplog.records if r.name == "ccqd_client.server"]
    assert rec.levelno == logging.ERROR and rec.exc_info is not None
    text = logging.Formatter().format(rec)
    assert "user_features_with_a_bug" in text and "KeyError: 'missing'" in text, text
    # A user bug is an error reply, never an unstable env: the step is refused too.
    with pytest.raises(RemoteError) as e:
        client.step(sid, np.zeros((2, 1)))
    assert e.value.code == "bad_state"
    state["features"] = pendulum.features
    still_serves(client)


def test_env_reset_and_make_env_raising_are_logged_internal_errors(served, caplog):
    client, state, _, _ = served
    sid = client.open("pendulum", 2)["session_id"]
    Faulty.fail_reset = True
    with caplog.at_level(logging.ERROR, logger="ccqd_client.server"):
        with pytest.raises(RemoteError) as e:
            client.reset(sid)
        assert e.value.code == "internal"
        assert e.value.message == "env.reset() of env 0 raised RuntimeError: the simulator could not reset"
        Faulty.fail_reset = False
        state["make_fails"] = True
        with pytest.raises(RemoteError) as e:
            client.open("pendulum", 2)
        assert e.value.code == "internal"
        assert e.value.message == "make_env() raised OSError: no licence for this simulator"
    texts = [logging.Formatter().format(r) for r in caplog.records if r.name == "ccqd_client.server"]
    assert len(texts) == 2
    assert "in reset" in texts[0] and "RuntimeError: the simulator could not reset" in texts[0]
    assert "in make_env" in texts[1] and "OSError: no licence" in texts[1]
    state["make_fails"] = False
    assert client.info()["live_envs"] == 2, "the failed open reserved nothing"
    still_serves(client)


def test_env_step_raising_ends_that_env_as_unstable_and_is_logged(served, caplog):
    client, _, envs, _ = served
    sid = client.open("pendulum", 2)["session_id"]
    client.reset(sid)
    Faulty.fail_step = True
    with caplog.at_level(logging.WARNING, logger="ccqd_client.server"):
        r = client.step(sid, np.ones((2, 1)))
    Faulty.fail_step = False
    assert r["unstable"].all() and r["terminated"].all() and (r["rewards"] == 0).all()
    recs = [r for r in caplog.records if r.name == "ccqd_client.server"]
    assert len(recs) == 2 and all(x.levelno == logging.WARNING and x.exc_info for x in recs)
    assert "FloatingPointError: the simulator blew up" in logging.Formatter().format(recs[0])
    assert "env.step() of env 0 raised" in recs[0].getMessage()
    client.close(sid)
    still_serves(client)


def test_with_no_logging_configured_the_traceback_reaches_stderr():
    """A user who configured no logging still sees why (logging's last-resort
    handler), and the client gets its error reply."""
    port = free_port()
    script = textwrap.dedent(
        f"""
        import sys
        sys.path[:0] = [{str(HERE.parent)!r}, {str(HERE.parent / "examples")!r}]
        import serve_pendulum as pendulum
        from ccqd_client import EnvClient, RemoteError, open_session, serve

        def my_features(env, obs, info):
            raise ValueError("a bug in my features")

        ep = "tcp/127.0.0.1:{port}"
        server = serve(pendulum.make_env, pendulum.spec(), my_features, server_id="py-stderr", listen=[ep])
        client = EnvClient(open_session(connect=[ep]), "py-stderr", timeout=10.0)
        sid = client.open("pendulum", 1)["session_id"]
        try:
            client.reset(sid)
        except RemoteError as e:
            print("reply:", e.code, e.message)
        print("served:", client.info()["server_id"])
        server.close()
        """
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "reply: internal features() for env 0 raised ValueError: a bug in my features" in r.stdout
    assert "served: py-stderr" in r.stdout
    assert "Traceback" in r.stderr and "in my_features" in r.stderr, r.stderr
    assert "ValueError: a bug in my features" in r.stderr


def test_serve_refuses_a_bad_hand_written_descriptor():
    spec = pendulum.spec()
    spec["descriptor"] = dict(spec["descriptor"], high=[1.0, -9.0])
    with pytest.raises(ValueError, match="'theta_dot': bounds \\[-8.0, -9.0\\] must be finite with low < high"):
        serve(pendulum.make_env, spec, pendulum.features, server_id="py-bad", listen=[f"tcp/127.0.0.1:{free_port()}"])


def test_servers_reply_on_their_own_keys_so_discovery_sees_every_one():
    """PROTOCOL.md, Discovery: a server replies on ccqd/env/<id>/<op>, never
    on the query's wildcard key, so even zenoh's default consolidation (one
    reply per key) keeps one reply per server."""
    from ccqd_client import discover, protocol as p

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    first = serve(pendulum.make_env, pendulum.spec(), pendulum.features, server_id="py-one", listen=[endpoint])
    second = serve(pendulum.make_env, pendulum.spec(), pendulum.features, server_id="py-two", connect=[endpoint], listen=[])
    session = open_session(connect=[endpoint])
    try:
        keys = []
        for _ in range(50):  # the second server joins through the first: bounded wait
            req = p.pack({"protocol_version": p.PROTOCOL_VERSION})
            keys = sorted(str(r.ok.key_expr) for r in session.get("ccqd/env/*/spec", payload=req, timeout=2.0) if r.ok)
            if len(keys) == 2:
                break
            time.sleep(0.1)
        assert keys == ["ccqd/env/py-one/spec", "ccqd/env/py-two/spec"]
        assert [i["server_id"] for i in discover(session)] == ["py-one", "py-two"]
    finally:
        session.close()
        for s in (first, second):
            s.close()
            s.zenoh.close()



def test_the_one_line_env_client_keeps_its_session_alive(served):
    """``EnvClient(open_session(...), server_id)`` needs no other reference to
    the session (zenoh closes a session nothing refers to)."""
    import gc

    endpoint = served[3]
    client = EnvClient(open_session(connect=[endpoint]), "py-faults", timeout=5.0)
    gc.collect()
    assert client.info()["server_id"] == "py-faults"
    assert EnvClient(open_session(connect=[endpoint]), "py-faults", timeout=5.0).info()["max_envs"] == 16


def test_bad_open_and_reset_values_are_invalid_value_not_internal(served, caplog):
    from ccqd_client import protocol as p

    client, _, _, _ = served

    def call(op, **msg):
        return p.unwrap_reply(client.call_raw(op, p.pack({"protocol_version": p.PROTOCOL_VERSION, **msg})))

    sid = client.open("pendulum", 2)["session_id"]
    with caplog.at_level(logging.WARNING, logger="ccqd_client.server"):
        for op, msg, says in [
            ("open", {"task": "pendulum", "num_envs": 1, "episode_len": "long"}, "episode_len 'long'"),
            ("open", {"task": "pendulum", "num_envs": 1, "episode_len": 0}, "episode_len 0"),
            ("open", {"task": "pendulum", "num_envs": 1, "seed": -3}, "seed -3"),
            ("reset", {"session_id": sid, "seeds": [1, "two"]}, "seeds must list 2 unsigned integers"),
            ("reset", {"session_id": sid, "seeds": [1]}, "seeds must list 2 unsigned integers"),
        ]:
            with pytest.raises(RemoteError) as e:
                call(op, **msg)
            assert e.value.code == "invalid_value" and says in e.value.message, (msg, e.value)
    assert not [r for r in caplog.records if r.name == "ccqd_client.server"], "a client's mistake is no server error"
    assert client.open("pendulum", 1, episode_len=7)["episode_len"] == 7
    assert client.open("pendulum", 1)["episode_len"] == 200
    assert client.info()["live_envs"] == 4
