"""Serve your own simulator: any Gymnasium environment (many copies of it)
as an env server speaking protocol v1, so the Rust optimizer trains against
it unchanged (``ccqd run --env-server tcp/HOST:PORT --task NAME``).

>>> server = serve(make_env, spec, features, server_id="my-sim")   # doctest: +SKIP
>>> server.wait()                                                  # doctest: +SKIP

``features(env, obs, info)`` returns the descriptor features of the env's
current state (``desc_dim`` finite floats), e.g. foot contacts read from
MuJoCo's contact list, a body's xy, or any named quantities (see
:func:`ccqd_client.protocol.descriptor_spec` for how the optimizer
aggregates them). The server clips them to the descriptor's ``[low, high]``.

Failures of the user's code never stop the server. They are logged, with
the traceback, to the ``ccqd_client.server`` logger (on stderr even where
no logging is configured, through :mod:`logging`'s last-resort handler)
and answered with a typed error reply:

* ``features`` raising, returning the wrong number of values or a
  non-finite value, ``env.reset`` raising, or ``make_env`` raising: the
  request fails with code ``internal`` and a message naming the env (and
  the feature); the session then needs a reset before it steps again.
* ``env.step`` raising or returning a non-finite observation or reward:
  the physics failed, as the protocol's ``unstable`` (the env ends with
  ``terminated`` set, reward 0 and its last good observation); the request
  succeeds.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from . import protocol as p
from .net import open_session

Features = Callable[[Any, np.ndarray, Dict[str, Any]], Sequence[float]]

logger = logging.getLogger("ccqd_client.server")


def _user_error(what: str, e: BaseException) -> p.ProtocolError:
    """An ``internal`` error for the user's ``what`` raising ``e`` (raise it
    ``from e``, so the log shows the user's traceback)."""
    return p.ProtocolError("internal", f"{what} raised {type(e).__name__}: {e}")


