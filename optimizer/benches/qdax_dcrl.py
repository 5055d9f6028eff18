#!/usr/bin/env python3
"""Seconds per generation of QDax 0.5.0's DCRL-ME (and a plain MAP-Elites baseline
at the same batch) on CPU, for comparison against our Rust implementation
(``cargo bench -p ccqd-optimizer --bench training``, its DCRL-ME table).

Conventions are those of qdax_qdpg.py beside it (same flags where they apply,
same timing method, same JSON keys).

What one generation is
    One call of ``jax.jit(MAPElites.update)``: the emitter proposes --batch
    policies, each is rolled out for --episode-length steps of the brax env, the
    results go into the CVT repertoire, and the emitter state is updated.  For
    ``--algo dcrlme`` that update is DCRL-ME's training: the transitions, with
    their achieved and target descriptors, go into the replay buffer and the
    descriptor-conditioned critic and actor train for --critic-steps steps; the
    conditioned PG offspring (--pg-steps steps each) and the injected actors are
    made in the emit step of the next generation.  ``--algo me`` is MAP-Elites
    with isoline variation of the same --batch, so (dcrlme - me) is DCRL-ME's
    training part.  The first update is timed apart (it includes XLA
    compilation); the result is the median of --gens more, each started after
    peerutil's ``wait_idle`` and measured with its ``CpuMonitor``.

Fixed settings (QDax's DCRLMEConfig and examples/dcrlme.ipynb unless noted)
    env hopper_uni (brax v1 API), wrapped as the notebook wraps it: rewards
    offset by the task's reward offset and clipped at 0;
    policies: MLP with --hidden layers, tanh output, lecun_uniform;
    conditioned actor: MLPDC of the same layers; critic QModuleDC (256, 256);
    split of --batch (256): 1/2 isoline (iso 0.005, line 0.05), 1/4 conditioned
    PG, 1/4 actor injection; lengthscale 0.1; critic and actor lr 3e-4, policy
    (PG) lr --pg-lr (5e-3, the notebook's and ours); minibatch --minibatch (100);
    discount 0.99, reward scaling 1, noise 0.2 clipped at 0.5, tau 0.005,
    policy delay 2, replay buffer 1e6; CVT of --centroids from 50 000 samples.
"""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import argparse
import functools
import json
import statistics
import sys
import time

_REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.environ.get("QDAX_PEERS",
                                  os.path.join(_REPO, "..", "shared", "peers", "qdax")))

import jax
import jax.numpy as jnp

import qdax
import qdax.tasks.brax.v1 as envs
from qdax.core.containers.mapelites_repertoire import compute_cvt_centroids
from qdax.core.emitters.dcrl_me_emitter import DCRLMEConfig, DCRLMEEmitter
from qdax.core.emitters.mutation_operators import isoline_variation
from qdax.core.emitters.standard_emitters import MixingEmitter
from qdax.core.map_elites import MAPElites
from qdax.core.neuroevolution.buffers.buffer import DCRLTransition
from qdax.core.neuroevolution.networks.networks import MLP, MLPDC
from qdax.tasks.brax.v1.env_creators import scoring_function_brax_envs
from qdax.tasks.brax.v1.wrappers.reward_wrappers import ClipRewardWrapper, OffsetRewardWrapper
from qdax.utils.metrics import default_qd_metrics

from peerutil import CpuMonitor, wait_idle

ISO_SIGMA, LINE_SIGMA = 0.005, 0.05


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--algo", choices=["me", "dcrlme"], required=True)
    p.add_argument("--env", default="hopper_uni")
    p.add_argument("--hidden", default="256,256", help="policy hidden layers, comma separated")
    p.add_argument("--episode-length", type=int, default=250)
    p.add_argument("--batch", type=int, default=256, help="offspring (= env batch) per generation")
    p.add_argument("--centroids", type=int, default=1024)
    p.add_argument("--critic-steps", type=int, default=3000)
    p.add_argument("--pg-steps", type=int, default=150)
    p.add_argument("--pg-lr", type=float, default=5e-3)
    p.add_argument("--minibatch", type=int, default=100)
    p.add_argument("--gens", type=int, default=3, help="timed generations after the compile run")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--json", default=None, help="write the results here")
    return p.parse_args()


