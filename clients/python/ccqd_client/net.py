"""zenoh sessions and blocking clients of env servers and policy services."""

from __future__ import annotations

import json
import time
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import zenoh

from . import protocol as p


def open_session(
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: Optional[str] = None,
) -> zenoh.Session:
    """A zenoh peer session with multicast scouting off, joined through
    explicit endpoints (``tcp/HOST:PORT``), or from a zenoh config file."""
    if config_file is not None:
        conf = zenoh.Config.from_file(config_file)
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return zenoh.open(conf)


class _Caller:
    """One querier per operation; one request, one reply. Holds the session:
    zenoh closes a session nothing refers to, and its queriers with it."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Dict[str, str],
        timeout: float,
        resend_unrouted: bool = False,
    ):
        self.session = session
        self.timeout = timeout
        self._keys = keys
        self._resend = resend_unrouted
        self._queriers = {
            op: session.declare_querier(key, timeout=timeout) for op, key in keys.items()
        }

    def call_raw(self, op: str, payload: bytes) -> bytes:
        sent = time.monotonic()
        deadline = sent + self.timeout
        replies = self._queriers[op].get(payload=payload)
        while True:
            for reply in replies:
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
                raise p.RemoteError("internal", f"{self._keys[op]} answered with a zenoh error")
            # A query that no queryable matched ends at once, unseen by any
            # server. Through a router the service's declaration can arrive
            # a moment after the session opened, so idempotent requests are
            # sent again until the timeout.
            left = deadline - time.monotonic()
            if not self._resend or left <= 0.1 or time.monotonic() - sent > 0.5 * self.timeout:
                break
            time.sleep(0.1)
            sent = time.monotonic()
            replies = self.session.get(self._keys[op], payload=payload, timeout=max(left - 0.1, 0.1))
        raise TimeoutError(
            f"no reply from {self._keys[op]} within {self.timeout} s "
            "(is the server running and reachable?)"
        )

    def call(self, op: str, msg: Dict[str, Any], limit: Optional[int] = None) -> Any:
        """Sends ``msg``; one encoded over ``limit`` bytes is refused unsent
        (:class:`~ccqd_client.protocol.RequestTooLarge`)."""
        payload = p.pack({"protocol_version": p.PROTOCOL_VERSION, **msg})
        if limit is not None and len(payload) > limit:
            raise p.RequestTooLarge(self._keys[op], len(payload), limit)
        return p.unwrap_reply(self.call_raw(op, payload))


def discover(session: zenoh.Session, timeout: float = 2.0) -> List[Dict[str, Any]]:
    """ServerInfo of every env server that answers ``ccqd/env/*/spec``
    within ``timeout`` seconds, one per server id, sorted by id."""
    out = {}
    req = p.pack({"protocol_version": p.PROTOCOL_VERSION})
    replies = session.get(
        f"{p.ENV_PREFIX}/*/spec", payload=req, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE
    )
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            info = p.unwrap_reply(reply.ok.payload.to_bytes())
            out.setdefault(str(info["server_id"]), info)
        except (p.RemoteError, p.ProtocolError, KeyError, TypeError):
            continue  # not a ServerInfo: not a server this client can use
    return [out[k] for k in sorted(out)]


