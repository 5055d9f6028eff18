//! Derives the velocity part of each task's reward offset empirically:
//! runs many random controllers (fresh uniform actions each step, a constant
//! action per episode, and bang-bang actions) and reports the worst mean
//! backward speed over an episode, beside the analytic bound of the other
//! reward terms. `cargo run --release -p ccqd-envserver --example reward_offsets`.

use std::sync::Arc;

use ccqd_envserver::{builtin, session::Session};
use ccqd_schemas::messages::env::AutoresetMode;
use rand::{Rng, SeedableRng};

fn main() {
    let episodes: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(300);
    let pool = rayon::ThreadPoolBuilder::new().build().unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    println!(
        "{:16} {:>10} {:>12} {:>12} {:>10}",
        "task", "episodes", "min fit/L", "mean fit/L", "offset"
    );
    for name in builtin::names() {
        let task = Arc::new(builtin::task(name).unwrap());
        let (n, a, len) = (
            100usize,
            task.act_dim(),
            task.spec.default_episode_len as usize,
        );
        let (lo, hi) = (task.act_low.clone(), task.act_high.clone());
        let mut worst = f64::INFINITY;
        let mut sum = 0.0;
        let mut count = 0;
        for batch in 0..episodes.div_ceil(n) {
            let mut s = Session::new(
                task.clone(),
                n,
                batch as u64,
                len as u32,
                AutoresetMode::Disabled,
            );
            s.reset(&pool, None).unwrap();
            let mode = batch % 3;
            let constant: Vec<f32> = (0..n * a)
                .map(|i| rng.random_range(lo[i % a]..=hi[i % a]) as f32)
                .collect();
            let mut fitness = vec![0.0; n];
            for _ in 0..len {
                let actions: Vec<f32> = match mode {
                    0 => (0..n * a).map(|i| rng.random_range(lo[i % a]..=hi[i % a]) as f32).collect(),
                    1 => constant.clone(),
                    _ => (0..n * a).map(|i| if rng.random_bool(0.5) { lo[i % a] } else { hi[i % a] } as f32).collect(),
                };
                let r = s.step(&pool, &actions).unwrap();
                for (f, (rew, act)) in fitness.iter_mut().zip(
                    r.rewards
                        .to_f64()
                        .unwrap()
                        .iter()
                        .zip(r.active.to_bool().unwrap()),
                ) {
                    if act {
                        *f += rew;
                    }
                }
            }
            for f in fitness {
                worst = worst.min(f / len as f64);
                sum += f / len as f64;
                count += 1;
            }
        }
        println!(
            "{:16} {:>10} {:>12.4} {:>12.4} {:>10.4}",
            name,
            count,
            worst,
            sum / count as f64,
            task.spec.reward_offset
        );
    }
}
