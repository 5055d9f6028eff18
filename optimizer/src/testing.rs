//! Fixtures the gradient-based emitters' unit tests share.

use rand_chacha::ChaCha8Rng;

use crate::eval::evaluator::Evaluation;
use crate::learn::replay::transition::Transition;
use crate::policy::{LayoutInit, MlpLayout};
use crate::qd::archive::{Archive, Elite, Tessellation};
use crate::runs::config::RunConfig;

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
    archive.add(vec![Elite {
        params,
        fitness: 100.0,
        descriptor: vec![0.1; dim],
        reset_seed: None,
    }]);
    archive
}

/// The one elite's parameters.
pub fn the_elite(archive: &Archive) -> &[f32] {
    &archive.elites().next().expect("one elite").1.params
}
