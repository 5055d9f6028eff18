"""The Rust env server from Python: a Gymnasium VectorEnv and a single env."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

from ccqd_client import RemoteEnv, RemoteError, RemoteVectorEnv, discover


def test_discovery_lists_the_server(rust_env_server):
    _, server_id, session, _ = rust_env_server
    infos = discover(session)
    assert [i["server_id"] for i in infos] == [server_id]
    assert [t["name"] for t in infos[0]["tasks"]] == ["hopper_uni"]


def test_vector_env_spaces_seeds_and_next_step_autoreset(rust_env_server):
    _, _, _, client = rust_env_server
    env = RemoteVectorEnv(client, "hopper_uni", num_envs=4, seed=1, episode_len=50)
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.single_observation_space.shape == (11,)
    assert env.action_space.shape == (4, 3)
    obs, info = env.reset(seed=7)
    assert obs.shape == (4, 11) and obs.dtype == np.float32
    assert info["features"].shape == (4, 1)
    again, _ = env.reset(seed=7)
    np.testing.assert_array_equal(obs, again)
    other, _ = env.reset(seed=8)
    assert not np.array_equal(obs, other)
    env.reset(seed=7)
    rng = np.random.default_rng(0)
    finished_at = {}
    for t in range(60):
        a = rng.uniform(-1, 1, size=(4, 3)).astype(np.float32)
        obs, rew, term, trunc, infos = env.step(a)
        assert obs.shape == (4, 11) and rew.shape == (4,) and term.dtype == np.bool_
        for i in range(4):
            if i in finished_at and finished_at[i] == t - 1:
                # Gymnasium's next-step autoreset: the reset step has reward 0 and no flags.
                assert rew[i] == 0.0 and not term[i] and not trunc[i] and not infos["active"][i]
            if term[i] or trunc[i]:
                finished_at[i] = t
    assert finished_at, "some env finished within 60 steps of a 50-step episode"
    env.close()


def test_vector_env_disabled_autoreset_keeps_finished_envs_done(rust_env_server):
    _, _, _, client = rust_env_server
    env = RemoteVectorEnv(client, "hopper_uni", num_envs=2, episode_len=5, autoreset_mode=AutoresetMode.DISABLED)
    env.reset(seed=0)
    for _ in range(5):
        _, _, _, trunc, _ = env.step(np.zeros((2, 3), np.float32))
    obs, rew, term, trunc2, infos = env.step(np.zeros((2, 3), np.float32))
    assert trunc.all() and trunc2.all() and not infos["active"].any() and (rew == 0).all()
    with pytest.raises(ValueError):
        RemoteVectorEnv(client, "hopper_uni", 1, autoreset_mode=AutoresetMode.SAME_STEP)
    env.close()


def test_single_env_passes_gymnasiums_env_checker(rust_env_server):
    _, _, _, client = rust_env_server
    env = RemoteEnv(client, "hopper_uni", episode_len=100)
    check_env(env, skip_render_check=True)
    env.close()


def test_bad_requests_are_typed_errors(rust_env_server):
    _, _, _, client = rust_env_server
    with pytest.raises(RemoteError) as e:
        client.open("no_such_task", 1)
    assert e.value.code == "unknown_task"
    s = client.open("hopper_uni", 2)["session_id"]
    client.reset(s)
    with pytest.raises(RemoteError) as e:
        client.step(s, np.zeros((2, 4), np.float32))
    assert e.value.code == "invalid_shape"
    with pytest.raises(RemoteError) as e:
        client.step(s, np.full((2, 3), np.nan, np.float32))
    assert e.value.code == "invalid_value"
    with pytest.raises(RemoteError) as e:
        client.step(12345678, np.zeros((2, 3), np.float32))
    assert e.value.code == "unknown_session"
    client.close(s)


def test_a_server_side_rollout_matches_numpy_policies_stepped_over_a_session(rust_env_server):
    from ccqd_client import mlp_forward

    _, _, _, client = rust_env_server
    rng = np.random.default_rng(0)
    layout = [11, 8, 3]
    n_params = 11 * 8 + 8 + 8 * 3 + 3
    params = rng.uniform(-0.5, 0.5, (3, n_params)).astype(np.float32)
    seeds = [5, 6, 7]
    r = client.rollout("hopper_uni", layout, params, seeds, episode_len=50, transitions=True)
    assert r["fitness"].shape == (3,) and r["descriptors"].shape == (3, 1)
    t = r["transitions"]
    assert t["observations"].shape == (int(r["env_steps"].sum()), 11)
    # The same episodes stepped here, with numpy's tanh (within float noise).
    sid = client.open("hopper_uni", 3, episode_len=50)["session_id"]
    obs, _ = client.reset(sid, seeds=seeds)
    fitness, done = np.zeros(3), np.zeros(3, bool)
    for _ in range(50):
        actions = np.stack([mlp_forward(layout, params[k], obs[k : k + 1])[0] for k in range(3)])
        s = client.step(sid, actions)
        valid = s["active"] & ~done
        fitness += np.where(valid, s["rewards"], 0.0)
        done |= valid & (s["terminated"] | s["truncated"])
        obs = s["observations"]
        if done.all():
            break
    np.testing.assert_allclose(r["fitness"], fitness, rtol=1e-3, atol=1e-3)
