"""Serve Atari Pong (ALE through Gymnasium; ``ale-py`` ships the ROM) as
task ``pong``: image observations and discrete actions.

    python examples/serve_atari_pong.py --listen tcp/127.0.0.1:7458

Preprocessing is Gymnasium's usual Atari one: ``ALE/Pong-v5`` with its
sticky actions (repeat probability 0.25), ``AtariPreprocessing`` (frame
skip 4, the maximum of the last two frames, grayscale, 84x84, no no-op
starts) and ``FrameStackObservation`` (the last ``--frame-stack`` frames,
default 4). Observations travel as ``u8`` arrays of ``[K, 84, 84]`` (K
frames); the 6 actions (NOOP, FIRE, RIGHT, LEFT, RIGHTFIRE, LEFTFIRE) as
``i64`` indices.

The descriptor is the official CCQD code's for Pong (the paper gives
none): the fraction of the episode's steps whose previous action moved the
paddle (index 2 or more). The protocol's features are those of the state
before each step, so the first step counts the reset's "no action" and the
last action is not counted, as in that code. Fitness is the game score
summed over the episode (``episode_len`` 2000 steps by default, as there).

The official code differs in its preprocessing: one 84x84 frame
(``--frame-stack 1``), ALE's own frame skip without the two-frame maximum,
grayscale and a bilinear resize of its own, as floats in [0, 1] (here u8
frames, which the conv policy divides by 255). And in its QD offset: 22
per cell whatever the episode length, where the protocol's offset is per
step and must keep every episode's ``fitness + offset * episode_len`` at
0 or more at any length; this one gives 80 per cell at 2000 steps, so a
QD-score here is the official one plus 58 per filled cell.
"""

from __future__ import annotations

import argparse

import ale_py
import gymnasium as gym
from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

from ccqd_client import serve
from ccqd_client.protocol import discrete_space, image_space, task_spec

gym.register_envs(ale_py)

#: Per step, so that ``fitness + REWARD_OFFSET * episode_len >= 0`` at any
#: length: a game ends at -21, and a point takes more than 25 agent steps
#: (``tests/test_atari.py`` checks the bound on games of a random player and
#: of one that never moves).
REWARD_OFFSET = 0.04
#: Agent steps per episode, as the official code's Pong.
EPISODE_LEN = 2000
#: Seconds of game per agent step: 4 frames at 60 frames per second.
DT = 4 / 60


class LastAction(gym.Wrapper):
    """Remembers the last action taken (none after a reset: 0, NOOP)."""

    def __init__(self, env):
        super().__init__(env)
        self.last_action = 0

    def reset(self, **kwargs):
        self.last_action = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        self.last_action = int(action)
        return self.env.step(action)


def make_env(frame_stack: int = 4):
    env = gym.make("ALE/Pong-v5", frameskip=1)  # AtariPreprocessing skips the frames
    env = AtariPreprocessing(env, noop_max=0, frame_skip=4, screen_size=84, grayscale_obs=True)
    # Also for one frame: observations are always [frames, 84, 84].
    return LastAction(FrameStackObservation(env, stack_size=frame_stack))


def paddle_moved(env, obs, info):
    """1.0 when the last action moved the paddle (RIGHT, LEFT or with FIRE)."""
    return [1.0 if env.last_action >= 2 else 0.0]


def spec(name: str = "pong", episode_len: int = EPISODE_LEN, frame_stack: int = 4):
    env = make_env(frame_stack)
    shape = env.observation_space.shape
    n_actions = int(env.action_space.n)
    env.close()
    return task_spec(
        name=name,
        description="Atari Pong (ALE) served from Python; descriptor = fraction of paddle-moving actions",
        observation_space=image_space(shape),
        action_space=discrete_space(n_actions),
        descriptor={"kind": "mean", "dim": 1, "low": [0.0], "high": [1.0], "names": ["paddle_moved"]},
        reward_offset=REWARD_OFFSET,
        default_episode_len=episode_len,
        dt=DT,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", default="tcp/127.0.0.1:7458")
    ap.add_argument("--id", default="py-pong")
    ap.add_argument("--frame-stack", type=int, default=4, help="frames per observation (the official code: 1)")
    args = ap.parse_args()
    if args.frame_stack < 1:
        ap.error("--frame-stack must be at least 1")
    server = serve(
        lambda: make_env(args.frame_stack),
        spec(frame_stack=args.frame_stack),
        paddle_moved,
        server_id=args.id,
        listen=[args.listen],
    )
    print(f"serving pong as {args.id} on {args.listen}; Ctrl-C to stop", flush=True)
    try:
        server.wait()
    except KeyboardInterrupt:
        server.close()


if __name__ == "__main__":
    main()
