//! What unit tests share, in one place: small configs and evaluations for
//! the emitters, and for the networks' tests flat gradients, closed-form
//! inputs and the hand-written implementation's reference values.

use candle_core::backprop::GradStore;
use candle_core::Tensor;
use rand_chacha::ChaCha8Rng;

use crate::eval::evaluator::{Envs, EvalError, Evaluation};
use crate::learn::replay::buffer::Batch;
use crate::learn::replay::transition::Transition;
use crate::nn::ParamSet;
use crate::policy::stochastic::Exploration;
use crate::policy::{LayoutInit, MlpLayout, PolicyLayout};
use crate::qd::archive::{Archive, Elite, Tessellation};
use crate::qd::emitter::Feedback;
use crate::runs::config::RunConfig;
use crate::runs::rundir::{ArchiveFile, ExportedElite};

/// A `tell`'s feedback of `evaluation`'s transitions alone: no offspring
/// filed (no statuses or slots) and no envs to roll out on.
pub fn transitions_only<'a>(archive: &'a Archive, evaluation: &'a Evaluation) -> Feedback<'a> {
    Feedback {
        archive,
        evaluation,
        statuses: &[],
        slots: &[],
        // A unit struct: leaking it allocates nothing.
        envs: Box::leak(Box::new(crate::eval::evaluator::NoEnvs)),
    }
}

/// The cpu preset for `algo`, sized for unit tests: 10 offspring, (8, 8)
/// critics, minibatches of 16, 3 PG and 4 critic steps.
pub fn small_config(algo: &str) -> RunConfig {
    let set = crate::runs::config::parse_override(&format!("algo=\"{algo}\"")).unwrap();
    let mut c = crate::runs::config::resolve("cpu", None, &[set]).unwrap();
    c.me.batch_size = 10;
    c.pga.pg_steps = 3;
    c.pga.critic_steps = 4;
    c.td3.critic_hidden = vec![8, 8];
    c.td3.batch_size = 16;
    c
}

/// One episode of `n` steps for policies of obs 3, act 2 (reward 1, cut
/// by the time limit at its end), with state descriptors `state_desc(k)`.
pub fn evaluation(n: usize, state_desc: impl Fn(usize) -> Vec<f32>) -> Evaluation {
    Evaluation {
        transitions: (0..n)
            .map(|k| Transition {
                obs: vec![k as f32 / n as f32; 3].into(),
                action: vec![0.1, -0.1],
                reward: 1.0,
                next_obs: vec![k as f32 / n as f32; 3].into(),
                terminated: false,
                truncated: k == n - 1,
                state_desc: state_desc(k),
            })
            .collect(),
        ..Default::default()
    }
}

/// A grid archive of 4 cells per dimension of `[0, 1]^dim` holding one
/// random policy of `layout` (fitness 100, at 0.1 in every dimension).
pub fn one_elite_archive(layout: &MlpLayout, dim: usize, rng: &mut ChaCha8Rng) -> Archive {
    archive_of(layout.init(rng), dim)
}

/// The same archive holding `params`.
pub fn archive_of(params: Vec<f32>, dim: usize) -> Archive {
    let mut archive = Archive::new(Tessellation::Grid {
        cells: vec![4; dim],
        low: vec![0.0; dim],
        high: vec![1.0; dim],
    });
    archive
        .add(vec![Elite {
            params,
            fitness: 100.0,
            descriptor: vec![0.1; dim],
            reset_seed: None,
        }])
        .expect("a descriptor of the archive's length");
    archive
}

/// The one elite's parameters.
pub fn the_elite(archive: &Archive) -> &[f32] {
    &archive.elites().next().expect("one elite").1.params
}

/// The gradients `grads` holds for `params`, flat (0 where there is none).
pub fn flat_grads(params: &ParamSet, grads: &GradStore) -> Vec<f32> {
    params
        .vars()
        .iter()
        .flat_map(|v| match grads.get(v.as_tensor()) {
            Some(g) => g.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            None => vec![0.0; v.as_tensor().elem_count()],
        })
        .collect()
}

pub fn column(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Closed-form inputs shared with the previous implementation's dump.
pub fn fill(n: usize, k: f32, s: f32) -> Vec<f32> {
    (0..n)
        .map(|i| ((i as f32 + 1.0) * 0.7 + k).sin() * s)
        .collect()
}

/// The hand-written implementation's losses and gradients on a fixed
/// minibatch, recorded at commit 5d006b2 (`testdata/README.md` says how).
pub fn reference(name: &str) -> Vec<f32> {
    let all: serde_json::Value =
        serde_json::from_str(include_str!("../testdata/hand-written-5d006b2.json")).unwrap();
    all[name]
        .as_array()
        .unwrap_or_else(|| panic!("{name} is not in the reference"))
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect()
}

pub fn assert_close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (k, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
            "{what}[{k}]: {g} vs {w}"
        );
    }
}

