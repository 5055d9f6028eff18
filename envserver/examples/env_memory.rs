//! Memory per env of each built-in task: what MuJoCo would reserve for the
//! model as written, what an env holds here (its `MjData` buffer and the
//! sized arena: `Task::bytes_per_env`), and the most arena random
//! controllers use in whole episodes. The tasks' `arena_bytes` are sized
//! from this.
//! `cargo run --release -p ccqd-envserver --example env_memory [EPISODES]`.

use std::sync::Arc;

use ccqd_envserver::taskdef::TaskDef;
use ccqd_envserver::{builtin, env::Env};
use rand::{Rng, SeedableRng};

fn main() {
    let episodes: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(50);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    println!(
        "| task | MuJoCo's arena for the model, bytes | bytes per env here | most arena used, bytes ({episodes} random episodes) |"
    );
    println!("|---|---:|---:|---:|");
    for name in builtin::names() {
        let task = Arc::new(builtin::task(name).unwrap());
        let toml = builtin::TASKS.iter().find(|(n, _)| *n == name).unwrap().1;
        let def = TaskDef::from_toml(toml, name).unwrap();
        let xml = builtin::model_xml(&def.model).unwrap();
        let as_written = builtin::load_model(xml, &def.model).unwrap().narena();
        let mut env = Env::new(task.clone(), 1, task.spec.default_episode_len);
        let (mut obs, mut feat) = (vec![0.0; task.obs_dim()], vec![0.0; task.desc_dim()]);
        let mut most = 0;
        for ep in 0..episodes {
            env.reset(Some(ep));
            loop {
                let a: Vec<f32> = (0..task.act_dim())
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect();
                let f = env.step(&a, false, &mut obs, &mut feat);
                if f.terminated || f.truncated {
                    break;
                }
            }
            most = most.max(env.data().maxuse_arena());
        }
        println!(
            "| {name} | {as_written} | {} | {most} |",
            task.bytes_per_env
        );
    }
}