class _Session:
    def __init__(self, envs, spec, features: Features, seed: int, episode_len: int, autoreset: str):
        self.envs = envs
        self.spec = spec
        self.features_fn = features
        self.n = len(envs)
        self.seed = seed
        self.episode_len = episode_len
        self.autoreset = autoreset
        self.obs_dim = int(np.prod(spec["observation_space"]["shape"]))
        self.act_dim = int(np.prod(spec["action_space"]["shape"]))
        # Observations travel in their space's dtype: f32 vectors or u8 images.
        self.obs_dtype = spec["observation_space"]["dtype"]
        # Discrete actions: one i64 index per env, in [0, high].
        self.discrete = spec["action_space"]["dtype"] == "i64"
        self.desc_dim = int(spec["descriptor"]["dim"])
        self.desc_low = np.asarray(spec["descriptor"]["low"], dtype=np.float64)
        self.desc_high = np.asarray(spec["descriptor"]["high"], dtype=np.float64)
        self.desc_names = list(spec["descriptor"]["names"])
        self.low = np.asarray(spec["action_space"]["low"], dtype=np.float64)
        self.high = np.asarray(spec["action_space"]["high"], dtype=np.float64)
        self.obs = np.zeros((self.n, self.obs_dim), p.numpy_dtype(self.obs_dtype))
        self.features = np.zeros((self.n, self.desc_dim), np.float32)
        self.steps = np.zeros(self.n, np.int64)
        self.done = np.zeros(self.n, bool)  # finished (disabled) or awaiting autoreset (next_step)
        self.term = np.zeros(self.n, bool)
        self.trunc = np.zeros(self.n, bool)
        self.was_reset = False
        self.first_reset = True
        self.lock = threading.Lock()
        self.last_used = time.monotonic()

    def _feats(self, i: int, obs, info) -> np.ndarray:
        """Env ``i``'s features: checked (count, finite) and clipped to the bounds."""
        try:
            raw = self.features_fn(self.envs[i], obs, info)
            f = np.asarray(raw, dtype=np.float64).reshape(-1)
        except Exception as e:
            raise _user_error(f"features() for env {i}", e) from e
        if f.shape != (self.desc_dim,):
            raise p.ProtocolError(
                "internal",
                f"features() returned {f.shape[0]} values for env {i}; the descriptor has "
                f"{self.desc_dim} ({', '.join(map(repr, self.desc_names))})",
            )
        bad = np.flatnonzero(~np.isfinite(f))
        if bad.size:
            j = int(bad[0])
            raise p.ProtocolError(
                "internal",
                f"features() returned {f[j]} for feature {self.desc_names[j]!r} of env {i}; "
                "features() must return finite values",
            )
        # As the Rust server does: every step's features within the descriptor's bounds.
        return np.clip(f, self.desc_low, self.desc_high).astype(np.float32)

    def _flat_obs(self, i: int, obs) -> np.ndarray:
        """Env ``i``'s observation, row-major, in the space's dtype; an
        ``internal`` error if it does not fit the space (a u8 space takes
        integers in [0, 255] only: nothing is silently cast)."""
        flat = np.asarray(obs).reshape(-1)
        if flat.size != self.obs_dim:
            raise p.ProtocolError(
                "internal",
                f"env {i} returned an observation of {flat.size} values; the task's observation space has {self.obs_dim}",
            )
        if self.obs.dtype == np.uint8 and flat.dtype != np.uint8:
            whole = np.isfinite(flat) & (flat >= 0) & (flat <= 255) & (flat == np.round(flat))
            if not np.all(whole):
                j = int(np.flatnonzero(~whole)[0])
                raise p.ProtocolError(
                    "internal",
                    f"env {i} returned {flat[j]} at index {j} of an observation of a u8 space "
                    "(integers in [0, 255] expected)",
                )
        return flat.astype(self.obs.dtype, copy=False)

    def _reset_one(self, i: int, seed: Optional[int]):
        try:
            obs, info = self.envs[i].reset(seed=seed)
        except Exception as e:
            raise _user_error(f"env.reset() of env {i}", e) from e
        self.obs[i] = self._flat_obs(i, obs)
        self.features[i] = self._feats(i, obs, info)
        self.steps[i] = 0
        self.done[i] = self.term[i] = self.trunc[i] = False

    def reset(self, seeds: Optional[List[int]]):
        # Cleared first: a reset that fails part way leaves the session to be reset again.
        self.was_reset = False
        for i in range(self.n):
            if seeds is not None:
                s = int(seeds[i])
            elif self.first_reset:
                # Env i's stream derives from (session seed, i).
                s = int(np.random.SeedSequence([self.seed, i]).generate_state(1, np.uint64)[0])
            else:
                s = None  # continue the env's own stream
            self._reset_one(i, s)
        self.first_reset = False
        self.was_reset = True
        return {
            "observations": p.encode_array(self.obs, self.obs_dtype),
            "features": p.encode_array(self.features, "f32"),
        }

    def step(self, actions: np.ndarray):
        n = self.n
        rewards = np.zeros(n, np.float64)
        active = np.zeros(n, bool)
        unstable = np.zeros(n, bool)
        feats_before = self.features.copy()
        if self.discrete:
            a = actions  # checked: integers within the bounds
        else:
            a = np.clip(actions.astype(np.float64), self.low, self.high)
        for i in range(n):
            if self.done[i]:
                if self.autoreset == "next_step":
                    self._reset_one(i, None)
                    feats_before[i] = self.features[i]
                continue
            try:
                action = int(a[i, 0]) if self.discrete else a[i].astype(np.float32)
                obs, r, term, trunc, info = self.envs[i].step(action)
                raw = np.asarray(obs).reshape(-1)
                bad = not (np.all(np.isfinite(raw)) and np.isfinite(r))
            except Exception:
                # A failing simulator is the protocol's unstable physics; the
                # request goes on, and the server's operator sees why.
                logger.warning(
                    "env.step() of env %d raised; the env ends as unstable (terminated, reward 0)",
                    i,
                    exc_info=True,
                )
                obs, r, term, trunc, info, bad = self.obs[i], 0.0, True, False, {}, True
            active[i] = True
            self.steps[i] += 1
            if bad:
                unstable[i], term, r = True, True, 0.0
            else:
                # Outside the try: an observation not fitting the space is the
                # user's bug (an internal error), not unstable physics.
                self.obs[i] = self._flat_obs(i, obs)
                # features() sees the observation as it travels (flat, the space's dtype).
                self.features[i] = self._feats(i, self.obs[i].copy(), info)
            trunc = bool(trunc) or (not term and self.steps[i] >= self.episode_len)
            rewards[i] = float(r)
            self.term[i], self.trunc[i] = bool(term), trunc
            if term or trunc:
                self.done[i] = True
        # Envs not simulated keep their last flags (disabled) or report none (autoreset).
        term = self.term.copy()
        trunc = self.trunc.copy()
        if self.autoreset == "next_step":
            term[~active] = False
            trunc[~active] = False
        return {
            "observations": p.encode_array(self.obs, self.obs_dtype),
            "rewards": p.encode_array(rewards, "f64"),
            "terminated": p.encode_array(term, "bool"),
            "truncated": p.encode_array(trunc, "bool"),
            "features": p.encode_array(feats_before, "f32"),
            "active": p.encode_array(active, "bool"),
            "unstable": p.encode_array(unstable, "bool"),
        }

    def close(self):
        for e in self.envs:
            _close_quietly(e)


