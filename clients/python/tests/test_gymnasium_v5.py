"""The built-in tasks step as Gymnasium's own v5 envs do, along whole
trajectories: the Rust example ``trajectory`` prints episodes of a task under
random actions with each episode's exact start state; Gymnasium's env is put
in that state and given the same actions, and every observation, reward and
termination must agree to float32 rounding.

The tasks' rewards are the algorithm spec's, built from Gymnasium's terms
(its ``info``): the healthy bonus is paid on the terminating step too, and
Humanoid has no contact cost and the spec's healthy range (0.8, 2.1), given
to Gymnasium as its ``healthy_z_range``."""

import json
import subprocess

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

from conftest import BIN  # noqa: E402

# task -> (Gymnasium id, its keyword arguments, our reward from its info)
ROBOTS = {
    "hopper_uni": ("Hopper-v5", {}, lambda i: i["reward_forward"] + i["reward_ctrl"] + 1.0),
    "walker2d_uni": ("Walker2d-v5", {}, lambda i: i["reward_forward"] + i["reward_ctrl"] + 1.0),
    "halfcheetah_uni": ("HalfCheetah-v5", {}, lambda i: i["reward_forward"] + i["reward_ctrl"]),
    "ant_uni": (
        "Ant-v5",
        {},
        lambda i: i["reward_forward"] + i["reward_ctrl"] + i["reward_contact"] + 1.0,
    ),
    "humanoid_uni": (
        "Humanoid-v5",
        {"healthy_z_range": (0.8, 2.1)},
        lambda i: i["reward_forward"] + i["reward_ctrl"] + 5.0,
    ),
}

EPISODES, STEPS = 3, 200


def trajectories(task):
    exe = BIN / "examples" / "trajectory"
    if not exe.exists():
        pytest.fail(f"{exe} missing: `cargo test --workspace` builds the examples (or set CCQD_BIN_DIR)")
    out = subprocess.run(
        [str(exe), task, str(EPISODES), str(STEPS)], check=True, capture_output=True, text=True, timeout=300
    ).stdout
    return [json.loads(line) for line in out.splitlines()]


def same_f32(ours, theirs, what):
    ours = np.asarray(ours, dtype=np.float32)
    theirs = np.asarray(theirs, dtype=np.float64).astype(np.float32)
    assert ours.shape == theirs.shape, f"{what}: shape {ours.shape} against Gymnasium's {theirs.shape}"
    # One float32 rounding of the same double on either side, at most.
    tol = np.spacing(np.abs(theirs)) + np.float32(1e-30)
    bad = np.flatnonzero(np.abs(ours - theirs) > tol)
    assert bad.size == 0, (
        f"{what}: {bad.size} of {ours.size} elements differ, first at {bad[0]}: "
        f"ours {ours[bad[0]]!r}, Gymnasium's {theirs[bad[0]]!r}"
    )


@pytest.mark.parametrize("task", sorted(ROBOTS))
def test_trajectories_match_gymnasium_v5(task):
    gym_id, kwargs, reward_of = ROBOTS[task]
    env = gym.make(gym_id, **kwargs).unwrapped
    steps_checked = 0
    for e, ep in enumerate(trajectories(task)):
        env.reset(seed=e)
        env.set_state(np.array(ep["qpos"]), np.array(ep["qvel"]))
        same_f32(ep["obs"], env._get_obs(), f"{task} episode {e} reset")
        for k, step in enumerate(ep["steps"]):
            assert not step["unstable"], f"{task} episode {e} step {k}: unstable physics"
            obs, _, terminated, _, info = env.step(np.array(step["action"], dtype=np.float64))
            where = f"{task} episode {e} step {k}"
            same_f32(step["obs"], obs, f"{where} observation")
            want = reward_of(info)
            assert abs(step["reward"] - want) <= 1e-6 * max(1.0, abs(want)), (
                f"{where}: reward {step['reward']!r}, Gymnasium's terms give {want!r}"
            )
            assert step["terminated"] == terminated, f"{where}: terminated {step['terminated']}, Gymnasium {terminated}"
            last = k == len(ep["steps"]) - 1
            assert step["truncated"] == (last and not terminated and len(ep["steps"]) == STEPS), where
            steps_checked += 1
    env.close()
    assert steps_checked >= EPISODES * 10, f"{task}: only {steps_checked} steps compared"
