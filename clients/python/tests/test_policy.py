"""Remote policy queries against a run's archive (``ccqd serve``)."""

import json

import numpy as np
import pytest

from ccqd_client import PolicyClient, RemoteError, mlp_forward, open_session
from conftest import SMALL, binary, ccqd, free_port, wait_for


@pytest.fixture
def served_run(rust_env_server, procs, tmp_path):
    env_endpoint = rust_env_server[0]
    run = tmp_path / "policy-run"
    r = ccqd("run", "--task", "hopper_uni", "--budget", "12000", "--seed", "2", "--out", run, "--env-server", env_endpoint, *SMALL)
    assert r.returncode == 0, r.stderr
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs([binary("ccqd"), "serve", run, "--listen", endpoint, "--run-id", "py-policy", "--exit-with-stdin"])
    session = open_session(connect=[endpoint])
    client = PolicyClient(session, "py-policy", timeout=5.0)
    wait_for(lambda: client.list() is not None, "ccqd serve")
    yield run, client
    session.close()


def test_policy_queries_return_the_optimizers_actions(served_run):
    run, client = served_run
    listing = client.list()
    assert listing["task"] == "hopper_uni" and listing["layout"][0] == 11
    elites = listing["elites"]
    assert elites
    best = max(elites, key=lambda e: e["fitness"])
    info, layout, params = client.params(best=True)
    assert info["cell"] == best["cell"] and params.dtype == np.float32
    rng = np.random.default_rng(3)
    obs = rng.uniform(-1, 1, size=(6, 11)).astype(np.float32)
    actions, who = client.act(obs, cell=best["cell"])
    assert who["cell"] == best["cell"] and actions.shape == (6, 3)
    # Exactly what the optimizer computes for these observations:
    r = ccqd("act", run, "--cell", best["cell"], input=json.dumps(obs.tolist()))
    assert r.returncode == 0, r.stderr
    want = np.array(json.loads(r.stdout)["actions"], dtype=np.float32)
    np.testing.assert_array_equal(actions, want)
    # and, offline from the fetched parameters, to float precision:
    np.testing.assert_allclose(mlp_forward(layout, params, obs), actions, atol=1e-5)
    near, who = client.act(obs[0], nearest=best["descriptor"])
    assert who["descriptor"] == pytest.approx(best["descriptor"])


def test_bad_policy_queries_are_typed_errors(served_run):
    _, client = served_run
    listing = client.list()
    filled = {e["cell"] for e in listing["elites"]}
    empty = next(c for c in range(listing["num_cells"]) if c not in filled)
    for call, code in [
        (lambda: client.params(cell=empty), "unknown_elite"),
        (lambda: client.params(cell=10**6), "unknown_elite"),
        (lambda: client.act(np.zeros((2, 5))), "invalid_shape"),
        (lambda: client.act(np.full((1, 11), np.nan)), "invalid_value"),
        (lambda: client.params(nearest=[0.1, 0.2, 0.3]), "invalid_shape"),
    ]:
        with pytest.raises(RemoteError) as e:
            call()
        assert e.value.code == code
    assert client.list()["elites"] == listing["elites"], "still serving"
    with pytest.raises(ValueError):
        client.act(np.zeros((1, 11)), cell=1, best=True)
