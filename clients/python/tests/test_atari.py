"""Atari Pong served from Python: u8 frames and discrete actions end to end
(the ROM comes with ale-py)."""

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from ccqd_client import EnvClient, RemoteError, RemoteVectorEnv, open_session, serve
from ccqd_client import protocol as p
from ccqd_client.protocol import check_space, discrete_space, image_space, task_spec
from conftest import ccqd, free_port

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import serve_atari_pong as pong  # noqa: E402


@pytest.fixture
def pong_server():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = serve(pong.make_env, pong.spec(episode_len=60), pong.paddle_moved, server_id="py-pong-test", listen=[endpoint], max_envs=8)
    session = open_session(connect=[endpoint])
    client = EnvClient(session, "py-pong-test", timeout=10.0)
    yield endpoint, client
    session.close()
    server.close()
    server.zenoh.close()


def test_the_pong_spec_has_u8_frames_and_six_discrete_actions():
    s = pong.spec()
    assert s["observation_space"]["shape"] == [4, 84, 84]
    assert s["observation_space"]["dtype"] == "u8"
    assert s["action_space"] == {"shape": [1], "low": [0.0], "high": [5.0], "dtype": "i64"}
    assert pong.spec(frame_stack=1)["observation_space"]["shape"] == [1, 84, 84]


def test_spaces_are_checked():
    check_space(image_space([2, 3]), "observation")
    check_space(discrete_space(3), "action")
    bad = [
        ({"shape": [1], "low": [0.0], "high": [2.0], "dtype": "i64"}, "observation", "dtype"),
        (image_space([2, 3]), "action", "dtype"),
        ({"shape": [2], "low": [0.0, 0.0], "high": [2.0, 2.0], "dtype": "i64"}, "action", "discrete"),
        ({"shape": [1], "low": [1.0], "high": [2.0], "dtype": "i64"}, "action", "discrete"),
        ({"shape": [1], "low": [0.0], "high": [2.5], "dtype": "i64"}, "action", "discrete"),
        ({"shape": [2], "low": [0.0], "high": [1.0], "dtype": "f32"}, "action", "2 values"),
        ({"shape": [1], "low": [0.0], "high": [300.0], "dtype": "u8"}, "observation", "[0, 255]"),
        ({"shape": [], "low": [], "high": [], "dtype": "f32"}, "observation", "positive integers"),
    ]
    for space, role, why in bad:
        with pytest.raises(ValueError) as e:
            check_space(space, role)
        assert why in str(e.value), (space, str(e.value))
    with pytest.raises(ValueError):
        discrete_space(0)
    d = {"kind": "mean", "dim": 1, "low": [0.0], "high": [1.0], "names": ["x"]}
    with pytest.raises(ValueError, match="observation space"):
        task_spec("t", discrete_space(2), discrete_space(2), d, 0.0, 10, 0.1)


def test_served_frames_and_actions_match_the_local_env_step_for_step(pong_server):
    _, c = pong_server
    opened = c.open("pong", 2, 0, None, "disabled")
    sid = opened["session_id"]
    obs, feats = c.reset(sid, [7, 8])
    assert obs.dtype == np.uint8 and obs.shape == (2, 4 * 84 * 84)
    assert feats.tolist() == [[0.0], [0.0]]
    local = pong.make_env()
    lo, _ = local.reset(seed=7)
    assert np.array_equal(obs[0], lo.reshape(-1))
    rng = np.random.default_rng(0)
    for _ in range(40):
        a = rng.integers(0, 6, size=(2, 1), dtype=np.int64)
        r = c.step(sid, a)
        lo, lr, lt, _, _ = local.step(int(a[0, 0]))
        assert r["observations"].dtype == np.uint8
        assert np.array_equal(r["observations"][0], lo.reshape(-1))
        assert r["rewards"][0] == lr and bool(r["terminated"][0]) == lt
    local.close()
    c.close(sid)


def test_the_descriptor_feature_is_the_previous_action_moving_the_paddle(pong_server):
    _, c = pong_server
    sid = c.open("pong", 1, 0, None, "disabled")["session_id"]
    c.reset(sid, [1])
    actions = [2, 0, 3, 5, 1, 4]
    got = [c.step(sid, np.array([[a]], dtype=np.int64))["features"][0, 0] for a in actions]
    # Step k reports the state before it: the reset's NOOP, then each previous action.
    assert got == [0.0] + [1.0 if a >= 2 else 0.0 for a in actions[:-1]]
    c.close(sid)


