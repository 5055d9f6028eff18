#!/usr/bin/env python3
"""Seconds of QDax 0.5.0's PBT-ME training part on CPU: --agents SAC agents
(``qdax.baselines.sac_pbt.PBTSAC``, as ``PBTEmitter`` trains them) taking
--updates SAC updates each, for comparison with our Rust implementation
(``cargo bench -p ccqd-optimizer --bench training``, its PBT-ME table).

What is timed
    ``jax.jit(jax.vmap(k_updates))`` over the population, where ``k_updates``
    is ``jax.lax.scan`` of ``PBTSAC.update`` (one minibatch of --batch
    transitions from the agent's own replay buffer; temperature, critic and
    actor updates from the state before the step; a soft target update):
    exactly the update QDax's ``do_iteration_fn`` scans between env steps in
    ``PBTEmitter.state_update``.  The env steps themselves are left out: brax
    on CPU and our MuJoCo servers are different simulators, and the update is
    where PBT-ME's time goes.  Each agent's buffer holds --transitions random
    transitions of hopper's shapes (obs 11, action 3); optimiser states are
    initialised as state_update does before training.  The first call (XLA
    compile) is reported apart; the result is the median of --reps calls, each
    started after peerutil's ``wait_idle``.

Fixed settings (QDax's examples/pbt_me_sac.ipynb unless noted)
    actor and critics (256, 256) by default (--hidden), minibatch 256,
    tau 0.005, alpha_init 1.0, no observation normalisation, buffer 100 000,
    hyperparameters as sampled by PBTSAC.init (discount U(0.9, 1), the three
    rates U(3e-5, 3e-3), reward scaling U(0.1, 10)).

Example:
    /tmp/qdax-venv/bin/python qdax_pbt.py --agents 8 --updates 500 --json pbt.json
"""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import argparse
import json
import statistics
import sys
import time

# peerutil (wait_idle, CpuMonitor) from the shared peers' QDax folder: beside
# the checkout (../shared/peers/qdax), or where QDAX_PEERS says.
_REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.environ.get("QDAX_PEERS",
                                  os.path.join(_REPO, "..", "shared", "peers", "qdax")))

import jax
import jax.numpy as jnp

import qdax
from qdax.baselines.sac_pbt import PBTSAC, PBTSacConfig
from qdax.core.neuroevolution.buffers.buffer import Transition

from peerutil import CpuMonitor, wait_idle

OBS, ACT = 11, 3


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--agents", type=int, default=8)
    p.add_argument("--updates", type=int, default=500, help="SAC updates per agent")
    p.add_argument("--hidden", default="256,256", help="actor and critic hidden layers")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--transitions", type=int, default=5000, help="per agent's buffer")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the results here")
    return p.parse_args()


def main():
    args = parse_args()
    hidden = tuple(int(h) for h in args.hidden.split(","))
    print(f"qdax {getattr(qdax, '__version__', '?')} jax {jax.__version__} devices {jax.devices()}",
          flush=True)
    config = PBTSacConfig(batch_size=args.batch, episode_length=250, tau=0.005,
                          normalize_observations=False, alpha_init=1.0,
                          policy_hidden_layer_size=hidden,
                          critic_hidden_layer_size=hidden, fix_alpha=False)
    agent = PBTSAC(config=config, action_size=ACT)
    init_fn = agent.get_init_fn(population_size=args.agents, action_size=ACT,
                                observation_size=OBS, buffer_size=100_000)
    key = jax.random.key(args.seed)
    key, subkey = jax.random.split(key)
    training_states, replay_buffers = init_fn(subkey)

    n, p = args.transitions, args.agents
    keys = jax.random.split(key, 6)
    transitions = Transition(
        obs=jax.random.uniform(keys[0], (p, n, OBS), minval=-1.0, maxval=1.0),
        next_obs=jax.random.uniform(keys[1], (p, n, OBS), minval=-1.0, maxval=1.0),
        rewards=jax.random.uniform(keys[2], (p, n), minval=-1.0, maxval=3.0),
        dones=(jax.random.uniform(keys[3], (p, n)) < 0.01).astype(jnp.float32),
        truncations=jnp.zeros((p, n)),
        actions=jax.random.uniform(keys[4], (p, n, ACT), minval=-1.0, maxval=1.0),
    )
    replay_buffers = jax.vmap(lambda rb, t: rb.insert(t))(replay_buffers, transitions)
    training_states = jax.vmap(training_states.__class__.init_optimizers_states)(
        training_states)

    def k_updates(ts, rb):
        def body(carry, _):
            ts, rb = carry
            ts, rb, metrics = agent.update(ts, rb)
            return (ts, rb), metrics["critic_loss"]

        (ts, rb), losses = jax.lax.scan(body, (ts, rb), None, length=args.updates)
        return ts, losses

    train = jax.jit(jax.vmap(k_updates))
    t0 = time.perf_counter()
    out = train(training_states, replay_buffers)
    jax.block_until_ready(out)
    t_first = time.perf_counter() - t0
    print(f"{p} agents x {args.updates} SAC updates, hidden {hidden}: first call "
          f"(JIT compile + run) {t_first:.1f}s", flush=True)

    times = []
    for r in range(args.reps):
        wait_idle()
        with CpuMonitor() as cm:
            ts, losses = train(training_states, replay_buffers)
            jax.block_until_ready((ts, losses))
        times.append(cm.wall)
        print(f"  rep {r + 1}: {cm.wall:.3f}s (own cores {cm.own_cores:.2f}, foreign "
              f"{cm.foreign_cores:.2f}) last critic loss {float(losses[0, -1]):.4f}", flush=True)
    med = statistics.median(times)
    print(f"RESULT pbt-sac training: median {med:.3f} s for {p} x {args.updates} updates", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(agents=p, updates=args.updates, hidden=hidden, batch=args.batch,
                           transitions=n, compile_first_s=t_first, times=times,
                           median_s=med, jax=jax.__version__), f, indent=1)


if __name__ == "__main__":
    main()
