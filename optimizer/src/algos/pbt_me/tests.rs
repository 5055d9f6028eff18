use super::*;
use crate::eval::evaluator::Evaluation;
use crate::qd::archive::{AddStatus, Elite, Tessellation};
use crate::runs::config::RunConfig;
use crate::testing::{small_config, FakeEnvs};

fn config() -> RunConfig {
    let mut c = small_config("pbt-me");
    c.pbt.agents = 5;
    c.pbt.ga_offspring = 6;
    c.pbt.train_episodes = 2;
    c.pbt.best_fraction = 0.2;
    c.pbt.replace_from_best = 0.2;
    c.pbt.replace_from_archive = 0.4;
    c.me.init_size = 8;
    c
}

fn layout() -> MlpLayout {
    MlpLayout::new(3, &[4], 2)
}

fn archive() -> Archive {
    Archive::new(Tessellation::Grid {
        cells: vec![6],
        low: vec![0.0],
        high: vec![1.0],
    })
}

/// One generation on a made-up task: fitness is the policy's parameter
/// sum, the descriptor its first parameter's fractional part.
fn generation(
    emitter: &PbtMeEmitter,
    state: &mut PbtMeState,
    archive: &mut Archive,
    envs: &mut dyn Envs,
    rng: &mut ChaCha8Rng,
) -> Vec<Vec<f32>> {
    let offspring = if archive.filled() == 0 {
        emitter.initial(state, &layout().into(), 8, rng).unwrap()
    } else {
        emitter.ask(state, archive, rng).unwrap()
    };
    let fitness: Vec<f64> = offspring
        .iter()
        .map(|p| p.iter().map(|&x| x as f64).sum())
        .collect();
    let descriptors: Vec<Vec<f32>> = offspring
        .iter()
        .map(|p| vec![(p[0] * 7.3).rem_euclid(1.0)])
        .collect();
    let added = archive
        .add(
            offspring
                .iter()
                .zip(&fitness)
                .zip(&descriptors)
                .map(|((p, &fitness), d)| Elite {
                    params: p.clone(),
                    fitness,
                    descriptor: d.clone(),
                    reset_seed: None,
                })
                .collect(),
        )
        .unwrap();
    let ev = Evaluation {
        fitness,
        descriptors,
        ..Default::default()
    };
    let feedback = Feedback {
        archive,
        evaluation: &ev,
        statuses: &added.statuses,
        slots: &added.slots,
        envs,
    };
    emitter.tell(state, feedback, rng).unwrap();
    offspring
}

fn pbt(state: &PbtMeState) -> &PbtMeState {
    {
        let s = state;
        s
    }
}

#[test]
fn offspring_are_children_of_archived_agents_then_the_agents_and_every_elite_keeps_its_agent() {
    let emitter = PbtMeEmitter::new(&config().algo_configs(), &layout(), &Device::Cpu);
    assert_eq!(emitter.composition(), (6, 5));
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut state = emitter.init_state(&mut rng);
    let mut archive = archive();
    let mut envs = FakeEnvs::default();
    let first = generation(&emitter, &mut state, &mut archive, &mut envs, &mut rng);
    assert_eq!(first.len(), 8);
    let s = pbt(&state);
    assert_eq!(s.agents.len(), 5, "the first generation's first agents");
    assert!(
        envs.calls.is_empty(),
        "nothing trains in the first generation"
    );
    for (k, a) in s.agents.iter().enumerate() {
        assert_eq!(emitter.nets.policy(&a.genome), first[k]);
    }
    let check_cells = |s: &PbtMeState, archive: &Archive| {
        for (cell, elite) in archive.elites() {
            let g = s.genomes[cell].as_ref().expect("every elite has its agent");
            assert_eq!(emitter.nets.policy(g), elite.params, "cell {cell}");
        }
    };
    check_cells(s, &archive);
    assert!(s.pending.is_empty());
    let before = pbt(&state).agents.clone();
    let second = generation(&emitter, &mut state, &mut archive, &mut envs, &mut rng);
    assert_eq!(second.len(), 11);
    for (k, a) in before.iter().enumerate() {
        assert_eq!(
            second[6 + k],
            emitter.nets.policy(&a.genome),
            "the agents come last"
        );
    }
    let parents: Vec<&Vec<f32>> = first.iter().collect();
    assert!(
        second[..6].iter().all(|c| !parents.contains(&c)),
        "every child is varied"
    );
    let s = pbt(&state);
    check_cells(s, &archive);
    assert_eq!(
        envs.calls,
        vec![5 * 2],
        "each agent's training episodes, in one batch"
    );
    for (a, b) in s.agents.iter().zip(&before) {
        assert!(!a.buffer.is_empty(), "every agent collected its own data");
        assert_ne!(a.genome.actor, b.genome.actor, "and trained on it");
    }
}

