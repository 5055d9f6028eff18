use super::train::Value;
use super::*;
use crate::algos::config::Composition;
use crate::eval::evaluator::Evaluation;
use crate::learn::replay::transition::Transition;
use crate::nn::ParamSet;
use crate::qd::archive::AddStatus;
use crate::qd::archive::{Elite, Tessellation};
use crate::runs::config::RunConfig;
use crate::runs::config::{parse_override, resolve};

/// Small networks and counts, then `extra` overrides on top.
fn config(extra: &[&str]) -> RunConfig {
    let small = [
        "algo=ccqd",
        "td3.critic_hidden=[8, 8]",
        "td3.batch_size=16",
        "ccqd.encoder_hidden=[6, 5]",
        "ccqd.pevfa_hidden=[8]",
        "ccqd.train_steps=3",
        "ccqd.pg_steps=2",
        "ccqd.pevfa_cells=4",
    ];
    let o: Vec<_> = small
        .iter()
        .chain(extra)
        .map(|s| parse_override(s).unwrap())
        .collect();
    resolve("cpu", None, &o).unwrap()
}

fn layout() -> MlpLayout {
    MlpLayout::new(3, &[6, 5], 2)
}

fn transitions(n: usize) -> Vec<Transition> {
    (0..n)
        .map(|k| Transition {
            obs: vec![(k as f32 * 0.37).sin(); 3].into(),
            action: vec![0.1, -0.2],
            reward: 1.0,
            next_obs: vec![(k as f32 * 0.41).cos(); 3].into(),
            terminated: k % 17 == 0,
            truncated: false,
            state_desc: Vec::new(),
        })
        .collect()
}

/// Runs the initial generation and `gens` more with made-up fitness; returns
/// the emitter, its state and the archive.
fn run(c: &RunConfig, gens: usize) -> (CcqdEmitter, CcqdState, Archive) {
    run_from(c, gens, |_| {})
}

/// [`run`], with `prepare` applied to the state right before the last tell.
fn run_from(
    c: &RunConfig,
    gens: usize,
    prepare: impl FnOnce(&mut CcqdState),
) -> (CcqdEmitter, CcqdState, Archive) {
    let layout = layout();
    let e = CcqdEmitter::new(&c.algo_configs(), &layout, &candle_core::Device::Cpu).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut state = e.init_state(&mut rng);
    let mut prepare = Some(prepare);
    let mut archive = Archive::new(Tessellation::Grid {
        cells: vec![16],
        low: vec![0.0],
        high: vec![1.0],
    });
    for g in 0..=gens {
        let off = if g == 0 {
            e.initial(&mut state, &layout.clone().into(), c.me.init_size, &mut rng)
                .unwrap()
        } else {
            e.ask(&mut state, &archive, &mut rng).unwrap()
        };
        let batch: Vec<Elite> = off
            .iter()
            .enumerate()
            .map(|(k, p)| Elite {
                params: p.clone(),
                fitness: p.iter().take(5).sum::<f32>() as f64 + k as f64 * 1e-3,
                descriptor: vec![((k * 7 + g) % 16) as f32 / 16.0 + 0.01],
                reset_seed: None,
            })
            .collect();
        let added = archive.add(batch).unwrap();
        let ev = Evaluation {
            transitions: transitions(64),
            ..Default::default()
        };
        let fb = Feedback {
            archive: &archive,
            evaluation: &ev,
            statuses: &added.statuses,
            slots: &added.slots,
            envs: &mut crate::eval::evaluator::NoEnvs,
        };
        if g == gens {
            if let Some(p) = prepare.take() {
                p(&mut state);
            }
        }
        e.tell(&mut state, fb, &mut rng).unwrap();
    }
    (e, state, archive)
}

fn ccqd(state: &CcqdState) -> &CcqdState {
    {
        let s = state;
        s
    }
}

#[test]
fn initial_population_uses_each_representation_in_a_block() {
    let c = config(&[]);
    let layout = layout();
    let e = CcqdEmitter::new(&c.algo_configs(), &layout, &candle_core::Device::Cpu).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut state = e.init_state(&mut rng);
    let off = e
        .initial(&mut state, &layout.clone().into(), 100, &mut rng)
        .unwrap();
    let s = ccqd(&state);
    assert_eq!(off.len(), 100);
    let want: Vec<u32> = (0..100).map(|k| k / 5).collect();
    assert_eq!(s.pending, want, "association [0,0,0,0,0,1,...]");
    let split = &e.split;
    for (k, p) in off.iter().enumerate() {
        let (rep, dec) = split.parts(p);
        assert_eq!(rep, s.units[k / 5].rep.0.as_slice());
        if k % 5 == 0 {
            assert_eq!(
                dec,
                s.units[k / 5].greedy.0.as_slice(),
                "greedy i = first user's decision part"
            );
        }
    }
}