def test_integer_actions_still_drive_a_continuous_task():
    # The action dtype follows the session's task, not the array's: integer
    # actions for a continuous task travel as f32, as they always did.
    from test_serve import hopper

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = serve(hopper.make_env, hopper.spec(episode_len=10), hopper.foot_contact, server_id="py-int-test", listen=[endpoint])
    try:
        c = EnvClient(open_session(connect=[endpoint]), "py-int-test", timeout=10.0)
        sid = c.open("gym_hopper", 1, 0, None, "disabled")["session_id"]
        c.reset(sid, [1])
        r = c.step(sid, np.zeros((1, 3), dtype=np.int64))
        assert r["observations"].dtype == np.float32
        c.close(sid)
    finally:
        server.close()
        server.zenoh.close()


def test_a_u8_observation_out_of_range_is_an_internal_error_not_a_silent_cast(pong_server):
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    class Scaled(gym.ObservationWrapper):  # a simulator bug: frames as floats in [0, 1]
        def observation(self, obs):
            return obs / 255.0 + 0.5

    server = serve(lambda: Scaled(pong.make_env()), pong.spec(), pong.paddle_moved, server_id="py-bad-frames", listen=[endpoint])
    try:
        c = EnvClient(open_session(connect=[endpoint]), "py-bad-frames", timeout=10.0)
        sid = c.open("pong", 1, 0, None, "disabled")["session_id"]
        with pytest.raises(RemoteError) as e:
            c.reset(sid, [1])
        assert e.value.code == "internal" and "u8" in str(e.value), str(e.value)
    finally:
        server.close()
        server.zenoh.close()


def test_bad_actions_get_typed_errors_and_the_server_keeps_serving(pong_server):
    _, c = pong_server
    sid = c.open("pong", 2, 0, None, "disabled")["session_id"]
    c.reset(sid, [1, 2])
    # Floats for a discrete task: sent as they are, past the client's own conversion.
    raw = {"protocol_version": p.PROTOCOL_VERSION, "session_id": sid, "actions": p.encode_array(np.zeros((2, 1)), "f32")}
    with pytest.raises(RemoteError) as e:
        p.unwrap_reply(c.call_raw("step", p.pack(raw)))
    assert e.value.code == "invalid_shape" and "discrete" in str(e.value), str(e.value)
    for actions, code, text in [
        (np.array([[0], [6]], np.int64), "invalid_value", "env 1"),
        (np.array([[-1], [0]], np.int64), "invalid_value", "env 0"),
        (np.zeros((2, 2), np.int64), "invalid_shape", "[2, 1]"),
    ]:
        with pytest.raises(RemoteError) as e:
            c.step(sid, actions)
        assert e.value.code == code and text in str(e.value), (code, str(e.value))
    r = c.step(sid, np.array([[1], [2]], np.int64))
    assert r["observations"].shape == (2, 4 * 84 * 84)
    c.close(sid)


def test_a_served_pong_is_a_gymnasium_vector_env_with_discrete_actions(pong_server):
    _, c = pong_server
    env = RemoteVectorEnv(c, "pong", 2, seed=3)
    assert env.single_action_space == gym.spaces.Discrete(6)
    assert env.single_observation_space.dtype == np.uint8
    obs, info = env.reset(seed=5)
    assert obs.shape == (2, 4, 84, 84) and obs.dtype == np.uint8
    obs, rew, term, trunc, info = env.step(env.action_space.sample())
    assert obs.shape == (2, 4, 84, 84) and rew.shape == (2,)
    env.close()


@pytest.mark.parametrize("player,seed", [("random", 11), ("random", 12), ("still", 13)])
def test_the_reward_offset_bounds_a_losing_players_game_at_every_length(player, seed):
    env = pong.make_env(frame_stack=1)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    fitness, steps = 0.0, 0
    for _ in range(pong.EPISODE_LEN):
        a = env.action_space.sample() if player == "random" else 0
        _, r, term, trunc, _ = env.step(a)
        fitness += r
        steps += 1
        assert fitness + pong.REWARD_OFFSET * steps >= 0, (steps, fitness)
        if term or trunc:
            break
    env.close()
    assert fitness <= -15, f"the {player} player lost most points (the bound was tested): {fitness}"


