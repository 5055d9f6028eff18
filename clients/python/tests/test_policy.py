"""Remote policy queries against a run's archive (``ccqd serve``)."""

import gc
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
    yield run, client, endpoint
    session.close()


def test_policy_queries_return_the_optimizers_actions(served_run):
    run, client, _ = served_run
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


def test_an_empty_batch_gets_no_actions_from_the_elite_it_selects(served_run):
    """``act`` of ``[0, obs_dim]`` observations: ``[0, act_dim]`` float32
    actions and the elite a batch would get; a wrong obs_dim or selector
    still fails as for any batch."""
    _, client, _ = served_run
    listing = client.list()
    best = max(listing["elites"], key=lambda e: e["fitness"])
    actions, who = client.act(np.zeros((0, 11)), best=True)
    assert actions.shape == (0, 3) and actions.dtype == np.float32
    assert who["cell"] == best["cell"]
    actions, who = client.act(np.zeros((0, 11), np.float32), cell=best["cell"])
    assert actions.shape == (0, 3) and who["cell"] == best["cell"]
    empty = next(c for c in range(listing["num_cells"]) if c not in {e["cell"] for e in listing["elites"]})
    for call, code in [
        (lambda: client.act(np.zeros((0, 5)), best=True), "invalid_shape"),
        (lambda: client.act(np.zeros((0, 11)), cell=empty), "unknown_elite"),
    ]:
        with pytest.raises(RemoteError) as e:
            call()
        assert e.value.code == code
    with pytest.raises(ValueError, match="not a scalar"):
        client.act(np.float32(0.5), best=True)


def test_an_empty_batch_is_no_request_of_zero_rows():
    """Without the Rust binaries: a stand-in service that refuses ``n`` of 0,
    as the protocol says the service does, still answers an empty batch."""
    from ccqd_client import protocol as p

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service = open_session(listen=[endpoint])
    asked = []
    elite = {"cell": 4, "descriptor": [0.5], "fitness": 1.0, "reset_seed": 7}

    def act(query):
        req = p.decode_request(query.payload.to_bytes())
        obs = p.decode_array(req["observations"])
        asked.append(obs.shape)
        if obs.shape[0] == 0:
            reply = p.error("invalid_value", "n of 0 observations")
        elif obs.shape[1] != 3:
            reply = p.error("invalid_shape", f"observations are [n, 3], not {list(obs.shape)}")
        else:
            reply = p.ok({"elite": elite, "actions": p.encode_array(np.tanh(obs[:, :2] + 0.5), "f32")})
        query.reply(p.policy_key("fake", "act"), reply)
        query.drop()

    queryable = service.declare_queryable(p.policy_key("fake", "act"), act)
    session = open_session(connect=[endpoint])
    try:
        client = PolicyClient(session, "fake", timeout=5.0)
        wait_for(lambda: client.act(np.zeros(3)) is not None, "the stand-in service")
        actions, who = client.act(np.zeros((0, 3)), best=True)
        assert actions.shape == (0, 2) and actions.dtype == np.float32 and who == elite
        assert asked[-1] == (1, 3), "one row asked about, never zero"
        with pytest.raises(RemoteError) as e:
            client.act(np.zeros((0, 4)))
        assert e.value.code == "invalid_shape"
        actions, _ = client.act(np.ones((2, 3)))
        np.testing.assert_allclose(actions, np.tanh(np.full((2, 2), 1.5)), rtol=1e-6)
    finally:
        session.close()
        queryable.undeclare()
        service.close()


def test_bad_policy_queries_are_typed_errors(served_run):
    _, client, _ = served_run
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