#[test]
fn the_worst_copy_the_best_with_its_buffer_and_the_next_take_archived_agents() {
    let emitter = PbtMeEmitter::new(&config().algo_configs(), &layout(), &Device::Cpu);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut state = emitter.init_state(&mut rng);
    let mut archive = archive();
    generation(
        &emitter,
        &mut state,
        &mut archive,
        &mut FakeEnvs::default(),
        &mut rng,
    );
    let s = &mut state;
    // Tell each agent apart by its buffer.
    for (k, a) in s.agents.iter_mut().enumerate() {
        a.buffer
            .push(
                &FakeEnvs::default()
                    .explore(&Exploration {
                        layout: &layout(),
                        actors: &[&a.genome.actor.0.clone()],
                        reset_seeds: &[k as u64],
                        noise_seeds: &[0],
                        min_std: MIN_STD,
                    })
                    .unwrap()
                    .transitions,
            )
            .unwrap();
    }
    let old = s.agents.clone();
    // Agent 3 is best; 1 is worst (bottom 20% of 5: one); 4 and 0 are the next 40%.
    let fitness = [2.0, -5.0, 4.0, 10.0, 1.0];
    emitter.renew(s, &fitness, &archive, &mut rng).unwrap();
    let a = &s.agents;
    assert_eq!(
        a[1].buffer, old[3].buffer,
        "a copy of the best, buffer included"
    );
    assert_eq!(a[1].genome.actor, old[3].genome.actor);
    assert_ne!(
        a[1].genome.hyper, old[3].genome.hyper,
        "with new hyperparameters"
    );
    let archived: Vec<&Genome> = s.genomes.iter().flatten().collect();
    for i in [0, 4] {
        assert_eq!(a[i].buffer, old[i].buffer, "agent {i} keeps its buffer");
        assert!(
            archived
                .iter()
                .any(|g| g.actor == a[i].genome.actor && g.critic == a[i].genome.critic),
            "agent {i} took an archived agent"
        );
        assert_ne!(a[i].genome.hyper, old[i].genome.hyper);
    }
    for i in [2, 3] {
        assert_eq!(a[i], old[i], "agent {i} is untouched");
    }
}

#[test]
fn the_state_continues_exactly_through_a_checkpoint() {
    let emitter = PbtMeEmitter::new(&config().algo_configs(), &layout(), &Device::Cpu);
    let run = |through_msgpack: bool| {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut state = emitter.init_state(&mut rng);
        let mut archive = archive();
        for g in 0..4u64 {
            if through_msgpack {
                let bytes = rmp_serde::to_vec_named(&state).unwrap();
                state = rmp_serde::from_slice(&bytes).unwrap();
            }
            let mut rng = ChaCha8Rng::seed_from_u64(100 + g);
            generation(
                &emitter,
                &mut state,
                &mut archive,
                &mut FakeEnvs::default(),
                &mut rng,
            );
        }
        (state, archive)
    };
    let (a, b) = (run(false), run(true));
    assert_eq!(a, b);
}

#[test]
fn a_tell_without_its_ask_and_a_cell_without_an_agent_are_errors() {
    let emitter = PbtMeEmitter::new(&config().algo_configs(), &layout(), &Device::Cpu);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut state = emitter.init_state(&mut rng);
    let archive = {
        let mut a = archive();
        a.add(vec![Elite {
            params: vec![0.0; layout().num_params()],
            fitness: 1.0,
            descriptor: vec![0.5],
            reset_seed: None,
        }])
        .unwrap();
        a
    };
    let e = emitter.ask(&mut state, &archive, &mut rng).unwrap_err();
    assert!(e.to_string().contains("no PBT-ME agent"), "{e}");
    let ev = Evaluation {
        fitness: vec![1.0],
        ..Default::default()
    };
    let feedback = Feedback {
        archive: &archive,
        evaluation: &ev,
        statuses: &[AddStatus::New],
        slots: &[Some(3)],
        envs: &mut crate::eval::evaluator::NoEnvs,
    };
    let e = emitter.tell(&mut state, feedback, &mut rng).unwrap_err();
    assert!(e.to_string().contains("ask proposed 0"), "{e}");
}

#[test]
fn a_second_first_generation_starts_the_population_afresh() {
    // When no policy of the first batch enters the archive, the loop asks
    // for a first batch again: its agents replace the earlier ones.
    let emitter = PbtMeEmitter::new(&config().algo_configs(), &layout(), &Device::Cpu);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut state = emitter.init_state(&mut rng);
    let mut envs = FakeEnvs::default();
    generation(&emitter, &mut state, &mut archive(), &mut envs, &mut rng);
    let again = generation(&emitter, &mut state, &mut archive(), &mut envs, &mut rng);
    let s = pbt(&state);
    assert_eq!(s.agents.len(), 5);
    for (k, a) in s.agents.iter().enumerate() {
        assert_eq!(emitter.nets.policy(&a.genome), again[k]);
        assert!(a.buffer.is_empty(), "nothing trained");
    }
    assert!(envs.calls.is_empty());
}

/// Off the CPU the agents train as one stack (`sac::stacked`): a
/// generation told that way leaves every agent, buffer and all, where the
/// CPU's one task per agent leaves it.
#[test]
fn agents_trained_as_a_stack_match_the_cpu_path() {
    let per_agent = PbtMeEmitter::new(&config().algo_configs(), &layout(), &Device::Cpu);
    let stacked = PbtMeEmitter {
        stacked: true,
        ..PbtMeEmitter::new(&config().algo_configs(), &layout(), &Device::Cpu)
    };
    let run = |emitter: &PbtMeEmitter| {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut state = emitter.init_state(&mut rng);
        let mut archive = archive();
        for _ in 0..2 {
            generation(
                emitter,
                &mut state,
                &mut archive,
                &mut FakeEnvs::default(),
                &mut rng,
            );
        }
        state
    };
    let (a, b) = (run(&per_agent), run(&stacked));
    assert_eq!(a.agents.len(), b.agents.len());
    for (k, (x, y)) in a.agents.iter().zip(&b.agents).enumerate() {
        assert_eq!(x.buffer, y.buffer, "agent {k}'s buffer");
        assert_eq!(x.genome.hyper, y.genome.hyper);
        let (x, y) = (x.genome.flat(), y.genome.flat());
        assert!(
            x.iter().zip(&y).all(|(p, q)| (p - q).abs() < 1e-5),
            "agent {k}'s networks"
        );
    }
}
