"""What serving Pong over zenoh costs against stepping it in process, and
what compressing its frames would save and cost: the measurement behind
"Frames travel uncompressed" in docs/results.md (Atari Pong).

    python examples/pong_transport.py --envs 20 --steps 100

In one run, side by side (the machine's speed drifts; compare only within
a run), each measured ``--repeats`` times, medians printed:

* (a) in process: ``--envs`` Pong envs of ``serve_atari_pong.py``, stepped
  one after the other with random actions, observations stacked into one
  ``u8`` batch, as the server does per request;
* (b) served: the same envs on ``serve_atari_pong.py`` in a subprocess on
  loopback, stepped through ``RemoteVectorEnv`` (one request per step of
  all envs);
* one step reply's frame bytes, the time to pack it (msgpack, as the
  server does), and zlib level 1's compressed size and time for it (the
  client has no LZ4; zlib 1 is the fast end of what is at hand).

(b)/(a) near 1 means the step path keeps up; the share compression could
win back is at most 1 - (b)/(a), and it would cost the compression time
per reply on the server's one thread.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time
import zlib

import numpy as np

from ccqd_client import EnvClient, RemoteVectorEnv, open_session
from ccqd_client import protocol as p

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import serve_atari_pong as pong  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def in_process(envs, actions) -> float:
    """Steps per second of all envs stepped in turn, observations batched."""
    t = time.perf_counter()
    for a in actions:
        obs = []
        for env, ai in zip(envs, a):
            o, r, term, trunc, _ = env.step(int(ai))
            if term or trunc:
                o, _ = env.reset()
            obs.append(o)
        np.stack(obs)
    return len(actions) * len(envs) / (time.perf_counter() - t)


def served(venv, actions) -> float:
    t = time.perf_counter()
    for a in actions:
        venv.step(a)
    return len(actions) * venv.num_envs / (time.perf_counter() - t)


def wait_for_server(client: EnvClient, proc, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"the Pong server exited with {proc.returncode}")
        try:
            client.info()
            return
        except Exception:
            time.sleep(0.5)
    raise SystemExit(f"no Pong server answered within {timeout} s")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, default=20, help="envs per request (atari-cpu: me.batch_size 20)")
    ap.add_argument("--steps", type=int, default=100, help="steps of all envs per measurement")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if args.envs < 1 or args.steps < 1 or args.repeats < 1:
        ap.error("--envs, --steps and --repeats must be at least 1")

    rng = np.random.default_rng(0)
    actions = rng.integers(0, 6, size=(args.steps, args.envs), dtype=np.int64)
    envs = [pong.make_env() for _ in range(args.envs)]
    for i, env in enumerate(envs):
        env.reset(seed=i)

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, os.path.join(HERE, "serve_atari_pong.py"), "--listen", endpoint, "--id", "pong-transport"],
        stdout=subprocess.DEVNULL,
    )
    try:
        client = EnvClient(open_session(connect=[endpoint]), "pong-transport", timeout=60.0)
        wait_for_server(client, proc)
        venv = RemoteVectorEnv(client, "pong", num_envs=args.envs, seed=0)
        venv.reset(seed=0)
        a_rates, b_rates = [], []
        for _ in range(args.repeats):
            a_rates.append(in_process(envs, actions))
            b_rates.append(served(venv, actions))
        venv.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    batch = np.stack([env.step(0)[0] for env in envs])
    reply = {"observations": p.encode_array(batch, "u8")}
    reps = 20
    t = time.perf_counter()
    for _ in range(reps):
        packed = p.pack(reply)
    pack_ms = (time.perf_counter() - t) / reps * 1e3
    t = time.perf_counter()
    for _ in range(reps):
        z = zlib.compress(batch.tobytes(), 1)
    zlib_ms = (time.perf_counter() - t) / reps * 1e3

    a, b = statistics.median(a_rates), statistics.median(b_rates)
    step_ms = args.envs / b * 1e3
    print(f"envs per request {args.envs}, {args.steps} steps x {args.repeats} repeats (medians)")
    print(f"(a) in process       {a:8.1f} env steps/s")
    print(f"(b) served (loopback) {b:7.1f} env steps/s   (b)/(a) = {b / a:.2f}")
    print(f"one step reply: {batch.nbytes} frame bytes ({len(packed)} packed, {pack_ms:.2f} ms to pack); "
          f"one served step of all envs {step_ms:.1f} ms")
    print(f"zlib level 1: {len(z)} bytes ({batch.nbytes / len(z):.1f}x smaller), {zlib_ms:.2f} ms per reply "
          f"({zlib_ms / step_ms * 100:.1f}% of a served step)")
    for env in envs:
        env.close()


if __name__ == "__main__":
    main()