class EnvClient:
    """A blocking client of one env server (protocol v1 sessions).

    Requests over the server's size limit (ServerInfo ``max_request_bytes``,
    asked once, before the first request) raise
    :class:`~ccqd_client.protocol.RequestTooLarge` unsent, rather than
    meeting ``too_large`` or, far over the limit, a timeout. Servers that
    advertise no limit get every request, as do :meth:`call_raw`'s bytes."""

    def __init__(self, session: zenoh.Session, server_id: str, timeout: float = 10.0):
        if not p.valid_id(server_id):
            raise ValueError(f"invalid server id {server_id!r}")
        self.server_id = server_id
        self.session = session  # kept alive: EnvClient(open_session(...), id) works on its own
        self._c = _Caller(session, {op: p.env_key(server_id, op) for op in p.ENV_OPS}, timeout)
        # The action dtype of each session this client opened ("i64": discrete).
        self._action_dtypes: Dict[int, str] = {}
        # The server's max_request_bytes once a ServerInfo told it (None: not
        # advertised); _limit_known is False until a ServerInfo came.
        self._request_limit: Optional[int] = None
        self._limit_known = False

    def call_raw(self, op: str, payload: bytes) -> bytes:
        """Sends raw bytes, unchecked (for tests of a server's bad input)."""
        return self._c.call_raw(op, payload)

    def info(self) -> Dict[str, Any]:
        """The server's ServerInfo; its ``max_request_bytes`` (where it has
        one) becomes the limit this client checks requests against."""
        info = self._c.call("spec", {})
        limit = info.get("max_request_bytes") if isinstance(info, dict) else None
        if limit is not None and not p.is_uint(limit):
            raise p.ProtocolError(
                "malformed",
                f"{self.server_id}'s ServerInfo has max_request_bytes {limit!r}, not an unsigned integer",
            )
        self._request_limit, self._limit_known = limit, True
        return info

    @property
    def request_limit(self) -> Optional[int]:
        """The largest request (encoded bytes) the server answers, from its
        ServerInfo (asked the first time); None where it advertises none."""
        if not self._limit_known:
            try:
                self.info()
            except p.RemoteError:
                # No ServerInfo (a foreign server's error reply): nothing to
                # check against; the requests themselves meet the server's answer.
                self._limit_known = True
        return self._request_limit

    def _call(self, op: str, msg: Dict[str, Any]) -> Any:
        return self._c.call(op, msg, self.request_limit)

    def task(self, name: str) -> Dict[str, Any]:
        for t in self.info()["tasks"]:
            if t["name"] == name:
                return t
        raise p.RemoteError("unknown_task", f"{self.server_id} does not serve {name}")

    def open(
        self,
        task: str,
        num_envs: int,
        seed: int = 0,
        episode_len: Optional[int] = None,
        autoreset: str = "disabled",
    ) -> Dict[str, Any]:
        opened = self._call(
            "open",
            {
                "task": task,
                "num_envs": int(num_envs),
                "seed": int(seed),
                "episode_len": None if episode_len is None else int(episode_len),
                "autoreset": autoreset,
            },
        )
        self._action_dtypes[opened["session_id"]] = opened["spec"]["action_space"]["dtype"]
        return opened

    def reset(self, session_id: int, seeds: Optional[Sequence[int]] = None):
        """``(observations [n, obs_dim], features [n, desc_dim])``."""
        r = self._call(
            "reset",
            {
                "session_id": int(session_id),
                "seeds": None if seeds is None else [int(s) for s in seeds],
            },
        )
        return p.decode_array(r["observations"]), p.decode_array(r["features"])

    def step(self, session_id: int, actions) -> Dict[str, np.ndarray]:
        """Keys: observations, rewards, terminated, truncated, features, active, unstable.
        Actions travel as the session's task takes them: i64 indices for a
        discrete action space, f32 otherwise (sessions this client did not
        open: f32)."""
        a = np.asarray(actions)
        dtype = "i64" if self._action_dtypes.get(int(session_id)) == "i64" else "f32"
        r = self._call(
            "step",
            {"session_id": int(session_id), "actions": p.encode_array(a, dtype)},
        )
        return {k: p.decode_array(v) for k, v in r.items()}

    def close(self, session_id: int) -> Dict[str, Any]:
        self._action_dtypes.pop(int(session_id), None)
        return self._call("close", {"session_id": int(session_id)})

    def rollout(
        self,
        task: str,
        layout: Sequence[int],
        params,
        seeds: Sequence[int],
        episode_len: Optional[int] = None,
        transitions: bool = False,
    ) -> Dict[str, Any]:
        """Whole episodes run by the server: policy ``k`` (row ``k`` of
        ``params [n, num_params]``, the protocol's MLP layout) from reset
        seed ``seeds[k]``. Keys: fitness, descriptors, env_steps, unstable,
        and transitions (a dict of arrays, or None)."""
        r = self._call(
            "rollout",
            {
                "task": task,
                "layout": [int(s) for s in layout],
                "params": p.encode_array(np.atleast_2d(params), "f32"),
                "seeds": [int(s) for s in seeds],
                "episode_len": None if episode_len is None else int(episode_len),
                "transitions": bool(transitions),
            },
        )
        out = {k: p.decode_array(r[k]) for k in ("fitness", "descriptors", "env_steps", "unstable")}
        t = r.get("transitions")
        out["transitions"] = None if t is None else {k: p.decode_array(v) for k, v in t.items()}
        return out


