"""A simulator that is not MuJoCo: Gymnasium's classic-control Pendulum,
served by examples/serve_pendulum.py with a general (``mean``) descriptor,
optimized by ME and PGA-ME, with the task's own 200-step episodes."""

import csv
import math
import re
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from ccqd_client import serve
from ccqd_client.protocol import task_spec_hash
from conftest import ccqd, free_port

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import serve_pendulum as pendulum  # noqa: E402

# Small networks and batches: a few generations in seconds on 2 cores.
SMALL = [
    "--set", "policy.hidden=[16, 16]",
    "--set", "archive.cells=64",
    "--set", "me.batch_size=32",
    "--set", "me.init_size=32",
]
PGA_SMALL = [
    "--set", "pga.pg_offspring=15",
    "--set", "pga.critic_steps=20",
    "--set", "pga.pg_steps=5",
    "--set", "td3.critic_hidden=[32, 32]",
]
GENERATION = 32 * pendulum.EPISODE_LEN  # env steps of one generation of 32 whole episodes


@pytest.fixture(scope="module")
def pendulum_server():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = serve(pendulum.make_env, pendulum.spec(), pendulum.features, server_id="py-pendulum-test", listen=[endpoint], max_envs=64)
    yield endpoint
    server.close()
    server.zenoh.close()


def test_the_spec_is_pendulums():
    spec = pendulum.spec()
    assert spec["descriptor"] == {
        "kind": "mean", "dim": 2, "low": [-1.0, -8.0], "high": [1.0, 8.0], "names": ["cos_theta", "theta_dot"],
    }
    assert spec["default_episode_len"] == 200 and spec["dt"] == pytest.approx(0.05)
    # The offset bounds Pendulum's worst step: theta = pi, |theta_dot| = 8, |torque| = 2.
    assert spec["reward_offset"] >= math.pi**2 + 0.1 * 8**2 + 0.001 * 2**2
    assert spec["reward_offset"] - (math.pi**2 + 6.4 + 0.004) < 1e-6
    # Full torque is reachable from the policies' tanh range [-1, 1].
    env = pendulum.make_env()
    env.reset(seed=0)
    env.step(np.array([1.0], np.float32))
    assert env.unwrapped.last_u == pytest.approx(2.0)
    env.close()


@pytest.mark.parametrize("algo, extra", [("me", []), ("pga-me", PGA_SMALL)])
def test_me_and_pga_me_train_on_the_served_pendulum_with_its_own_episode_length(pendulum_server, tmp_path, algo, extra):
    out = tmp_path / algo
    generations = 3
    r = ccqd(
        "run", "--task", "pendulum", "--algo", algo, "--env-server", pendulum_server,
        "--budget", generations * GENERATION, "--seed", "1", "--out", out, *SMALL, *extra,
    )
    assert r.returncode == 0, r.stderr
    spec = pendulum.spec()
    with open(out / "archive.msgpack", "rb") as f:
        a = msgpack.unpackb(f.read())
    assert a["task"] == "pendulum" and a["layout"]["sizes"] == [3, 16, 16, 1]
    assert a["descriptor_low"] == [-1.0, -8.0] and a["descriptor_high"] == [1.0, 8.0]
    assert a["descriptor_names"] == ["cos_theta", "theta_dot"]
    elites = a["elites"]
    assert elites, "the archive has elites"
    fitness = np.array([e["fitness"] for e in elites])
    desc = np.array([e["descriptor"] for e in elites])
    assert np.isfinite(fitness).all() and np.isfinite(desc).all()
    assert (desc >= [-1.0, -8.0]).all() and (desc <= [1.0, 8.0]).all()
    # Random policies hang about: some hang down (cos < 0), none balances all episode.
    assert desc[:, 0].min() < 0.0 and desc[:, 0].max() < 1.0
    # Episodes of the task's default length, 200 steps (no --set episode_len):
    assert a["qd_offset"] == pytest.approx(spec["reward_offset"] * 200, rel=1e-12)
    assert (fitness + a["qd_offset"] >= 0).all(), "the reward offset bounds every episode"
    assert (fitness <= 0).all(), "Pendulum's rewards are never positive"
    assert a["episode_len"] == 200
    assert re.search(r"^episode_len = 200$", (out / "config.toml").read_text(), re.M), "the run records it"
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    # Pendulum never terminates: every episode is 200 steps, 32 of them a generation.
    assert [int(r["env_steps"]) for r in rows] == [GENERATION * (g + 1) for g in range(generations)]
    last = rows[-1]
    assert float(last["coverage"]) > 0 and int(last["archive_size"]) == len(elites)
    assert float(last["qd_score"]) == pytest.approx(float(np.sum(fitness + a["qd_offset"])), rel=1e-9)
    # The archive names the spec it was scored on, hashed as PROTOCOL.md says.
    assert a["task_spec_hash"] == task_spec_hash(spec)