pub fn reference_batch() -> Batch {
    let b = 4;
    Batch {
        size: b,
        obs: fill(b * 3, 0.4, 1.0),
        actions: fill(b * 2, 0.5, 0.9),
        rewards: fill(b, 0.6, 2.0),
        dones: vec![0.0, 1.0, 0.0, 0.0],
        truncations: vec![0.0, 0.0, 1.0, 0.0],
        next_obs: fill(b * 3, 0.7, 1.0),
        state_descs: Vec::new(),
    }
}

/// An archive file of `layout`'s policies with one elite, `params`, in
/// cell 1 of a 2-cell grid (descriptor 0.7, fitness 3).
pub fn one_elite_archive_file(layout: PolicyLayout, params: Vec<f32>) -> ArchiveFile {
    ArchiveFile {
        task: "pong".into(),
        layout,
        tessellation: Tessellation::Grid {
            cells: vec![2],
            low: vec![0.0],
            high: vec![1.0],
        },
        qd_offset: 0.0,
        elites: vec![ExportedElite {
            cell: 1,
            descriptor: vec![0.7],
            fitness: 3.0,
            params,
            association: None,
            reset_seed: None,
        }],
        descriptor_low: vec![0.0],
        descriptor_high: vec![1.0],
        descriptor_names: vec!["a".into()],
        task_spec_hash: None,
        episode_len: None,
        format_version: 1,
        competition: Default::default(),
    }
}

/// Envs that run a made-up episode per actor: its length and rewards
/// follow from the reset seed, its actions from the actor (its first
/// parameters), so that every agent's data is its own. For policies of
/// obs 3, act 2 (PBT-ME's and the CUDA check's).
#[derive(Default)]
pub struct FakeEnvs {
    /// The number of actors of each call.
    pub calls: Vec<usize>,
}

impl Envs for FakeEnvs {
    fn explore(&mut self, e: &Exploration) -> Result<Evaluation, EvalError> {
        self.calls.push(e.actors.len());
        let mut ev = Evaluation::default();
        for (k, (actor, &seed)) in e.actors.iter().zip(e.reset_seeds).enumerate() {
            let len = 3 + (seed % 4) as usize;
            let mut ret = 0.0;
            for t in 0..len {
                let x = (seed % 1000) as f32 / 1000.0 + t as f32 * 0.1;
                let reward = (x - actor[0]) as f64;
                ret += reward;
                ev.transitions.push(Transition {
                    obs: vec![x, -x, actor[0]].into(),
                    action: vec![actor[1].tanh(), actor[2].tanh()],
                    reward,
                    next_obs: vec![x + 0.1, -x, actor[0]].into(),
                    terminated: false,
                    truncated: t + 1 == len,
                    state_desc: Vec::new(),
                });
                ev.transition_envs.push(k);
            }
            ev.fitness.push(ret);
            ev.env_steps += len as u64;
        }
        Ok(ev)
    }
}

/// Parameters trained on a device (`got`) against the CPU's (`want`), for
/// networks that took `steps` Adam steps at rates up to `lr`. Adam moves a
/// weight by up to its rate wherever a gradient is near zero, so rounding
/// can flip such a step: every value may be `2 steps lr` away. But a
/// wrong computation moves most weights by whole steps, so all but 2% of
/// the values must be within a twentieth of a step. Prints both measures.
pub fn assert_near_after_adam(want: &[f32], got: &[f32], lr: f32, steps: usize, what: &str) {
    assert_eq!(want.len(), got.len(), "{what}: the number of parameters");
    let (mut worst, mut close) = (0f32, 0usize);
    for (x, y) in want.iter().zip(got) {
        assert!(y.is_finite(), "{what}: a non-finite parameter");
        let d = (x - y).abs();
        worst = worst.max(d);
        close += usize::from(d <= 0.05 * lr);
    }
    let share = close as f64 / want.len().max(1) as f64;
    println!(
        "{what}: largest difference {worst:.2e}, {:.1}% within lr / 20",
        100.0 * share
    );
    assert!(worst <= 2.0 * steps as f32 * lr, "{what}: {worst} apart");
    assert!(
        share >= 0.98,
        "{what}: only {:.1}% within lr / 20",
        100.0 * share
    );
}

/// The device the GPU tests compare with the CPU: `CCQD_TEST_DEVICE`
/// (`cuda` unless set; `cpu` checks a test itself on a host without one).
pub fn device_under_test() -> crate::nn::DeviceKind {
    let name = std::env::var("CCQD_TEST_DEVICE").unwrap_or_else(|_| "cuda".into());
    crate::nn::DeviceKind::from_name(&name)
        .unwrap_or_else(|| panic!("CCQD_TEST_DEVICE={name:?}: cpu, cuda or cuda-tf32"))
}
