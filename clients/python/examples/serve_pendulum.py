"""Serve Gymnasium's classic-control ``Pendulum-v1`` (no MuJoCo) as task
``pendulum`` for the Rust optimizer:

    python examples/serve_pendulum.py --listen tcp/127.0.0.1:7457
    ccqd run --task pendulum --algo pga-me --env-server tcp/127.0.0.1:7457 --budget 1e5

The descriptor is general (kind ``mean``): the episode's mean of
cos(theta) (1 upright, -1 hanging down) and of the angular velocity.
Actions are in [-1, 1] (the range of the optimizer's tanh policies),
rescaled to Pendulum's torque range [-2, 2].
"""

import argparse

import gymnasium as gym
import numpy as np

from ccqd_client import serve
from ccqd_client.protocol import box_space, task_spec

# Pendulum's reward is -(theta^2 + 0.1 theta_dot^2 + 0.001 u^2) with theta in
# [-pi, pi], |theta_dot| <= 8 and |u| <= 2, so every step's reward is at least
# -(pi^2 + 6.4 + 0.004) = -16.27360440109 (rounded up here), and
# fitness + REWARD_OFFSET * episode_len >= 0.
REWARD_OFFSET = 16.2736045
EPISODE_LEN = 200  # Pendulum-v1's own TimeLimit


def make_env():
    # The optimizer's policies end in tanh: actions in [-1, 1], rescaled here
    # to Pendulum's torque range [-2, 2] (the protocol clips, never rescales).
    one = np.ones(1, np.float32)
    return gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -one, one)


def features(env, obs, info):
    """cos(theta) and theta_dot of the current state (obs = [cos, sin, theta_dot])."""
    return [obs[0], obs[2]]


def spec(name="pendulum", episode_len=EPISODE_LEN):
    env = make_env()
    obs, act = env.observation_space, env.action_space
    dt = float(env.unwrapped.dt)
    env.close()
    return task_spec(
        name=name,
        description="Gymnasium Pendulum-v1 served from Python; descriptor = mean cos(theta), mean theta_dot",
        observation_space=box_space(obs.low, obs.high),
        action_space=box_space(act.low, act.high),
        descriptor={"kind": "mean", "low": [-1.0, -8.0], "high": [1.0, 8.0], "names": ["cos_theta", "theta_dot"]},
        reward_offset=REWARD_OFFSET,
        default_episode_len=episode_len,
        dt=dt,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", default="tcp/127.0.0.1:7457")
    ap.add_argument("--id", default="py-pendulum")
    args = ap.parse_args()
    server = serve(make_env, spec(), features, server_id=args.id, listen=[args.listen])
    print(f"serving pendulum as {args.id} on {args.listen}; Ctrl-C to stop", flush=True)
    try:
        server.wait()
    except KeyboardInterrupt:
        server.close()


if __name__ == "__main__":
    main()
