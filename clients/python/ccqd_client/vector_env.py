"""A served env as Gymnasium environments.

* :class:`RemoteVectorEnv`: a ``gymnasium.vector.VectorEnv`` over one
  remote session of ``num_envs`` envs, stepped in one request per step.
  Autoreset follows the Gymnasium mode named in ``metadata["autoreset_mode"]``:
  ``NEXT_STEP`` (Gymnasium's default; the server's ``next_step``) or
  ``DISABLED`` (the server's ``disabled``: a finished env is not simulated
  again until the next reset).
* :class:`RemoteEnv`: one env (a session of 1, no autoreset), a
  ``gymnasium.Env`` that passes ``gymnasium.utils.env_checker.check_env``.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .net import EnvClient

_MODES = {AutoresetMode.NEXT_STEP: "next_step", AutoresetMode.DISABLED: "disabled"}


def box(space: Dict[str, Any]) -> gym.spaces.Space:
    """A protocol BoxSpace as a Gymnasium space: a float32 Box, a uint8 Box
    (images) or, for a discrete (``i64``) space of ``n`` actions, ``Discrete(n)``."""
    shape = tuple(space["shape"])
    dtype = space.get("dtype", "f32")
    if dtype == "i64":
        return gym.spaces.Discrete(int(space["high"][0]) + 1)
    np_dtype = np.uint8 if dtype == "u8" else np.float32
    low = np.asarray(space["low"], dtype=np.float64).reshape(shape).astype(np_dtype)
    high = np.asarray(space["high"], dtype=np.float64).reshape(shape).astype(np_dtype)
    return gym.spaces.Box(low=low, high=high, shape=shape, dtype=np_dtype)


def _actions(space: gym.spaces.Space, actions, n: int) -> np.ndarray:
    """Actions as the protocol's ``[n, act_dim]``: i64 indices for a discrete space."""
    if isinstance(space, gym.spaces.Discrete):
        return np.asarray(actions, dtype=np.int64).reshape(n, 1)
    return np.asarray(actions, dtype=np.float32).reshape(n, -1)


def _seeds(seed, n: int):
    if seed is None:
        return None
    if isinstance(seed, int):
        return [seed + i for i in range(n)]
    seeds = [int(s) for s in seed]
    if len(seeds) != n:
        raise ValueError(f"{len(seeds)} seeds for {n} envs")
    return seeds


class RemoteVectorEnv(VectorEnv):
    """``num_envs`` envs of ``task`` on a remote server, as a vector env."""

    def __init__(
        self,
        client: EnvClient,
        task: str,
        num_envs: int,
        seed: int = 0,
        episode_len: Optional[int] = None,
        autoreset_mode: AutoresetMode = AutoresetMode.NEXT_STEP,
    ):
        if autoreset_mode not in _MODES:
            raise ValueError(
                f"autoreset mode {autoreset_mode} is not served (NEXT_STEP or DISABLED)"
            )
        self.client = client
        opened = client.open(task, num_envs, seed, episode_len, _MODES[autoreset_mode])
        self.session_id = opened["session_id"]
        self.task_spec = opened["spec"]
        self.episode_len = opened["episode_len"]
        self.num_envs = num_envs
        self.metadata = {"autoreset_mode": autoreset_mode}
        self.render_mode = None
        self.single_observation_space = box(self.task_spec["observation_space"])
        self.single_action_space = box(self.task_spec["action_space"])
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._closed_session = False

    def reset(self, *, seed=None, options: Optional[Dict[str, Any]] = None):
        """Resets every env; an int seed gives env ``i`` the seed ``seed + i``.
        Returns ``(observations [n, *shape], {"features": [n, desc_dim]})``."""
        if options and "reset_mask" in options and not np.all(options["reset_mask"]):
            raise NotImplementedError("the protocol resets whole sessions; reset_mask must be all True")
        if seed is not None:
            self._np_random_seed = seed if isinstance(seed, int) else None
        obs, features = self.client.reset(self.session_id, _seeds(seed, self.num_envs))
        return self._obs(obs), {"features": features}

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        """The protocol's flat ``[n, obs_dim]`` observations in the space's shape."""
        return obs.reshape((self.num_envs,) + self.single_observation_space.shape)

    def step(self, actions):
        """One request for all envs: ``(obs, rewards, terminations, truncations,
        infos)`` with infos ``features`` (state before the step), ``active``
        and ``unstable``."""
        a = _actions(self.single_action_space, actions, self.num_envs)
        r = self.client.step(self.session_id, a)
        infos = {"features": r["features"], "active": r["active"], "unstable": r["unstable"]}
        return self._obs(r["observations"]), r["rewards"], r["terminated"], r["truncated"], infos

    def close_extras(self, **kwargs):
        if not self._closed_session:
            self._closed_session = True
            try:
                self.client.close(self.session_id)
            except Exception:
                pass  # the server may be gone or have expired the session


class RemoteEnv(gym.Env):
    """One env of ``task`` on a remote server, as a Gymnasium env."""

    metadata = {"render_modes": []}

    def __init__(self, client: EnvClient, task: str, seed: int = 0, episode_len: Optional[int] = None):
        self.client = client
        opened = client.open(task, 1, seed, episode_len, "disabled")
        self.session_id = opened["session_id"]
        self.task_spec = opened["spec"]
        self.observation_space = box(self.task_spec["observation_space"])
        self.action_space = box(self.task_spec["action_space"])
        self._open = True

    def reset(self, *, seed: Optional[int] = None, options=None):
        super().reset(seed=seed)
        # Unseeded resets draw the env's next seed from its own generator, so
        # a seeded reset makes every later reset reproducible too.
        s = seed if seed is not None else int(self.np_random.integers(0, 2**63 - 1))
        obs, features = self.client.reset(self.session_id, [s])
        return obs[0].reshape(self.observation_space.shape), {"features": features[0]}

    def step(self, action):
        a = _actions(self.action_space, action, 1)
        r = self.client.step(self.session_id, a)
        info = {"features": r["features"][0], "unstable": bool(r["unstable"][0])}
        return (
            r["observations"][0].reshape(self.observation_space.shape),
            float(r["rewards"][0]),
            bool(r["terminated"][0]),
            bool(r["truncated"][0]),
            info,
        )

    def close(self):
        if self._open:
            self._open = False
            try:
                self.client.close(self.session_id)
            except Exception:
                pass