def _close_quietly(env):
    try:
        env.close()
    except Exception:
        logger.warning("env.close() raised", exc_info=True)


class EnvServer:
    """The service: sessions of one or more tasks, answered over zenoh."""

    def __init__(
        self,
        tasks: Dict[str, tuple],
        server_id: str,
        session,
        max_envs: int = 4096,
        idle_timeout: float = 600.0,
        max_request_bytes: int = 64 << 20,
    ):
        if not p.valid_id(server_id):
            raise ValueError(f"invalid server id {server_id!r}")
        if not p.is_uint(max_request_bytes) or max_request_bytes < 1:
            raise ValueError(f"max_request_bytes {max_request_bytes!r} must be an integer >= 1")
        for name, (_, spec, _) in tasks.items():
            if spec.get("name") != name:
                raise ValueError(f"task {name!r} has a spec named {spec.get('name')!r}")
            d = spec["descriptor"]
            p.descriptor_spec(d["kind"], d["low"], d["high"], d["names"], d.get("dim"))
            p.check_space(spec["observation_space"], "observation")
            p.check_space(spec["action_space"], "action")
        self.tasks = tasks  # name -> (make_env, spec, features)
        self.server_id = server_id
        self.max_envs = max_envs
        self.idle_timeout = idle_timeout
        self.max_request_bytes = max_request_bytes
        self._sessions: Dict[int, _Session] = {}
        self._reserved = 0  # envs of sessions being opened
        self._next_id = 1
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.zenoh = session
        self._queryables = [
            session.declare_queryable(p.env_key(server_id, op), self._callback(op))
            for op in p.ENV_OPS
        ]
        self._token = session.liveliness().declare_token(p.env_alive_key(server_id))
        self._janitor = threading.Thread(target=self._expire, daemon=True)
        self._janitor.start()

    # -- transport-free core -------------------------------------------------
    def handle(self, op: str, payload: bytes) -> bytes:
        """Request bytes to reply bytes; every failure is a typed error reply."""
        try:
            if len(payload) > self.max_request_bytes:
                raise p.ProtocolError(
                    "too_large",
                    f"request of {len(payload)} bytes exceeds this server's limit of {self.max_request_bytes}",
                )
            req = p.decode_request(payload)
            return p.ok(getattr(self, f"_{op}")(req))
        except p.ProtocolError as e:
            if e.code == "internal":
                # The user's code failed: the operator needs it more than the client.
                logger.error(
                    "%s: %s request failed: %s", self.server_id, op, e.message,
                    exc_info=e if e.__cause__ is not None else None,
                )
            return p.error(e.code, e.message)
        except Exception as e:  # a bug or a failing simulator: not the client's fault
            logger.exception("%s: %s request failed", self.server_id, op)
            return p.error("internal", f"internal error answering {op}: {type(e).__name__}: {e}")

    def _rollout(self, req):
        # Server-side rollouts need the protocol's reference MLP arithmetic to
        # match the optimizer bit for bit; this server leaves them to
        # ccqd-envserver, and optimizers fall back to step-by-step here.
        raise p.ProtocolError(
            "unsupported",
            "this Python server runs no server-side rollouts; use open/reset/step",
        )

    def _live_envs(self) -> int:
        return sum(s.n for s in self._sessions.values())

    def _spec(self, req):
        return {
            "server_id": self.server_id,
            "protocol_version": p.PROTOCOL_VERSION,
            "tasks": [spec for (_, spec, _) in self.tasks.values()],
            "max_envs": self.max_envs,
            "live_envs": self._live_envs(),
            "threads": 1,
            # Clients refuse larger requests before sending them.
            "max_request_bytes": self.max_request_bytes,
        }

    def _open(self, req):
        task = req.get("task")
        if task not in self.tasks:
            raise p.ProtocolError("unknown_task", f"no task {task!r} on {self.server_id} (serves {sorted(self.tasks)})")
        n = req.get("num_envs")
        if not isinstance(n, int) or n < 1:
            raise p.ProtocolError("invalid_value", "num_envs must be at least 1")
        autoreset = req.get("autoreset", "disabled") or "disabled"
        if autoreset not in ("disabled", "next_step"):
            raise p.ProtocolError("malformed", f"autoreset {autoreset!r}: disabled or next_step")
        make_env, spec, features = self.tasks[task]
        episode_len = req.get("episode_len")
        if episode_len is None:
            episode_len = spec["default_episode_len"]
        if not p.is_uint(episode_len) or episode_len < 1:
            raise p.ProtocolError("invalid_value", f"episode_len {episode_len!r}: an integer >= 1, or absent")
        seed = req.get("seed", 0)
        if not p.is_uint(seed):
            raise p.ProtocolError("invalid_value", f"seed {seed!r}: an unsigned integer")
        with self._lock:
            if self._live_envs() + self._reserved + n > self.max_envs:
                raise p.ProtocolError(
                    "too_many_envs",
                    f"{n} more envs would exceed this server's cap of {self.max_envs} ({self._live_envs()} live)",
                )
            # Counted against the cap while the envs are built (which may be slow).
            self._reserved += n
            sid = self._next_id
            self._next_id += 1
        try:
            envs = []
            try:
                for _ in range(n):
                    envs.append(make_env())
            except Exception as e:
                for env in envs:
                    _close_quietly(env)
                raise _user_error("make_env()", e) from e
            s = _Session(envs, spec, features, seed, episode_len, autoreset)
            with self._lock:
                self._sessions[sid] = s
        finally:
            with self._lock:
                self._reserved -= n
        return {"session_id": sid, "spec": spec, "num_envs": n, "episode_len": int(episode_len), "autoreset": autoreset}

    def _session(self, req) -> _Session:
        sid = req.get("session_id")
        with self._lock:
            s = self._sessions.get(sid)
        if s is None:
            raise p.ProtocolError("unknown_session", f"no session {sid} (never opened, closed, or expired)")
        s.last_used = time.monotonic()
        return s

    def _reset(self, req):
        s = self._session(req)
        seeds = req.get("seeds")
        if seeds is not None and (not isinstance(seeds, list) or len(seeds) != s.n or not all(map(p.is_uint, seeds))):
            raise p.ProtocolError("invalid_value", f"seeds must list {s.n} unsigned integers")
        with s.lock:
            return s.reset(seeds)

    def _step(self, req):
        s = self._session(req)
        if "actions" not in req:
            raise p.ProtocolError("malformed", "step needs actions")
        a = p.decode_array(req["actions"])
        if s.discrete:
            if a.dtype != np.int64:
                raise p.ProtocolError("invalid_shape", f"this task's actions are discrete: i64 indices, not {a.dtype}")
        elif a.dtype not in (np.float32, np.float64):
            raise p.ProtocolError("invalid_shape", f"actions must be f32 or f64, not {a.dtype}")
        if a.shape != (s.n, s.act_dim):
            raise p.ProtocolError("invalid_shape", f"actions have shape {list(a.shape)}, [{s.n}, {s.act_dim}] expected")
        if s.discrete:
            out = (a < 0) | (a > s.high)
            if np.any(out):
                i = int(np.flatnonzero(out.any(axis=1))[0])
                raise p.ProtocolError(
                    "invalid_value", f"action {int(a[i, 0])} of env {i} is not one of 0..{int(s.high[0])}"
                )
        elif not np.all(np.isfinite(a)):
            raise p.ProtocolError("invalid_value", "actions must be finite")
        with s.lock:
            if not s.was_reset:
                raise p.ProtocolError(
                    "bad_state", "step before a reset (none yet, or the last reset or step failed)"
                )
            try:
                return s.step(a)
            except Exception:
                s.was_reset = False  # some envs stepped, some not: only a reset makes sense now
                raise

    def _close(self, req):
        s = self._session(req)
        with self._lock:
            self._sessions.pop(req["session_id"], None)
        s.close()
        return {"session_id": req["session_id"], "num_envs": s.n}

    # -- transport -------------------------------------------------------------
    def _callback(self, op: str):
        # Replies go on this server's own key, never the query's (which may be
        # a wildcard such as ccqd/env/*/spec): zenoh's default consolidation
        # keeps one reply per key, so discovery still sees every server.
        own_key = p.env_key(self.server_id, op)

        def answer(query):
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                query.reply(own_key, self.handle(op, payload))
            except Exception:
                pass  # the client vanished; keep serving
            finally:
                # Finalize now: the client sees the reply once the query is
                # dropped, and a logged traceback (whose frames reach this
                # one) must not keep it alive until the client's timeout.
                query.drop()
        return answer

    def _expire(self):
        while not self._stop.wait(1.0):
            now = time.monotonic()
            with self._lock:
                stale = [k for k, s in self._sessions.items() if now - s.last_used > self.idle_timeout]
                gone = [self._sessions.pop(k) for k in stale]
            for s in gone:
                s.close()

    def wait(self):
        """Blocks until :meth:`close` (or the process ends)."""
        while not self._stop.wait(0.5):
            pass

    def close(self):
        self._stop.set()
        for q in self._queryables:
            q.undeclare()
        self._token.undeclare()
        with self._lock:
            sessions = list(self._sessions.values())
            self._sessions.clear()
        for s in sessions:
            s.close()


def serve(
    make_env: Callable[[], Any],
    spec: Dict[str, Any],
    features: Features,
    server_id: str = "py-env",
    listen: Sequence[str] = ("tcp/127.0.0.1:7457",),
    connect: Sequence[str] = (),
    config_file: Optional[str] = None,
    **limits,
) -> EnvServer:
    """Serves ``make_env()`` copies as task ``spec["name"]`` (see
    :func:`ccqd_client.protocol.task_spec`). ``limits``: ``max_envs``,
    ``idle_timeout`` (s), ``max_request_bytes`` (the largest request
    answered, in encoded bytes; advertised in the ServerInfo, so that
    clients refuse larger ones unsent)."""
    session = open_session(connect=connect, listen=listen, config_file=config_file)
    try:
        return EnvServer({spec["name"]: (make_env, spec, features)}, server_id, session, **limits)
    except BaseException:
        session.close()
        raise