def _selector(cell: Optional[int], nearest, best: bool):
    chosen = sum(x is not None and x is not False for x in (cell, nearest, best or None))
    if chosen > 1:
        raise ValueError("choose one of cell, nearest, best")
    if cell is not None:
        return {"cell": int(cell)}
    if nearest is not None:
        return {"nearest": [float(v) for v in nearest]}
    return "best"


class PolicyClient:
    """A blocking client of a run's policy service (``ccqd serve RUN_DIR``)."""

    def __init__(self, session: zenoh.Session, run_id: str, timeout: float = 10.0):
        if not p.valid_id(run_id):
            raise ValueError(f"invalid run id {run_id!r}")
        self.run_id = run_id
        self.session = session  # kept alive: PolicyClient(open_session(...), id) works on its own
        # list, params and act only read: resent while the service is not yet routed to.
        self._c = _Caller(
            session,
            {op: p.policy_key(run_id, op) for op in p.POLICY_OPS},
            timeout,
            resend_unrouted=True,
        )

    def list(self) -> Dict[str, Any]:
        """run_id, task, layout (an MLP's sizes), network (the policy network,
        ``{"kind": "mlp", "sizes"}`` or ``{"kind": "conv", ...}``), num_cells,
        generation and elites (cell, descriptor, fitness, reset_seed: the seed
        of the episode that scored it)."""
        return self._c.call("list", {})

    def params(self, cell: Optional[int] = None, nearest=None, best: bool = False):
        """``(elite info, layout, params as a float32 array)``; with no choice,
        the best. ``layout`` is an MLP's sizes (empty for a conv policy,
        whose network ``list()["network"]`` describes)."""
        r = self._c.call("params", {"elite": _selector(cell, nearest, best)})
        return r["elite"], r["layout"], p.decode_array(r["params"])

    def act(self, observations, cell: Optional[int] = None, nearest=None, best: bool = False):
        """``(actions, elite info)`` computed by the service: ``[n, act_dim]``
        float32 for an MLP, ``[n, 1]`` int64 action indices for a conv policy.

        Observations are ``[obs_dim]`` or ``[n, obs_dim]``; a conv policy's
        frames may also come as ``[C, H, W]`` or ``[n, C, H, W]``, and travel
        as u8 when they are uint8 (a quarter of f32's bytes).

        An empty batch (``n`` of 0) gives ``[0, act_dim]`` actions (``[0, 1]``
        for a conv policy) and the elite the selector picks: the service acts
        on one or more rows, so the client asks it about one row of zeros, and
        a wrong ``obs_dim`` or selector fails as for any batch."""
        obs = np.asarray(observations)
        if obs.ndim == 0:
            raise ValueError("observations are [obs_dim] or [n, obs_dim] (frames: [C, H, W] or [n, C, H, W]), not a scalar")
        frames = obs.dtype == np.uint8
        if not frames:
            obs = obs.astype(np.float32)
        if obs.ndim == 1 or obs.ndim == 3:
            obs = obs[None]
        n = obs.shape[0]
        obs = obs.reshape(n, int(np.prod(obs.shape[1:])))
        if n == 0:
            obs = np.zeros((1, obs.shape[1]), obs.dtype)
        r = self._c.call(
            "act",
            {
                "elite": _selector(cell, nearest, best),
                "observations": p.encode_array(obs, "u8" if frames else "f32"),
            },
        )
        actions = p.decode_array(r["actions"])
        return (actions[:0] if n == 0 else actions), r["elite"]


def mlp_forward(layout: Sequence[int], params: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """The policy MLP in numpy (``tanh`` after every layer), for offline use
    of fetched parameters; matches the service to about 1e-6."""
    x = np.asarray(obs, dtype=np.float32)
    off = 0
    for i, o in zip(layout[:-1], layout[1:]):
        w = params[off : off + i * o].reshape(i, o)
        b = params[off + i * o : off + i * o + o]
        x = np.tanh(x @ w + b)
        off += i * o + o
    return x
