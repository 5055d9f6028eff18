"""Serve Gymnasium's own Hopper-v5 (gymnasium[mujoco]) as task ``gym_hopper``
for the Rust optimizer:

    python examples/serve_gymnasium_hopper.py --listen tcp/127.0.0.1:7457
    ccqd run --task gym_hopper --algo me --env-server tcp/127.0.0.1:7457 --budget 1e5

The descriptor is the fraction of steps the foot touches the floor, read
from MuJoCo's contact list (the same feature hopper_uni computes in Rust).
"""

import argparse

import gymnasium as gym
import numpy as np

from ccqd_client import serve
from ccqd_client.protocol import box_space, task_spec

# hopper_uni's offset (envserver/tasks/hopper_uni.toml): the healthy bonus
# minus the largest control cost, plus the backward speed it assumes.
REWARD_OFFSET = 1.003


def make_env():
    # Gymnasium's TimeLimit is 1000 steps; the session's episode_len truncates earlier.
    return gym.make("Hopper-v5")


def foot_contact(env, obs, info):
    """1.0 when the foot geom touches the floor in the current state."""
    model, data = env.unwrapped.model, env.unwrapped.data
    foot = model.geom("foot_geom").id
    floor = model.geom("floor").id
    for c in data.contact[: data.ncon]:
        if {int(c.geom1), int(c.geom2)} == {foot, floor}:
            return [1.0]
    return [0.0]


def spec(name="gym_hopper", episode_len=250):
    env = make_env()
    obs, act = env.observation_space, env.action_space
    dt = float(env.unwrapped.dt)
    env.close()
    return task_spec(
        name=name,
        description="Gymnasium Hopper-v5 served from Python; descriptor = foot contact",
        observation_space=box_space(np.full(obs.shape, -np.inf), np.full(obs.shape, np.inf)),
        action_space=box_space(act.low, act.high),
        descriptor={"kind": "feet_contact", "dim": 1, "low": [0.0], "high": [1.0], "names": ["foot_geom"]},
        reward_offset=REWARD_OFFSET,
        default_episode_len=episode_len,
        dt=dt,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", default="tcp/127.0.0.1:7457")
    ap.add_argument("--id", default="py-hopper")
    args = ap.parse_args()
    server = serve(make_env, spec(), foot_contact, server_id=args.id, listen=[args.listen])
    print(f"serving gym_hopper as {args.id} on {args.listen}; Ctrl-C to stop", flush=True)
    try:
        server.wait()
    except KeyboardInterrupt:
        server.close()


if __name__ == "__main__":
    main()
