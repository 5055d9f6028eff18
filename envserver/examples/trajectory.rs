//! Prints whole trajectories of a built-in task under random actions, as
//! JSON lines, with each episode's exact start state (`qpos`, `qvel` as f64)
//! so another simulator can replay them from the same state:
//! `clients/python/tests/test_gymnasium_v5.py` steps Gymnasium's own v5 envs
//! beside these and compares observations and rewards along them.
//!
//! `cargo run -p ccqd-envserver --example trajectory -- TASK [EPISODES] [STEPS]`
//! (defaults 3 episodes of at most 200 steps; actions uniform in the action
//! space from a fixed seed).

use std::sync::Arc;

use ccqd_envserver::{builtin, env::Env};
use rand::{Rng, SeedableRng};
use serde_json::json;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: trajectory TASK [EPISODES] [STEPS]";
    let name = args.first().ok_or_else(|| anyhow::anyhow!(usage))?;
    let number = |i: usize, default: usize| -> anyhow::Result<usize> {
        args.get(i)
            .map(|s| {
                s.parse()
                    .map_err(|_| anyhow::anyhow!("{usage}: {s:?} is not a count"))
            })
            .unwrap_or(Ok(default))
    };
    let (episodes, steps) = (number(1, 3)?, number(2, 200)?);
    anyhow::ensure!(steps > 0, "{usage}: STEPS must be at least 1");
    let task = Arc::new(builtin::task(name)?);
    let (lo, hi) = (task.act_low.clone(), task.act_high.clone());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (mut obs, mut feat) = (vec![0.0; task.obs_dim()], vec![0.0; task.desc_dim()]);
    for episode in 0..episodes {
        let mut env = Env::new(task.clone(), episode as u64, steps as u32);
        env.reset(None);
        let (qpos, qvel) = (env.data().qpos().to_vec(), env.data().qvel().to_vec());
        let first = env.obs().to_vec();
        let mut trace = Vec::new();
        for _ in 0..steps {
            let action: Vec<f32> = lo
                .iter()
                .zip(&hi)
                .map(|(&l, &h)| rng.random_range(l..=h) as f32)
                .collect();
            let flags = env.step(&action, false, &mut obs, &mut feat);
            trace.push(json!({
                "action": action,
                "obs": obs,
                "reward": flags.reward,
                "terminated": flags.terminated,
                "truncated": flags.truncated,
                "unstable": flags.unstable,
            }));
            if flags.terminated || flags.truncated {
                break;
            }
        }
        println!(
            "{}",
            json!({ "task": name, "qpos": qpos, "qvel": qvel, "obs": first, "steps": trace })
        );
    }
    Ok(())
}