def test_map_elites_evolves_conv_policies_on_the_served_pong_and_serves_them(pong_server, procs, tmp_path):
    """The u8 frame path end to end: the Rust optimizer drives the served
    ALE with conv policies (i64 actions), its archive holds them, and the
    policy service answers uint8 frames with the action indices that
    ``ccqd act`` computes."""
    import json

    from ccqd_client import PolicyClient
    from conftest import binary, wait_for

    endpoint, _ = pong_server
    run = tmp_path / "pong-me"
    small = ["--set", "archive.cells=16", "--set", "me.batch_size=8", "--set", "me.init_size=8"]
    r = ccqd("run", "--task", "pong", "--algo", "me", "--budget", "1000", "--env-server", endpoint, "--out", run, *small)
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["env_steps"] >= 1000 and rows[-1]["archive_size"] >= 1

    service = f"tcp/127.0.0.1:{free_port()}"
    procs([binary("ccqd"), "serve", run, "--listen", service, "--run-id", "py-pong-policy", "--exit-with-stdin"])
    session = open_session(connect=[service])
    client = PolicyClient(session, "py-pong-policy", timeout=10.0)
    wait_for(lambda: client.list() is not None, "ccqd serve")
    listing = client.list()
    net = listing["network"]
    assert listing["layout"] == [] and net["kind"] == "conv"
    assert net["input"] == [4, 84, 84] and net["outputs"] == 6
    frames = np.random.default_rng(0).integers(0, 256, size=(3, 4, 84, 84), dtype=np.uint8)
    actions, who = client.act(frames, best=True)
    assert actions.dtype == np.int64 and actions.shape == (3, 1)
    assert ((0 <= actions) & (actions < 6)).all()
    again, _ = client.act(frames.astype(np.float32), best=True)
    np.testing.assert_array_equal(again, actions)
    none, nobody = client.act(frames[:0], best=True)  # an empty batch: no action indices, the same elite
    assert none.dtype == np.int64 and none.shape == (0, 1) and nobody == who
    r = ccqd("act", run, "--cell", who["cell"], input=json.dumps(frames.reshape(3, -1).tolist()))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["actions"] == actions.tolist()
    with pytest.raises(RemoteError) as e:
        client.act(np.full((1, 4 * 84 * 84), 300.0), best=True)
    assert e.value.code == "invalid_value"
    session.close()


def test_gradient_algorithms_refuse_conv_policies_with_a_clear_error(pong_server, tmp_path):
    endpoint, _ = pong_server
    r = ccqd("run", "--task", "pong", "--algo", "pga-me", "--budget", "1000", "--env-server", endpoint, "--out", tmp_path / "run")
    assert r.returncode != 0
    assert "pga-me trains MLP policies" in r.stderr and "conv [4, 84, 84]" in r.stderr, r.stderr