def main():
    args = parse_args()
    hidden = tuple(int(h) for h in args.hidden.split(","))
    print(f"qdax {getattr(qdax, '__version__', '?')} jax {jax.__version__} devices {jax.devices()}",
          flush=True)
    base = envs.create(args.env, episode_length=args.episode_length)
    env = ClipRewardWrapper(OffsetRewardWrapper(base, offset=envs.reward_offset[args.env]),
                            clip_min=0.0)
    reset_fn = jax.jit(env.reset)
    key = jax.random.key(args.seed)

    policy_network = MLP(layer_sizes=hidden + (env.action_size,),
                         kernel_init=jax.nn.initializers.lecun_uniform(),
                         final_activation=jnp.tanh)
    actor_network = MLPDC(layer_sizes=hidden + (env.action_size,),
                          kernel_init=jax.nn.initializers.lecun_uniform(),
                          final_activation=jnp.tanh)
    key, subkey = jax.random.split(key)
    init_variables = jax.vmap(policy_network.init)(
        jax.random.split(subkey, num=args.batch), jnp.zeros((args.batch, env.observation_size)))

    def play_step_fn(env_state, policy_params, key):
        actions = policy_network.apply(policy_params, env_state.obs)
        next_state = env.step(env_state, actions)
        transition = DCRLTransition(
            obs=env_state.obs, next_obs=next_state.obs, rewards=next_state.reward,
            dones=next_state.done, truncations=next_state.info["truncation"], actions=actions,
            state_desc=env_state.info["state_descriptor"],
            next_state_desc=next_state.info["state_descriptor"],
            desc=jnp.zeros(env.descriptor_length) * jnp.nan,
            desc_prime=jnp.zeros(env.descriptor_length) * jnp.nan)
        return next_state, policy_params, key, transition

    scoring_fn = functools.partial(
        scoring_function_brax_envs, episode_length=args.episode_length,
        play_reset_fn=reset_fn, play_step_fn=play_step_fn,
        descriptor_extractor=envs.descriptor_extractor[args.env])
    metrics_fn = functools.partial(
        default_qd_metrics, qd_offset=envs.reward_offset[args.env] * args.episode_length)
    variation_fn = functools.partial(isoline_variation, iso_sigma=ISO_SIGMA, line_sigma=LINE_SIGMA)

    split = None
    if args.algo == "me":
        emitter = MixingEmitter(mutation_fn=None, variation_fn=variation_fn,
                                variation_percentage=1.0, batch_size=args.batch)
    else:
        ga, pg = args.batch // 2, args.batch // 4
        split = (ga, pg, args.batch - ga - pg)
        config = DCRLMEConfig(
            ga_batch_size=split[0], dcrl_batch_size=split[1], ai_batch_size=split[2],
            lengthscale=0.1, critic_hidden_layer_size=(256, 256),
            num_critic_training_steps=args.critic_steps, num_pg_training_steps=args.pg_steps,
            batch_size=args.minibatch, replay_buffer_size=1_000_000, discount=0.99,
            reward_scaling=1.0, critic_learning_rate=3e-4, actor_learning_rate=3e-4,
            policy_learning_rate=args.pg_lr, noise_clip=0.5, policy_noise=0.2,
            soft_tau_update=0.005, policy_delay=2)
        emitter = DCRLMEEmitter(config=config, policy_network=policy_network,
                                actor_network=actor_network, env=env,
                                variation_fn=variation_fn)
    map_elites = MAPElites(scoring_function=scoring_fn, emitter=emitter,
                           metrics_function=metrics_fn)

    key, subkey = jax.random.split(key)
    centroids = compute_cvt_centroids(num_descriptors=env.descriptor_length,
                                      num_init_cvt_samples=50_000, num_centroids=args.centroids,
                                      minval=0.0, maxval=1.0, key=subkey)
    key, subkey = jax.random.split(key)
    repertoire, emitter_state, _ = map_elites.init(init_variables, centroids, subkey)
    update = jax.jit(map_elites.update)
    key, subkey = jax.random.split(key)
    t0 = time.perf_counter()
    repertoire, emitter_state, metrics = update(repertoire, emitter_state, subkey)
    jax.block_until_ready((repertoire, emitter_state, metrics))
    t_first = time.perf_counter() - t0
    tag = f"critic={args.critic_steps} pg={args.pg_steps} split ga/pg/ai={split}" if split else ""
    print(f"{args.algo} {args.env} hidden={hidden} batch={args.batch} {tag}: first update "
          f"(JIT compile+run) {t_first:.1f}s, qd_score {float(metrics['qd_score']):.1f}", flush=True)

    times, foreign = [], []
    for g in range(args.gens):
        wait_idle()
        key, subkey = jax.random.split(key)
        with CpuMonitor() as cm:
            repertoire, emitter_state, metrics = update(repertoire, emitter_state, subkey)
            jax.block_until_ready((repertoire, emitter_state, metrics))
        times.append(cm.wall)
        foreign.append(cm.foreign_cores)
        print(f"  gen {g + 1}: {cm.wall:.3f}s (own cores {cm.own_cores:.2f}, foreign "
              f"{cm.foreign_cores:.2f}) qd_score {float(metrics['qd_score']):.1f}", flush=True)
    med = statistics.median(times)
    print(f"RESULT {args.algo} {args.env} hidden={hidden} batch={args.batch} {tag}: "
          f"median {med:.3f} s/gen", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(algo=args.algo, env=args.env, hidden=hidden, batch=args.batch,
                           critic_steps=args.critic_steps, pg_steps=args.pg_steps,
                           minibatch=args.minibatch, pg_lr=args.pg_lr,
                           episode_length=args.episode_length, split=split,
                           compile_first_update_s=t_first, times=times,
                           foreign_cores=foreign, median_s_per_gen=med,
                           jax=jax.__version__), f, indent=1)


if __name__ == "__main__":
    main()
