"""Request size limits: a server advertises its ``max_request_bytes`` in
its ServerInfo, and the env client refuses a larger request before sending
it (RequestTooLarge, naming both sizes and what to do), instead of meeting
``too_large`` or, far over the limit, ccqd-envserver's transport dropping
the message and a timeout. Servers that advertise no limit get every
request, as before the field existed."""

import sys
from pathlib import Path

import numpy as np
import pytest

from ccqd_client import EnvClient, RemoteError, RemoteVectorEnv, RequestTooLarge, open_session, serve
from ccqd_client import protocol as p
from conftest import binary, free_port, wait_for

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import serve_pendulum as pendulum  # noqa: E402

LIMIT = 300  # bytes: a step of 2 pendulum envs fits, one of 64 (256 bytes of actions alone) does not


@pytest.fixture
def limited():
    """Pendulum served with a small request limit; every op the server was
    asked is recorded: ``(server, handled ops, endpoint)``."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = serve(pendulum.make_env, pendulum.spec(), pendulum.features, server_id="py-limited",
                   listen=[endpoint], max_envs=256, max_request_bytes=LIMIT)
    handled, handle = [], server.handle

    def recording(op, payload):
        handled.append(op)
        return handle(op, payload)

    server.handle = recording
    yield server, handled, endpoint
    server.close()
    server.zenoh.close()


@pytest.fixture
def client(limited):
    session = open_session(connect=[limited[2]])
    yield EnvClient(session, "py-limited", timeout=10.0)
    session.close()


def step_bytes(session_id, n):
    """The encoded size of a step request of ``n`` pendulum envs, as sent."""
    msg = {"protocol_version": p.PROTOCOL_VERSION, "session_id": session_id,
           "actions": p.encode_array(np.zeros((n, 1)), "f32")}
    return len(p.pack(msg))


def test_the_python_server_advertises_its_request_limit(limited, client):
    assert client.info()["max_request_bytes"] == LIMIT
    assert client.request_limit == LIMIT
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    default = serve(pendulum.make_env, pendulum.spec(), pendulum.features, server_id="py-default", listen=[endpoint])
    try:
        c = EnvClient(open_session(connect=[endpoint]), "py-default", timeout=10.0)
        assert c.info()["max_request_bytes"] == 64 << 20
    finally:
        default.close()
        default.zenoh.close()


def test_a_request_over_the_advertised_limit_is_refused_unsent_naming_both_sizes(limited, client):
    _, handled, _ = limited
    sid = client.open("pendulum", 64, seed=1)["session_id"]  # the limit, asked first
    assert handled[:2] == ["spec", "open"]
    client.reset(sid)
    size = step_bytes(sid, 64)
    assert size > LIMIT
    before = len(handled)
    with pytest.raises(RequestTooLarge) as e:
        client.step(sid, np.zeros((64, 1)))
    assert (e.value.request_bytes, e.value.limit, e.value.code) == (size, LIMIT, "too_large")
    m = str(e.value)
    assert f"is {size} bytes" in m and f"limit of {LIMIT} bytes" in m and "ccqd/env/py-limited/step" in m, m
    assert "fewer envs" in m and "--max-request-bytes" in m and "max_request_bytes=N" in m, m
    # Reset seeds and rollout parameters are checked too; a vector env steps through the same check.
    with pytest.raises(RequestTooLarge):
        client.reset(sid, seeds=[2**63] * 64)
    with pytest.raises(RequestTooLarge):
        client.rollout("pendulum", [3, 1], np.zeros((32, 4)), seeds=list(range(32)))
    envs = RemoteVectorEnv(client, "pendulum", num_envs=64, seed=0)
    envs.reset(seed=1)
    with pytest.raises(RequestTooLarge):
        envs.step(np.zeros((64, 1), np.float32))
    assert "step" not in handled[before:] and "rollout" not in handled[before:], "refused requests are not sent"
    # Small enough requests still go, on the same client and server.
    small = client.open("pendulum", 2)["session_id"]
    client.reset(small, seeds=[1, 2])
    assert client.step(small, np.zeros((2, 1)))["active"].all()
    with pytest.raises(RemoteError) as remote:
        client.rollout("pendulum", [3, 1], np.zeros((1, 4)), seeds=[1])
    assert remote.value.code == "unsupported", "a rollout that fits reaches the server"
    envs.close()


def test_the_client_counts_the_bytes_the_server_counts(limited):
    """At the limit a request goes and is answered; one byte over, it is
    refused unsent, where the server (sent it raw) answers ``too_large``."""
    server, _, endpoint = limited
    session = open_session(connect=[endpoint])
    try:
        sid = EnvClient(session, "py-limited").open("pendulum", 16)["session_id"]
        size = step_bytes(sid, 16)
        server.max_request_bytes = size
        at = EnvClient(session, "py-limited")
        at.reset(sid)
        assert at.step(sid, np.zeros((16, 1)))["active"].all()
        server.max_request_bytes = size - 1
        over = EnvClient(session, "py-limited")
        with pytest.raises(RequestTooLarge) as e:
            over.step(sid, np.zeros((16, 1)))
        assert (e.value.request_bytes, e.value.limit) == (size, size - 1)
        raw = p.pack({"protocol_version": p.PROTOCOL_VERSION, "session_id": sid,
                      "actions": p.encode_array(np.zeros((16, 1)), "f32")})
        assert len(raw) == size
        with pytest.raises(RemoteError) as e:
            p.unwrap_reply(over.call_raw("step", raw))
        assert e.value.code == "too_large" and f"request of {size} bytes" in e.value.message
        # The limit is the one the client last heard: info() refreshes it.
        server.max_request_bytes = size
        assert over.info()["max_request_bytes"] == size
        assert over.step(sid, np.zeros((16, 1)))["active"].all()
    finally:
        session.close()


def test_a_server_advertising_no_limit_gets_every_request(limited, client):
    """A server written before ``max_request_bytes``: the client sends
    everything, and the server's own ``too_large`` comes back, as before."""
    server, handled, _ = limited
    spec = server._spec
    server._spec = lambda req: {k: v for k, v in spec(req).items() if k != "max_request_bytes"}
    assert "max_request_bytes" not in client.info() and client.request_limit is None
    sid = client.open("pendulum", 64)["session_id"]
    client.reset(sid)
    with pytest.raises(RemoteError) as e:
        client.step(sid, np.zeros((64, 1)))
    assert e.value.code == "too_large" and handled[-1] == "step"