def test_exported_archive_loads_with_safetensors_and_matches_the_run(served_run):
    """``ccqd export``: safetensors' own loader reads the archive, every
    elite's tensors are its parameters, and the documented forward pass and
    QD-score formula (schemas/ARCHIVE.md) give the service's actions and
    the run's QD-score."""
    import csv

    import msgpack
    from safetensors import safe_open
    from safetensors.numpy import load_file

    run, client, _ = served_run
    r = ccqd("export", run)
    assert r.returncode == 0, r.stderr
    path = run / "export" / "archive.safetensors"
    t = load_file(str(path))
    with safe_open(str(path), framework="np") as f:
        meta = f.metadata()
    with open(run / "archive.msgpack", "rb") as f:
        a = msgpack.unpackb(f.read())
    sizes = a["layout"]["sizes"]
    assert json.loads(meta["layout_sizes"]) == sizes and meta["task"] == "hopper_uni"
    n = len(a["elites"])
    d = len(a["elites"][0]["descriptor"])
    assert n > 0 and t["fitness"].shape == (n,) and t["descriptor"].shape == (n, d)
    for i, e in enumerate(a["elites"]):
        flat = np.concatenate(
            [np.concatenate([t[f"policy.{l}.weight"][i].ravel(), t[f"policy.{l}.bias"][i]]) for l in range(len(sizes) - 1)]
        )
        np.testing.assert_array_equal(flat, np.asarray(e["params"], np.float32))
        assert t["cell"][i] == e["cell"] and t["fitness"][i] == e["fitness"]
    best = int(t["fitness"].argmax())
    obs = np.linspace(-1, 1, 11 * 4, dtype=np.float32).reshape(4, 11)
    x = obs
    for l in range(len(sizes) - 1):
        x = np.tanh(x @ t[f"policy.{l}.weight"][best] + t[f"policy.{l}.bias"][best])
    actions, who = client.act(obs, cell=int(t["cell"][best]))
    np.testing.assert_allclose(x, actions, atol=1e-5)
    with open(run / "metrics.csv") as f:
        last = list(csv.DictReader(f))[-1]
    qd = float(np.sum(t["fitness"] + float(meta["qd_offset"])))
    assert qd == pytest.approx(float(last["qd_score"]), rel=1e-9)
    with open(run / "export" / "cells.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["cell"]) for r in rows] == t["cell"].tolist()


def test_the_one_line_client_keeps_its_session_alive(served_run):
    """``PolicyClient(open_session(...), run_id)`` as the README writes it:
    the client holds the session, which zenoh would otherwise close at once."""
    _, held, endpoint = served_run
    client = PolicyClient(open_session(connect=[endpoint]), "py-policy", timeout=5.0)
    gc.collect()
    assert client.list()["elites"] == held.list()["elites"]
    assert PolicyClient(open_session(connect=[endpoint]), "py-policy", timeout=5.0).list()["task"] == "hopper_uni"


def test_the_archive_documents_python_blocks_run_as_written(served_run, tmp_path):
    """schemas/ARCHIVE.md's Python blocks, each in a fresh interpreter, in a
    directory where ``runs/demo`` is this run (exported), as after ``make
    demo`` and ``ccqd export runs/demo``; and the reset seeds it documents
    are in every form of the archive."""
    import re
    import subprocess
    import sys

    import msgpack
    from safetensors.numpy import load_file

    from conftest import REPO

    run, _, _ = served_run
    r = ccqd("export", run)
    assert r.returncode == 0, r.stderr
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "demo").symlink_to(run)
    text = (REPO / "schemas" / "ARCHIVE.md").read_text()
    blocks = re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)
    assert len(blocks) >= 2
    for code in blocks:
        p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, f"{code}\n{p.stderr}"
    with open(run / "archive.msgpack", "rb") as f:
        seeds = [e["reset_seed"] for e in msgpack.unpackb(f.read())["elites"]]
    assert all(isinstance(s, int) for s in seeds)
    assert load_file(str(run / "export" / "archive.safetensors"))["reset_seed"].tolist() == seeds
    with open(run / "export" / "cells.json") as f:
        assert [e["reset_seed"] for e in json.load(f)["elites"]] == seeds
