"""Shared fixtures: the repo's Rust binaries (built by ``make test``), free
loopback ports, and processes that are always stopped."""

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ccqd_client import EnvClient, open_session  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
BIN = Path(os.environ.get("CCQD_BIN_DIR", REPO / "target" / "debug"))
GOLDEN = REPO / "schemas" / "golden"


def binary(name: str) -> Path:
    path = BIN / name
    if not path.exists():
        pytest.fail(f"{path} missing: build with `cargo build --workspace --bins` (or set CCQD_BIN_DIR)")
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, what: str, timeout: float = 30.0):
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        try:
            if predicate():
                return
        except Exception:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"{what} not ready within {timeout} s")


class Proc:
    """A child process killed at teardown (and ended when its stdin closes)."""

    def __init__(self, args, **kw):
        env = dict(os.environ, RUST_LOG="warn", CCQD_CACHE=str(Path(os.environ.get("TMPDIR", "/tmp")) / "ccqd-test-cache"))
        self.p = subprocess.Popen([str(a) for a in args], stdin=subprocess.PIPE, env=env, **kw)

    def stop(self):
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait(timeout=10)


@pytest.fixture
def procs():
    started = []

    def start(args, **kw):
        pr = Proc(args, **kw)
        started.append(pr)
        return pr

    yield start
    for pr in started:
        pr.stop()


@pytest.fixture
def rust_env_server(procs):
    """A ``ccqd-envserver`` serving hopper_uni on a free loopback port: (endpoint, server id)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    server_id = f"py-test-{port}"
    procs([binary("ccqd-envserver"), "--id", server_id, "--listen", endpoint, "--tasks", "hopper_uni", "--exit-with-stdin"])
    session = open_session(connect=[endpoint])
    client = EnvClient(session, server_id, timeout=5.0)
    wait_for(lambda: client.info() is not None, "ccqd-envserver")
    yield endpoint, server_id, session, client
    session.close()


def ccqd(*args, **kw):
    """Runs the ``ccqd`` binary to completion."""
    env = dict(os.environ, RUST_LOG="warn", CCQD_CACHE=str(Path(os.environ.get("TMPDIR", "/tmp")) / "ccqd-test-cache"))
    return subprocess.run([str(binary("ccqd"))] + [str(a) for a in args], env=env, capture_output=True, text=True, timeout=600, **kw)


SMALL = [
    "--set", "policy.hidden=[16, 16]",
    "--set", "archive.cells=64",
    "--set", "me.batch_size=32",
    "--set", "me.init_size=32",
]