@pytest.mark.parametrize("bad", ["1e6", -1, 2.5, True])
def test_a_bad_advertised_limit_is_a_malformed_server_info(limited, client, bad):
    server, _, _ = limited
    spec = server._spec
    server._spec = lambda req: dict(spec(req), max_request_bytes=bad)
    with pytest.raises(p.ProtocolError) as e:
        client.info()
    assert e.value.code == "malformed" and "max_request_bytes" in e.value.message
    with pytest.raises(p.ProtocolError):
        client.open("pendulum", 1)  # not sent against a limit it could not read


@pytest.mark.parametrize("bad", [0, -5, 1.5, "64MiB", None])
def test_serve_checks_its_request_limit(bad):
    with pytest.raises(ValueError, match="max_request_bytes"):
        serve(pendulum.make_env, pendulum.spec(), pendulum.features, server_id="py-bad-limit",
              listen=[f"tcp/127.0.0.1:{free_port()}"], max_request_bytes=bad)


def test_ccqd_envserver_advertises_its_limit_and_the_client_refuses_larger_requests(procs):
    """The Rust server's ``--max-request-bytes`` in its ServerInfo: a vector
    env too large to step in one request fails in the client, at once,
    naming the sizes, rather than with a timeout."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs([binary("ccqd-envserver"), "--id", "rs-limited", "--listen", endpoint, "--tasks", "hopper_uni",
           "--max-request-bytes", "4096", "--exit-with-stdin"])
    session = open_session(connect=[endpoint])
    try:
        client = EnvClient(session, "rs-limited", timeout=10.0)
        wait_for(lambda: client.info() is not None, "ccqd-envserver")
        assert client.info()["max_request_bytes"] == 4096
        envs = RemoteVectorEnv(client, "hopper_uni", num_envs=512, seed=0)
        envs.reset(seed=1)
        with pytest.raises(RequestTooLarge) as e:
            envs.step(np.zeros((512, 3), np.float32))
        assert e.value.limit == 4096 and e.value.request_bytes > 512 * 3 * 4
        small = RemoteVectorEnv(client, "hopper_uni", num_envs=4, seed=0)
        small.reset(seed=1)
        assert small.step(np.zeros((4, 3), np.float32))[4]["active"].all()
        with pytest.raises(RequestTooLarge):
            client.rollout("hopper_uni", [11, 3], np.zeros((64, 36)), seeds=list(range(64)))
        envs.close()
        small.close()
    finally:
        session.close()