#[test]
fn offspring_are_iso_then_pg_then_the_greedy_policies_with_their_associations() {
    let c = config(&[]);
    let (e, mut state, archive) = run(&c, 1);
    assert_eq!(
        e.composition(),
        Composition {
            iso: 50,
            gradient: 30,
            greedy: 20
        }
    );
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let off = e.ask(&mut state, &archive, &mut rng).unwrap();
    let s = ccqd(&state);
    assert_eq!(off.len(), 100);
    assert_eq!(s.pending.len(), 100);
    let split = &e.split;
    for i in 0..20 {
        let g = &off[80 + i];
        assert_eq!(*g, split.join(&s.units[i].rep.0, &s.units[i].greedy.0));
        assert_eq!(s.pending[80 + i], i as u32);
    }
    for (p, &r) in off[50..80].iter().zip(&s.pending[50..80]) {
        let rep = s.units[r as usize].rep.0.as_slice();
        assert_eq!(
            split.parts(p).0,
            rep,
            "PG offspring = rep r_j + trained decision"
        );
    }
    // Written cells take their offspring's association.
    for (cell, a) in s.assoc.iter().enumerate() {
        assert_eq!(a.is_some(), archive.elites().any(|(c, _)| c == cell));
    }
}

#[test]
fn random_pairing_spreads_over_representations_and_fixed_pairing_keeps_the_association() {
    let (e, state, archive) = run(&config(&[]), 1);
    let s = ccqd(&state);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let cell = archive.elites().next().unwrap().0;
    let drawn: std::collections::BTreeSet<usize> =
        (0..200).map(|_| e.pair(s.assoc[cell], &mut rng)).collect();
    assert!(
        drawn.len() > 10,
        "random pairing reaches many representations: {drawn:?}"
    );
    let (f, fstate, farchive) = run(&config(&["ccqd.pairing=fixed"]), 1);
    let fs = ccqd(&fstate);
    for (cell, _) in farchive.elites() {
        assert_eq!(
            f.pair(fs.assoc[cell], &mut rng) as u32,
            fs.assoc[cell].unwrap()
        );
    }
}