@pytest.fixture
def roomy_pong_server():
    """Room for a killed run's session, which holds its envs until it expires."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = serve(pong.make_env, pong.spec(), pong.paddle_moved, server_id="py-pong-resume", listen=[endpoint], max_envs=16)
    yield endpoint
    server.close()
    server.zenoh.close()


#: Tiny conv policies and counts, so that a run of a few generations takes seconds.
TINY = [
    "--set", "policy.conv.convs=[{filters=2,kernel=8,stride=4},{filters=4,kernel=4,stride=2}]",
    "--set", "policy.conv.hidden=[16]",
    "--set", "archive.cells=16", "--set", "me.batch_size=8", "--set", "me.init_size=8",
    "--set", "dqn.dqn_offspring=3", "--set", "dqn.greedy_steps=6", "--set", "dqn.mutation_steps=4",
    "--set", "dqn.batch_size=8", "--set", "episode_len=30", "--set", "checkpoint_every=1",
    "--set", "ccqd.n_reps=2", "--set", "ccqd.pg_offspring=2", "--set", "ccqd.train_steps=4",
    "--set", "ccqd.pg_steps=3", "--set", "ccqd.pevfa_cells=3", "--set", "ccqd.split=2",
]


@pytest.mark.parametrize("split", ["1", "3"])
def test_ccqd_coevolves_conv_representations_at_each_split(pong_server, tmp_path, split):
    """The tiny net has 4 layers (2 convolutions, a dense layer, the
    Q-values): the representation takes 1 to 3 of them (2 in the resume
    test below); 4 is refused by name before any run starts."""
    import msgpack

    endpoint, _ = pong_server
    run = tmp_path / f"ccqd-{split}"
    r = ccqd("run", "--task", "pong", "--algo", "ccqd", "--preset", "atari-cpu", "--budget", "700", "--env-server", endpoint, "--out", run, *TINY, "--set", f"ccqd.split={split}")
    assert r.returncode == 0, r.stderr
    with open(run / "archive.msgpack", "rb") as f:
        a = msgpack.unpackb(f.read())
    assert a["layout"]["kind"] == "conv" and a["elites"]
    assert all("association" in e for e in a["elites"]), "every elite knows its representation"
    r = ccqd("run", "--task", "pong", "--algo", "ccqd", "--preset", "atari-cpu", "--budget", "700", "--env-server", endpoint, "--out", tmp_path / "bad", *TINY, "--set", "ccqd.split=4")
    assert r.returncode != 0 and "ccqd.split = 4" in r.stderr and "conv" in r.stderr, r.stderr


@pytest.mark.parametrize("algo", ["dqn-me", "ccqd"])
def test_three_generations_on_the_served_pong_write_the_golden_archive(pong_server, tmp_path, algo):
    """The image-task half of tests/golden/ (tests/golden/README.md): conv
    policies, from a fixed seed, give the archive they gave when the goldens
    were made, byte for byte. CCQD_BLESS_GOLDENS=1 rewrites it."""
    from conftest import REPO

    endpoint, _ = pong_server
    run = tmp_path / algo
    r = ccqd("run", "--task", "pong", "--algo", algo, "--preset", "atari-cpu", "--budget", "1000000", "--seed", "7",
             "--env-server", endpoint, "--out", run, *TINY, "--set", "max_generations=3")
    assert r.returncode == 0, r.stderr
    got = (run / "archive.msgpack").read_bytes()
    path = REPO / "tests" / "golden" / "archives" / f"pong-{algo}.msgpack"
    if os.environ.get("CCQD_BLESS_GOLDENS") == "1":
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(got)
    assert path.exists(), f"no golden {path}; CCQD_BLESS_GOLDENS=1 writes it"
    want = path.read_bytes()
    assert got == want, f"{algo} on pong: {len(got)} bytes differ from the golden's {len(want)}"


@pytest.mark.parametrize("algo", ["dqn-me", "ccqd"])
def test_a_killed_and_resumed_run_on_the_served_pong_ends_with_the_archive_of_an_uninterrupted_one(roomy_pong_server, tmp_path, algo):
    """The checkpoint holds the Q-networks (DQN-ME's greedy one; CCQD's
    representations and greedy decision parts), their targets, Adam states
    and update counts, and the replay buffer of packed frames; ALE's
    episodes are seeded by their resets, so the resumed run reruns alike."""
    import subprocess
    import time

    import msgpack

    from conftest import binary

    endpoint = roomy_pong_server
    args = ["run", "--task", "pong", "--algo", algo, "--preset", "atari-cpu", "--budget", "2400", "--env-server", endpoint, *TINY]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    r = ccqd(*args, "--out", whole)
    assert r.returncode == 0, r.stderr

    child = subprocess.Popen([str(binary("ccqd")), *args, "--out", str(cut)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    generation = 0
    while generation < 2 and time.time() < deadline and child.poll() is None:
        time.sleep(0.2)
        try:
            with open(cut / "checkpoint.msgpack", "rb") as f:
                generation = msgpack.unpackb(f.read())["generation"]
        except (OSError, ValueError, KeyError, msgpack.exceptions.ExtraData):
            pass
    child.kill()
    child.wait()
    assert generation >= 2 and not (cut / "archive.msgpack").exists(), "killed after a checkpoint, before the end"
    r = ccqd("resume", cut, "--env-server", endpoint)
    assert r.returncode == 0, r.stderr

    def archive(run):
        with open(run / "archive.msgpack", "rb") as f:
            return msgpack.unpackb(f.read())

    a, b = archive(whole), archive(cut)
    assert a["layout"]["kind"] == "conv" and a["elites"]
    assert a["elites"] == b["elites"], "the resumed archive differs from the uninterrupted one"
    rows = lambda run: [line for line in (run / "metrics.csv").read_text().splitlines()[1:]]
    assert [r.split(",")[3] for r in rows(whole)] == [r.split(",")[3] for r in rows(cut)]


def test_the_transport_measurement_runs_and_reports_both_rates_and_the_compressed_size():
    script = Path(__file__).resolve().parents[1] / "examples" / "pong_transport.py"
    r = subprocess.run(
        [sys.executable, str(script), "--envs", "2", "--steps", "5", "--repeats", "1"],
        capture_output=True, text=True, timeout=180,
    )
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "(a) in process" in out and "(b) served (loopback)" in out and "(b)/(a) =" in out, out
    # Two envs' replies: 2 x 4 x 84 x 84 frame bytes.
    assert "one step reply: 56448 frame bytes" in out, out
    assert "zlib level 1:" in out, out
    bad = subprocess.run([sys.executable, str(script), "--envs", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "at least 1" in bad.stderr