/// `chi` of the decision part `dec` through the PeVFA `params`.
fn chi_of(split: &PolicySplit, pv: &Pevfa, params: &[f32], dec: &[f32]) -> Vec<f32> {
    let dev = candle_core::Device::Cpu;
    let net = pv
        .build(&constants(&pv.shapes(), params, &dev).unwrap())
        .unwrap();
    let d = split
        .dec
        .build(&constants(&split.dec.shapes(), dec, &dev).unwrap())
        .unwrap();
    let rows = super::pevfa::chi_rows(d.last()).unwrap();
    net.chi(&rows).unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn chi_has_the_encoder_size_and_ignores_the_order_of_action_units() {
    let layout = MlpLayout::new(3, &[6, 5], 4);
    let split = PolicySplit::new(&layout, 1).unwrap();
    let pv = Pevfa::new(&split, 3, &[7, 9], &[8]);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let params = pv.init(&mut rng);
    let dec = split.dec.init(&mut rng);
    let chi = chi_of(&split, &pv, &params, &dec);
    assert_eq!(chi.len(), 9);
    // Permute the action units of the last layer: columns of W and entries of b.
    let (h, a) = (5, 4);
    let off = 6 * 5 + 5;
    let perm = [2, 0, 3, 1];
    let mut p = dec.clone();
    for (new, &old) in perm.iter().enumerate() {
        for k in 0..h {
            p[off + k * a + new] = dec[off + k * a + old];
        }
        p[off + h * a + new] = dec[off + h * a + old];
    }
    let chi2 = chi_of(&split, &pv, &params, &p);
    for (x, y) in chi.iter().zip(&chi2) {
        assert!((x - y).abs() < 1e-6, "{chi:?} vs {chi2:?}");
    }
    // ... while changing one unit's weights moves it.
    p[off] += 0.5;
    assert_ne!(chi_of(&split, &pv, &params, &p), chi);
}

/// `-mean V(s, pi_{rep, dec}(s))` and its gradients for the representation
/// and the decision part (chi's included), the value frozen.
fn policy_value_grads(
    split: &PolicySplit,
    value: Value,
    rep: &[f32],
    dec: &[f32],
    obs: &[f32],
) -> (f32, Vec<f32>, Vec<f32>) {
    let dev = candle_core::Device::Cpu;
    let r = ParamSet::from_flat(&split.rep.shapes(), rep, &dev).unwrap();
    let d = ParamSet::from_flat(&split.dec.shapes(), dec, &dev).unwrap();
    let (rn, dn) = (
        split.rep.build(&r.trainable()).unwrap(),
        split.dec.build(&d.trainable()).unwrap(),
    );
    let obs = candle_core::Tensor::from_slice(obs, (obs.len() / 3, 3), &dev).unwrap();
    let dn = super::pevfa::DecisionPart::live(dn);
    let loss = policy_value_loss(value, &rn.forward(&obs).unwrap(), &dn, &obs).unwrap();
    let g = loss.backward().unwrap();
    (
        loss.to_scalar::<f32>().unwrap(),
        crate::testing::flat_grads(&r, &g),
        crate::testing::flat_grads(&d, &g),
    )
}

#[test]
fn policy_gradients_through_the_pevfa_and_chi_match_finite_differences() {
    let layout = MlpLayout::new(3, &[4, 5], 2);
    let split = PolicySplit::new(&layout, 1).unwrap();
    let pv = Pevfa::new(&split, 3, &[4], &[6]);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let params = pv.init(&mut rng);
    let rep = split.rep.init(&mut rng);
    let dec: Vec<f32> = split.dec.init(&mut rng).iter().map(|v| v + 0.05).collect();
    let obs: Vec<f32> = (0..4 * 3).map(|i| (i as f32 * 0.7).sin()).collect();
    let net = pv
        .build(&constants(&pv.shapes(), &params, &candle_core::Device::Cpu).unwrap())
        .unwrap();
    let value = Value::Pevfa(&net);
    let (_, g_rep, g_dec) = policy_value_grads(&split, value, &rep, &dec, &obs);
    let loss =
        |rep: &[f32], dec: &[f32]| policy_value_grads(&split, value, rep, dec, &obs).0 as f64;
    let h = 1e-2f32;
    for k in 0..dec.len() {
        let (mut hi, mut lo) = (dec.clone(), dec.clone());
        hi[k] += h;
        lo[k] -= h;
        let fd = (loss(&rep, &hi) - loss(&rep, &lo)) / (2.0 * h as f64);
        assert!(
            (g_dec[k] as f64 - fd).abs() < 3e-3 * (1.0 + fd.abs()),
            "dec {k}: {} vs {fd}",
            g_dec[k]
        );
    }
    for k in 0..rep.len() {
        let (mut hi, mut lo) = (rep.clone(), rep.clone());
        hi[k] += h;
        lo[k] -= h;
        let fd = (loss(&hi, &dec) - loss(&lo, &dec)) / (2.0 * h as f64);
        assert!(
            (g_rep[k] as f64 - fd).abs() < 3e-3 * (1.0 + fd.abs()),
            "rep {k}: {} vs {fd}",
            g_rep[k]
        );
    }
}

/// CCQD's greedy/representation loss through a plain critic and its PG
/// loss through the PeVFA equal the hand-written implementation's.
#[test]
fn policy_losses_equal_the_previous_implementation() {
    use crate::testing::{assert_close, fill, reference, reference_batch};
    let dev = candle_core::Device::Cpu;
    let layout = MlpLayout::new(3, &[6, 5], 2);
    let split = PolicySplit::new(&layout, 1).unwrap();
    let pv = Pevfa::new(&split, 3, &[6, 5], &[8]);
    let mut nets = Td3Nets::new(&layout, &[6, 4]);
    nets.critic = Mlp::new(
        nets.critic.sizes.clone(),
        Activation::LeakyRelu(0.01),
        Activation::Linear,
    );
    let rep = fill(split.rep_len(), 0.9, 0.5);
    let dec = fill(split.dec.num_params(), 1.0, 0.5);
    let pp = fill(pv.num_params(), 1.1, 0.4);
    let qc = fill(nets.critic.num_params(), 1.2, 0.5);
    let obs = reference_batch().obs;
    assert_close(
        &chi_of(&split, &pv, &pp, &dec),
        &reference("ccqd_chi"),
        "chi",
    );
    let pnet = pv
        .build(&constants(&pv.shapes(), &pp, &dev).unwrap())
        .unwrap();
    let (l, gr, gd) = policy_value_grads(&split, Value::Pevfa(&pnet), &rep, &dec, &obs);
    assert_close(
        &[l],
        &reference("ccqd_pevfa_loss"),
        "PG loss through the PeVFA",
    );
    assert_close(
        &gr,
        &reference("ccqd_pevfa_grad_rep"),
        "representation gradient (PeVFA)",
    );
    assert_close(
        &gd,
        &reference("ccqd_pevfa_grad_dec"),
        "decision gradient (PeVFA, chi included)",
    );
    let q = nets.frozen_critic(&qc).unwrap();
    let (l, gr, gd) = policy_value_grads(&split, Value::Critic(&q), &rep, &dec, &obs);
    assert_close(&[l], &reference("ccqd_critic_loss"), "greedy loss");
    assert_close(
        &gr,
        &reference("ccqd_critic_grad_rep"),
        "representation gradient (critic)",
    );
    assert_close(&gd, &reference("ccqd_critic_grad_dec"), "greedy gradient");
}

/// A CCQD state survives a checkpoint: training on after a MessagePack
/// round trip of every representation's networks and Adam states gives
/// exactly what training on without it gives.
#[test]
fn a_checkpoint_round_trip_continues_training_exactly() {
    let c = config(&[]);
    let (e, state, archive) = run(&c, 1);
    let bytes = rmp_serde::to_vec_named(&state).unwrap();
    let back: CcqdState = rmp_serde::from_slice(&bytes).unwrap();
    assert_eq!(back, state);
    let (mut a, mut b) = (state, back);
    let go = |s: &mut CcqdState| {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let off = e.ask(s, &archive, &mut rng).unwrap();
        let ev = Evaluation {
            transitions: transitions(32),
            ..Default::default()
        };
        let n = off.len();
        let fb = Feedback {
            archive: &archive,
            evaluation: &ev,
            statuses: &vec![AddStatus::NotAdded; n],
            slots: &vec![None; n],
            envs: &mut crate::eval::evaluator::NoEnvs,
        };
        e.tell(s, fb, &mut rng).unwrap();
        off
    };
    assert_eq!(go(&mut a), go(&mut b));
    assert_eq!(a, b);
    assert!(
        ccqd(&a).units[0].pevfa_adam[0].step > 0,
        "the PeVFAs trained"
    );
}

#[test]
fn ablation_flags_change_what_they_name() {
    let (_, base, _) = run(&config(&[]), 2);
    let b = ccqd(&base);
    // Two-plus-one: the representation holds two layers.
    let (e21, s21, _) = run(&config(&["ccqd.split=2"]), 1);
    let l = layout();
    assert_eq!(e21.split.rep_len(), 3 * 6 + 6 + 6 * 5 + 5);
    assert_eq!(ccqd(&s21).units[0].rep.0.len(), 3 * 6 + 6 + 6 * 5 + 5);
    assert_eq!(b.units[0].rep.0.len(), 3 * 6 + 6);
    let _ = l;
    // N_r.
    let (_, s5, _) = run(&config(&["ccqd.n_reps=5", "ccqd.pg_offspring=10"]), 1);
    assert_eq!(ccqd(&s5).units.len(), 5);
    // Survivor check: with 16 cells for 20 representations some go unused
    // and become copies of the most used one; without the check none is copied.
    let copies = |st: &CcqdState| {
        let u = &ccqd(st).units;
        (0..20)
            .flat_map(|i| (i + 1..20).map(move |j| (i, j)))
            .filter(|&(i, j)| u[i].rep == u[j].rep)
            .count()
    };
    let (_, with, _) = run(&config(&["ccqd.train_steps=0"]), 1);
    let (_, without, _) = run(
        &config(&["ccqd.train_steps=0", "ccqd.survivor_check=false"]),
        1,
    );
    assert!(
        copies(&with) > 0,
        "unused representations were replaced by copies"
    );
    assert_eq!(copies(&without), 0);
    assert!(reps::usage(&ccqd(&without).assoc, 20).contains(&0));
    // Single TD3 critic: only representation 0's critic trains.
    let (_, sc, _) = run(
        &config(&["ccqd.single_critic=true", "ccqd.survivor_check=false"]),
        1,
    );
    let (_, sc_init, _) = run(
        &config(&[
            "ccqd.single_critic=true",
            "ccqd.survivor_check=false",
            "ccqd.train_steps=0",
        ]),
        1,
    );
    let (u, u0) = (&ccqd(&sc).units, &ccqd(&sc_init).units);
    assert_ne!(u[0].q.online, u0[0].q.online);
    assert!(
        (1..20).all(|i| u[i].q.online == u0[i].q.online),
        "other critics untouched"
    );
    // Single PeVFA: only representation 0's PeVFA trains.
    let (_, sp, _) = run(
        &config(&["ccqd.single_pevfa=true", "ccqd.survivor_check=false"]),
        1,
    );
    let (_, sp_init, _) = run(
        &config(&[
            "ccqd.single_pevfa=true",
            "ccqd.survivor_check=false",
            "ccqd.train_steps=0",
        ]),
        1,
    );
    let (u, u0) = (&ccqd(&sp).units, &ccqd(&sp_init).units);
    assert_ne!(u[0].pevfa, u0[0].pevfa);
    assert!((1..20).all(|i| u[i].pevfa == u0[i].pevfa));
    // No PeVFA: no PeVFA trains, and PG offspring differ from the PeVFA run's.
    let (_, np, _) = run(
        &config(&["ccqd.pevfa=false", "ccqd.survivor_check=false"]),
        1,
    );
    let (_, np_init, _) = run(
        &config(&[
            "ccqd.pevfa=false",
            "ccqd.survivor_check=false",
            "ccqd.train_steps=0",
        ]),
        1,
    );
    assert!((0..20).all(|i| ccqd(&np).units[i].pevfa == ccqd(&np_init).units[i].pevfa));
    // Actor every k-th step: fewer representation updates.
    let (_, a3, _) = run(&config(&["ccqd.actor_every=3"]), 1);
    assert!(ccqd(&a3).units[0].rep_adam.step < b.units[0].rep_adam.step);
}

#[test]
fn every_pevfa_steps_every_training_step_whether_or_not_a_cell_is_paired_with_it() {
    // 4 cells per step for 20 PeVFAs: most steps pair none with a given one.
    let (_, st, _) = run(&config(&["ccqd.survivor_check=false"]), 2);
    let s = ccqd(&st);
    assert!(s.train_steps >= 6, "{} training steps", s.train_steps);
    for (i, u) in s.units.iter().enumerate() {
        for k in 0..2 {
            assert_eq!(
                u.pevfa_adam[k].step as u64, s.train_steps,
                "PeVFA {i}.{k} took an Adam step on every training step"
            );
        }
    }
}

#[test]
fn a_pevfa_steps_only_when_paired_in_the_ablation() {
    let (_, st, _) = run(
        &config(&[
            "ccqd.survivor_check=false",
            "ccqd.pevfa_steps_only_when_paired=true",
        ]),
        2,
    );
    let s = ccqd(&st);
    let steps: Vec<u64> = s
        .units
        .iter()
        .map(|u| u.pevfa_adam[0].step as u64)
        .collect();
    // 4 cells per step reach at most 4 of the 20 PeVFAs.
    assert!(
        steps.iter().sum::<u64>() <= 4 * s.train_steps,
        "{steps:?} over {} steps",
        s.train_steps
    );
    assert!(steps.iter().any(|&n| n > 0), "{steps:?}");
    for u in &s.units {
        assert_eq!(u.pevfa_adam[0].step, u.pevfa_adam[1].step);
    }
    // A PeVFA never paired kept its parameters and its target.
    let (_, init, _) = run(
        &config(&[
            "ccqd.survivor_check=false",
            "ccqd.pevfa_steps_only_when_paired=true",
            "ccqd.train_steps=0",
        ]),
        2,
    );
    let never: Vec<usize> = (0..20).filter(|&i| steps[i] == 0).collect();
    assert!(!never.is_empty(), "{steps:?}");
    for &i in &never {
        let (u, u0) = (&s.units[i], &ccqd(&init).units[i]);
        assert_eq!((&u.pevfa, &u.pevfa_target), (&u0.pevfa, &u0.pevfa_target));
    }
}

/// After one training step of copies of one representation (no actor
/// step), how far apart representation 0's and 1's critic gradients are
/// (read from Adam's first moment, relative to the largest).
fn critic_gradient_gap(noise: &str, extra: &[&str]) -> f32 {
    let noise = format!("td3.policy_noise={noise}");
    let mut flags = vec![
        "ccqd.survivor_check=false",
        "ccqd.train_steps=1",
        "ccqd.actor_every=10",
        noise.as_str(),
    ];
    flags.extend_from_slice(extra);
    let (_, st, _) = run_from(&config(&flags), 0, |s| {
        let first = s.units[0].clone();
        for u in &mut s.units[1..] {
            u.copy_from(&first);
        }
    });
    let u = &ccqd(&st).units;
    let (a, b) = (u[0].q.adam[0].first_moment(), u[1].q.adam[0].first_moment());
    let scale = a.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    let gap = a
        .iter()
        .zip(b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    gap / scale
}

#[test]
fn the_shared_noise_ablation_gives_every_critic_the_same_draw() {
    assert_eq!(
        critic_gradient_gap("0.2", &["ccqd.shared_target_noise=true"]),
        0.0,
        "copies drew different target noise"
    );
}

/// One step's draws on a trained state, with `extra` flags.
fn step_draws(extra: &[&str]) -> StepDraws {
    let mut flags = vec!["ccqd.pevfa_cells=8"];
    flags.extend_from_slice(extra);
    let c = config(&flags);
    let (e, st, archive) = run(&c, 1);
    let s = ccqd(&st);
    let cells = ArchiveCells::new(&archive, &s.assoc, &e.split, &e.nets.device, false).unwrap();
    let mut batch = Batch::default();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    e.draw_step(&cells, &s.buffer, 0, &mut batch, &mut rng)
        .unwrap()
}

/// The noises of the critics that train.
fn noises(step: &super::train::Step) -> Vec<candle_core::Tensor> {
    (0..20)
        .filter_map(|i| step.noise.critic(i).unwrap())
        .collect()
}

fn same_tensor(a: &candle_core::Tensor, b: &candle_core::Tensor) -> bool {
    let flat = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    flat(a) == flat(b)
}

/// The stacked step's noises are each critic's and term's own, in order,
/// with zeros for a critic that does not train: one upload per step, read
/// as a view where the rows follow one another and gathered where not.
#[test]
fn a_steps_noises_stack_as_each_critics_and_terms_own() {
    for extra in [
        &[][..],
        &["ccqd.shared_target_noise=true"],
        &["ccqd.single_critic=true"],
    ] {
        let d = step_draws(extra);
        let step = d.step();
        let zeros = step.noise.all.get(0).unwrap().zeros_like().unwrap();
        let critics = step.noise.critics(20).unwrap();
        assert_eq!(critics.dims()[0], 20, "{extra:?}");
        assert_eq!(&critics.dims()[1..], zeros.dims(), "{extra:?}");
        for i in 0..20 {
            let own = step
                .noise
                .critic(i)
                .unwrap()
                .unwrap_or_else(|| zeros.clone());
            assert!(
                same_tensor(&critics.get(i).unwrap(), &own),
                "{extra:?}: critic {i}"
            );
        }
        let terms = step.noise.terms().unwrap();
        assert_eq!(terms.dim(0).unwrap(), 8, "{extra:?}");
        for j in 0..8 {
            let own = step.noise.term(j).unwrap();
            assert!(
                same_tensor(&terms.get(j).unwrap(), &own),
                "{extra:?}: term {j}"
            );
        }
        // Every draw once, and zeros only where a critic does not train.
        let drawn = match extra {
            [] => 20 + 8,
            [shared] if shared.contains("shared") => 1,
            _ => 1 + 8 + 1,
        };
        assert_eq!(step.noise.all.dim(0).unwrap(), drawn, "{extra:?}");
    }
}

#[test]
fn a_step_draws_noise_per_critic_and_term_and_two_cell_samples_unless_shared() {
    let d = step_draws(&[]);
    let step = d.step();
    let n = noises(&step);
    assert_eq!(n.len(), 20);
    assert!(!same_tensor(&n[0], &n[1]), "two critics, one noise");
    let term = |j| step.noise.term(j).unwrap();
    assert!(!same_tensor(&n[0], &term(0)));
    assert!(!same_tensor(&term(0), &term(1)));
    assert_eq!((step.pevfa.pairs.len(), step.rep.pairs.len()), (8, 8));
    assert_ne!(
        step.pevfa.pairs, step.rep.pairs,
        "one sample for both losses"
    );

    let d = step_draws(&[
        "ccqd.shared_target_noise=true",
        "ccqd.shared_cell_sample=true",
    ]);
    let step = d.step();
    let n = noises(&step);
    assert!(n.iter().all(|t| same_tensor(t, &n[0])));
    assert!((0..8).all(|j| same_tensor(&step.noise.term(j).unwrap(), &n[0])));
    assert_eq!(step.pevfa.pairs.len(), 8);
    assert!(
        std::ptr::eq(step.rep, step.pevfa),
        "the PeVFA's cells serve both"
    );
}

#[test]
fn each_critic_draws_its_own_target_noise() {
    // Every representation starts as a copy of the first; after one
    // training step (no actor step, whose samples differ per
    // representation) their critics' gradients differ only through the
    // target noise.
    let gap = |noise: &str| critic_gradient_gap(noise, &[]);
    // Without noise the copies train bit for bit alike; with it, apart.
    let (noisy, quiet) = (gap("0.2"), gap("0.0"));
    assert_eq!(quiet, 0.0, "without noise the gradients differ");
    assert!(
        noisy > 1e-3,
        "two critics drew the same target noise: gradients {noisy} apart ({quiet} without noise)"
    );
}

/// PG offspring after one generation of a run with `extra` flags, one per
/// job (index of its parent among the archive's elites, representation),
/// their minibatches drawn as `draws` says; with the emitter, its state
/// and the archive.
fn pg_children(
    extra: &[&str],
    jobs: &[(usize, usize)],
    draws: PgDraws,
) -> (CcqdEmitter, CcqdState, Archive, Vec<Vec<f32>>) {
    let (e, mut st, archive) = run(&config(extra), 1);
    let s = &mut st;
    let filled: Vec<(usize, &[f32])> = archive
        .elites()
        .map(|(c, el)| (c, el.params.as_slice()))
        .collect();
    let kids = e.pg_offspring(&e.split, s, &filled, jobs, &draws).unwrap();
    (e, st, archive, kids)
}

#[test]
fn pg_offspring_share_each_steps_minibatch() {
    // The same parent with the same representation twice: one minibatch
    // sequence for every job gives the same child twice.
    let (e, st, archive, kids) = pg_children(&[], &[(0, 1), (0, 1), (0, 2)], PgDraws::Shared(9));
    let split = &e.split;
    let parent = archive.elites().next().unwrap().1.params.clone();
    assert_eq!(kids[0], kids[1], "one minibatch per step for all");
    assert_ne!(
        kids[0],
        split.join(&ccqd(&st).units[1].rep.0, split.parts(&parent).1),
        "trained"
    );
    assert_ne!(
        split.parts(&kids[0]).1,
        split.parts(&kids[2]).1,
        "another representation, another child"
    );
}

#[test]
fn a_pg_child_is_the_same_trained_with_its_representations_group_or_alone() {
    assert_eq!(
        pg_job_groups(&[(0, 1), (3, 2), (4, 1), (0, 1)], true),
        vec![vec![0, 2, 3], vec![1]]
    );
    assert_eq!(
        pg_job_groups(&[(0, 1), (3, 2), (4, 1)], false),
        vec![vec![0], vec![1], vec![2]]
    );
    // Two parents in one group, each against the same job trained alone.
    let jobs = [(0, 2), (1, 1), (1, 2)];
    let (_, _, _, grouped) = pg_children(&[], &jobs, PgDraws::Shared(9));
    let alone = |job| pg_children(&[], &[job], PgDraws::Shared(9)).3.remove(0);
    let (first, second) = (alone((0, 2)), alone((1, 2)));
    assert_ne!(first, second, "another parent, another child");
    assert_eq!(grouped[0], first);
    assert_eq!(grouped[2], second);
    assert_eq!(grouped[1], alone((1, 1)));
}

#[test]
fn pg_offspring_draw_their_own_minibatches_in_the_ablation() {
    let (e, _, _, kids) = pg_children(
        &["ccqd.pg_own_minibatches=true"],
        &[(0, 1), (0, 1), (0, 1)],
        PgDraws::Own(vec![5, 6, 5]),
    );
    assert_ne!(
        kids[0], kids[1],
        "own streams, other minibatches, other children"
    );
    assert_eq!(kids[0], kids[2], "the same stream, the same child");
    // And `ask` on one state gives the same Iso-LineDD offspring and other
    // PG offspring than the official code's.
    let (official_e, base, base_archive) = run(&config(&[]), 1);
    let ask = |e: &CcqdEmitter| {
        let mut st = base.clone();
        e.ask(&mut st, &base_archive, &mut ChaCha8Rng::seed_from_u64(4))
            .unwrap()
    };
    let (official, own) = (ask(&official_e), ask(&e));
    let Composition {
        iso: n_iso,
        gradient: n_pg,
        ..
    } = e.composition();
    assert!(official[..n_iso] == own[..n_iso], "Iso-LineDD unchanged");
    assert!(official[n_iso..n_iso + n_pg] != own[n_iso..n_iso + n_pg]);
}

/// The largest difference between two states' networks, relative to the
/// values' size, naming the worst.
fn largest_gap(a: &CcqdState, b: &CcqdState) -> (f32, String) {
    let mut worst = (0f32, String::new());
    let mut cmp = |what: String, x: &[f32], y: &[f32]| {
        assert_eq!(x.len(), y.len(), "{what}: length");
        for (k, (p, q)) in x.iter().zip(y).enumerate() {
            let gap = (p - q).abs() / (1.0 + q.abs());
            if gap > worst.0 || gap.is_nan() {
                worst = (gap, format!("{what}[{k}]: {p} vs {q}"));
            }
        }
    };
    for (i, (u, v)) in a.units.iter().zip(&b.units).enumerate() {
        cmp(format!("rep {i}"), &u.rep.0, &v.rep.0);
        cmp(
            format!("rep {i}'s first moment"),
            u.rep_adam.first_moment(),
            v.rep_adam.first_moment(),
        );
        for k in 0..2 {
            let moment = |a: &Adam| a.first_moment().to_vec();
            cmp(
                format!("critic {i}.{k}'s first moment"),
                &moment(&u.q.adam[k]),
                &moment(&v.q.adam[k]),
            );
            cmp(
                format!("pevfa {i}.{k}'s first moment"),
                &moment(&u.pevfa_adam[k]),
                &moment(&v.pevfa_adam[k]),
            );
        }
        cmp(format!("rep target {i}"), &u.rep_target.0, &v.rep_target.0);
        cmp(format!("greedy {i}"), &u.greedy.0, &v.greedy.0);
        cmp(
            format!("greedy target {i}"),
            &u.greedy_target.0,
            &v.greedy_target.0,
        );
        for k in 0..2 {
            cmp(
                format!("critic {i}.{k}"),
                &u.q.online[k].0,
                &v.q.online[k].0,
            );
            cmp(
                format!("critic target {i}.{k}"),
                &u.q.target[k].0,
                &v.q.target[k].0,
            );
            cmp(format!("pevfa {i}.{k}"), &u.pevfa[k].0, &v.pevfa[k].0);
            cmp(
                format!("pevfa target {i}.{k}"),
                &u.pevfa_target[k].0,
                &v.pevfa_target[k].0,
            );
            assert_eq!(u.q.adam[k].step, v.q.adam[k].step, "critic {i}.{k}'s steps");
            assert_eq!(
                u.pevfa_adam[k].step, v.pevfa_adam[k].step,
                "pevfa {i}.{k}'s steps"
            );
        }
        assert_eq!(u.rep_adam.step, v.rep_adam.step, "rep {i}'s steps");
    }
    worst
}

/// One more `tell` of `s` on `archive`, with 32 more transitions and no
/// offspring to file.
fn tell_again(e: &CcqdEmitter, s: &mut CcqdState, archive: &Archive) -> Result<(), EmitterError> {
    let ev = Evaluation {
        transitions: transitions(32),
        ..Default::default()
    };
    let fb = crate::testing::transitions_only(archive, &ev);
    e.tell(s, fb, &mut ChaCha8Rng::seed_from_u64(5))
}

/// One more `tell` of the state `run(c, 1)` leaves, per unit and stacked
/// (forced on the CPU): (per unit, stacked, whether it stacked).
fn tell_both_ways(extra: &[&str]) -> (CcqdState, CcqdState, bool) {
    let c = config(extra);
    let (mut e, state, archive) = run(&c, 1);
    let mut go = |stacked: bool| {
        e.nets.stacked = stacked;
        let mut s = state.clone();
        let stacks = e.stacks(&s.units);
        tell_again(&e, &mut s, &archive).unwrap();
        (s, stacks)
    };
    let ((each, _), (stacked, stacks)) = (go(false), go(true));
    (each, stacked, stacks)
}

/// The stacked step is the per-unit step's math: after a `tell` of 3 steps
/// every network of every representation agrees within float rounding
/// (sums run in another order), with PeVFAs and without, and at either
/// split. So do the ablations whose networks step apart, each member
/// stepping when `train.rs` steps it, the never-trained critics and PeVFAs
/// and the step counts included (without survivor selection, whose copies
/// would make the networks alike).
#[test]
fn a_stacked_tell_trains_every_network_as_the_per_unit_one() {
    let off = "ccqd.survivor_check=false";
    for extra in [
        &[][..],
        &["ccqd.split=2"],
        &["ccqd.pevfa=false"],
        &["ccqd.shared_cell_sample=true", "ccqd.actor_every=2"],
        &[off, "ccqd.single_critic=true"],
        &[off, "ccqd.single_pevfa=true"],
        &[off, "ccqd.pevfa_steps_only_when_paired=true"],
        &[off, "ccqd.single_critic=true", "ccqd.pevfa=false"],
    ] {
        let (each, stacked, stacks) = tell_both_ways(extra);
        assert!(stacks, "{extra:?} stacks");
        assert_ne!(
            each.units,
            ccqd(&run(&config(extra), 1).1).units,
            "{extra:?}: the tell trained"
        );
        let (gap, at) = largest_gap(&stacked, &each);
        assert!(gap < 1e-6, "{extra:?}: {at}");
    }
}

/// Stacked PG offspring are the per-unit ones within float rounding:
/// through PeVFAs and through critics, on shared and on own minibatches.
#[test]
fn stacked_pg_offspring_are_the_per_unit_ones() {
    let jobs = [(0, 1), (1, 1), (0, 3), (2, 0)];
    for (extra, draws) in [
        (&[][..], PgDraws::Shared(9)),
        (&["ccqd.pevfa=false"], PgDraws::Shared(9)),
        (
            &["ccqd.pg_own_minibatches=true"],
            PgDraws::Own(vec![5, 6, 7, 8]),
        ),
    ] {
        let (mut e, st, archive) = run(&config(extra), 1);
        let filled: Vec<(usize, &[f32])> = archive
            .elites()
            .map(|(c, el)| (c, el.params.as_slice()))
            .collect();
        let mut kids = |stacked: bool| {
            e.nets.stacked = stacked;
            e.pg_offspring(&e.split, &st, &filled, &jobs, &draws)
                .unwrap()
        };
        let (each, stacked) = (kids(false), kids(true));
        for (k, (a, b)) in stacked.iter().zip(&each).enumerate() {
            let parent = e.split.parts(filled[jobs[k].0].1).1;
            assert_ne!(e.split.parts(b).1, parent, "{extra:?}: child {k} trained");
            crate::testing::assert_close(a, b, &format!("{extra:?}: child {k}"));
        }
    }
}

/// A stacked tell whose member diverges fails naming the member, and
/// writes nothing back.
#[test]
fn a_diverged_member_of_a_stack_is_named_and_nothing_is_stored() {
    // No survivor selection: it would copy units before the training.
    let (mut e, mut state, archive) = run(&config(&["ccqd.survivor_check=false"]), 1);
    e.nets.stacked = true;
    state.units[3].q.online[1].0[0] = f32::NAN;
    let before = state.clone();
    let err = tell_again(&e, &mut state, &archive)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("CCQD critics: twin 2 of representation 3") && err.contains("diverged"),
        "{err}"
    );
    // By bytes: the NaN is not equal to itself.
    let bytes = |s: &CcqdState| rmp_serde::to_vec_named(&s.units).unwrap();
    assert_eq!(bytes(&state), bytes(&before), "nothing written back");
}
