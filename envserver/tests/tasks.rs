//! Each built-in task checked against its documented formulas on recorded
//! states (in process, reading MuJoCo's data directly).

use std::sync::Arc;

use ccqd_envserver::env::Env;
use ccqd_envserver::task::{Data, Task};
use ccqd_envserver::{builtin, session::Session};
use ccqd_schemas::messages::env::AutoresetMode;
use rand::{Rng, SeedableRng};

fn task(name: &str) -> Arc<Task> {
    Arc::new(builtin::task(name).unwrap())
}

/// Everything a formula needs from one state.
#[derive(Clone)]
struct Snap {
    qpos: Vec<f64>,
    torso: [f64; 3],
    com: [f64; 3],
    cfrc: Vec<f64>,
}

fn snap(d: &Data, torso: usize) -> Snap {
    let m = d.model();
    let mass = m.body_mass();
    let total: f64 = mass.iter().sum();
    let mut com = [0.0; 3];
    for (b, p) in d.xipos().iter().enumerate() {
        for k in 0..3 {
            com[k] += mass[b] * p[k] / total;
        }
    }
    Snap {
        qpos: d.qpos().to_vec(),
        torso: d.xpos()[torso],
        com,
        cfrc: d.cfrc_ext().as_flattened().to_vec(),
    }
}

fn sq(a: &[f64]) -> f64 {
    a.iter().map(|x| x * x).sum()
}

/// The reward each task's README entry documents, from raw states.
fn documented_reward(name: &str, b: &Snap, a: &Snap, act: &[f64], dt: f64) -> f64 {
    let contact = 5e-4
        * a.cfrc
            .iter()
            .map(|f| f.clamp(-1.0, 1.0).powi(2))
            .sum::<f64>();
    let dist = |p: [f64; 3], g: [f64; 2]| ((p[0] - g[0]).powi(2) + (p[1] - g[1]).powi(2)).sqrt();
    match name {
        "hopper_uni" | "walker2d_uni" => (a.qpos[0] - b.qpos[0]) / dt + 1.0 - 1e-3 * sq(act),
        "halfcheetah_uni" => (a.qpos[0] - b.qpos[0]) / dt - 0.1 * sq(act),
        "ant_uni" => (a.torso[0] - b.torso[0]) / dt + 1.0 - 0.5 * sq(act) - contact,
        "ant_omni" => 1.0 - 0.5 * sq(act) - contact,
        "humanoid_uni" => 1.25 * (a.com[0] - b.com[0]) / dt + 5.0 - 0.1 * sq(act),
        "humanoid_omni" => 5.0 - 0.1 * sq(act),
        "point_maze" => -dist(a.torso, [-0.5, 0.8]),
        "ant_maze" => -dist(a.torso, [0.0, 16.0]),
        other => panic!("no formula for {other}"),
    }
}

fn main_body(name: &str) -> &'static str {
    if name == "point_maze" {
        "point"
    } else {
        "torso"
    }
}

#[test]
fn rewards_match_the_documented_formulas_on_recorded_states() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for name in builtin::names() {
        let t = task(name);
        let torso = t
            .model
            .name_to_id(
                mujoco_rs::wrappers::mj_model::MjtObjBase::mjOBJ_BODY,
                main_body(name),
            )
            .unwrap();
        let mut env = Env::new(t.clone(), 5, 250);
        env.reset(None);
        let (mut obs, mut feat) = (vec![0.0; t.obs_dim()], vec![0.0; t.desc_dim()]);
        let mut checked = 0;
        for _ in 0..20 {
            // Actions beyond the bounds too: the formula sees them clipped.
            let act: Vec<f32> = (0..t.act_dim())
                .map(|_| rng.random_range(-1.5..1.5))
                .collect();
            let clipped: Vec<f64> = act
                .iter()
                .enumerate()
                .map(|(i, &x)| (x as f64).clamp(t.act_low[i], t.act_high[i]))
                .collect();
            let before = snap(env.data(), torso);
            let flags = env.step(&act, false, &mut obs, &mut feat);
            if !flags.active {
                break;
            }
            let after = snap(env.data(), torso);
            let want = documented_reward(name, &before, &after, &clipped, t.spec.dt);
            assert!(
                (flags.reward - want).abs() <= 1e-9 * want.abs().max(1.0),
                "{name}: reward {} but formula gives {want}",
                flags.reward
            );
            checked += 1;
        }
        assert!(checked > 0, "{name}: no step checked");
    }
}

#[test]
fn observations_follow_the_gymnasium_v5_layout() {
    let t = task("hopper_uni");
    let mut env = Env::new(t.clone(), 0, 250);
    env.reset(None);
    let (mut obs, mut feat) = (vec![0.0; 11], vec![0.0; 1]);
    for _ in 0..10 {
        env.step(&[1.0, -1.0, 1.0], false, &mut obs, &mut feat);
    }
    let d = env.data();
    let want: Vec<f32> = d.qpos()[1..]
        .iter()
        .copied()
        .chain(d.qvel().iter().map(|v| v.clamp(-10.0, 10.0)))
        .map(|v| v as f32)
        .collect();
    assert_eq!(obs, want);
    // Ant: qpos[2..], qvel, then cfrc_ext of bodies 1.. clipped to [-1, 1].
    let t = task("ant_uni");
    let mut env = Env::new(t.clone(), 0, 250);
    env.reset(None);
    let (mut obs, mut feat) = (vec![0.0; 105], vec![0.0; 4]);
    for _ in 0..30 {
        env.step(&[0.3; 8], false, &mut obs, &mut feat);
    }
    let d = env.data();
    let want: Vec<f32> = d.qpos()[2..]
        .iter()
        .chain(d.qvel())
        .copied()
        .chain(
            d.cfrc_ext()[1..]
                .as_flattened()
                .iter()
                .map(|f| f.clamp(-1.0, 1.0)),
        )
        .map(|v| v as f32)
        .collect();
    assert_eq!(obs, want);
    assert!(
        want[27..].iter().any(|&f| f != 0.0),
        "the ant touches the floor after 30 steps"
    );
}

#[test]
fn terminations_follow_the_health_rules() {
    // A hopper tilted past 0.2 rad is unhealthy at once; a humanoid out of (0.8, 2.1) too.
    for (name, index, value) in [
        ("hopper_uni", 2usize, 0.3),
        ("hopper_uni", 1, 0.6),
        ("walker2d_uni", 1, 0.7),
        ("humanoid_uni", 2, 0.7),
        ("ant_uni", 2, 1.2),
    ] {
        let t = task(name);
        let mut env = Env::new(t.clone(), 0, 250);
        env.reset(None);
        let mut data = mujoco_rs::prelude::MjData::new(t.model.clone());
        data.qpos_mut().copy_from_slice(env.data().qpos());
        data.qpos_mut()[index] = value;
        data.forward();
        assert!(
            t.terminated(&data),
            "{name}: qpos[{index}] = {value} should end the episode"
        );
        data.qpos_mut().copy_from_slice(env.data().qpos());
        data.forward();
        assert!(!t.terminated(&data), "{name}: the start state is healthy");
    }
}

#[test]
fn health_ranges_are_open_except_the_ants_as_in_gymnasium() {
    // On the bound itself: Gymnasium's Ant (`min_z <= z <= max_z`) is still
    // healthy, its Hopper (`min_z < z`) is not.
    for (name, index, bound, healthy) in [
        ("ant_uni", 2usize, 1.0, true),
        ("ant_uni", 2, 0.2, true),
        ("ant_omni", 2, 1.0, true),
        ("hopper_uni", 1, 0.7, false),
        ("humanoid_uni", 2, 0.8, false),
    ] {
        let t = task(name);
        let mut data = mujoco_rs::prelude::MjData::new(t.model.clone());
        data.qpos_mut().copy_from_slice(&t.qpos_init);
        data.qpos_mut()[index] = bound;
        data.forward();
        assert_eq!(
            !t.terminated(&data),
            healthy,
            "{name}: qpos[{index}] = {bound} exactly"
        );
    }
}

#[test]
fn a_forward_velocity_of_a_missing_scalar_is_a_compile_error() {
    let hopper = include_str!("../tasks/hopper_uni.toml");
    for (of, says) in [
        (
            r#"{ source = "qpos", index = 6 }"#,
            "index 6 is past the model's nq = 6",
        ),
        (
            r#"{ source = "body_pos", body = "nose", axis = 0 }"#,
            "no body named \"nose\"",
        ),
        (
            r#"{ source = "body_pos", body = "torso", axis = 3 }"#,
            "axis 3 is not 0, 1 or 2",
        ),
    ] {
        let text = hopper.replace(r#"{ source = "qpos", index = 0 }"#, of);
        assert_ne!(text, hopper, "the hopper task reads qpos[0]");
        let def = ccqd_envserver::taskdef::TaskDef::from_toml(&text, "test").unwrap();
        let model =
            builtin::load_model(builtin::model_xml("hopper.xml").unwrap(), "hopper.xml").unwrap();
        let err = Task::compile(&def, model)
            .err()
            .expect("compile fails")
            .to_string();
        assert!(
            err.contains("forward_velocity") && err.contains(says),
            "{of}: {err}"
        );
    }
}

#[test]
fn reward_offsets_cover_random_controllers() {
    let pool = rayon::ThreadPoolBuilder::new().build().unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    for name in builtin::names() {
        let t = task(name);
        let (n, a, len) = (16usize, t.act_dim(), 250usize);
        let mut s = Session::new(t.clone(), n, 9, len as u32, AutoresetMode::Disabled);
        s.reset(&pool, None).unwrap();
        let mut fitness = vec![0.0; n];
        for _ in 0..len {
            let act: Vec<f32> = (0..n * a)
                .map(|i| rng.random_range(t.act_low[i % a]..=t.act_high[i % a]) as f32)
                .collect();
            let r = s.step(&pool, &act).unwrap();
            for (f, r) in fitness.iter_mut().zip(r.rewards.to_f64().unwrap()) {
                *f += r;
            }
        }
        let offset = t.spec.reward_offset * len as f64;
        for f in fitness {
            assert!(
                f + offset >= 0.0,
                "{name}: fitness {f} + offset {offset} < 0"
            );
        }
    }
}

#[test]
fn a_point_in_the_maze_is_stopped_by_the_wall() {
    // Pushing straight up from the start runs into the lower wall at y = -0.25.
    let t = task("point_maze");
    let mut env = Env::new(t.clone(), 0, 250);
    env.reset(None);
    let (mut obs, mut feat) = (vec![0.0; 2], vec![0.0; 2]);
    for _ in 0..40 {
        env.step(&[0.0, 1.0], false, &mut obs, &mut feat);
    }
    assert!(obs[1] < -0.25 && obs[1] > -0.35, "y = {}", obs[1]);
    // Going right first, the gap at x > 0.5 lets it through.
    let mut env = Env::new(t.clone(), 0, 250);
    env.reset(None);
    for _ in 0..15 {
        env.step(&[1.0, 0.0], false, &mut obs, &mut feat);
    }
    for _ in 0..15 {
        env.step(&[0.0, 1.0], false, &mut obs, &mut feat);
    }
    assert!(obs[0] > 0.5 && obs[1] > -0.2, "xy = {obs:?}");
}

#[test]
fn sessions_are_deterministic_whatever_the_thread_count() {
    let t = task("ant_uni");
    let run = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let mut s = Session::new(t.clone(), 13, 4, 250, AutoresetMode::NextStep);
        let mut out = vec![s.reset(&pool, None).unwrap().observations];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..50 {
            let act: Vec<f32> = (0..13 * 8).map(|_| rng.random_range(-1.0..1.0)).collect();
            out.push(s.step(&pool, &act).unwrap().observations);
        }
        out
    };
    assert!(run(1) == run(2) && run(2) == run(3));
}

#[test]
fn a_general_descriptor_names_what_is_wrong_with_it() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures");
    let toml = std::fs::read_to_string(dir.join("cart.toml")).unwrap();
    let compile = |descriptor: &str| {
        let text =
            toml.split("[descriptor]").next().unwrap().to_string() + "[descriptor]\n" + descriptor;
        let def = ccqd_envserver::taskdef::TaskDef::from_toml(&text, "test").unwrap();
        let model = mujoco_rs::prelude::MjModel::from_xml(dir.join("cart.xml")).unwrap();
        Task::compile(&def, model).map(|t| t.spec.descriptor.clone())
    };
    let err = |d: &str| compile(d).err().map(|e| e.to_string()).unwrap_or_default();
    let ok = compile(
        r#"kind = "min"
features = [{ name = "z", low = 0, high = 1, of = { source = "body_pos", body = "cart", axis = 2 } }]"#,
    )
    .unwrap();
    assert_eq!(ok.kind, ccqd_schemas::messages::env::DescriptorKind::Min);
    assert_eq!((ok.dim, ok.names), (1, vec!["z".to_string()]));
    for (descriptor, says) in [
        (
            r#"kind = "mean"
features = []"#,
            "at least one feature",
        ),
        (
            r#"kind = "mean"
features = [{ name = "q", low = 0, high = 1, of = { source = "qpos", index = 7 } }]"#,
            "index 7 is past",
        ),
        (
            r#"kind = "last"
features = [{ name = "s", low = 0, high = 1, of = { source = "sensor", name = "nope" } }]"#,
            "no sensor named \"nope\"",
        ),
        (
            r#"kind = "last"
features = [{ name = "s", low = 0, high = 1, of = { source = "sensor", name = "speed", index = 1 } }]"#,
            "index 1 is past",
        ),
        (
            r#"kind = "max"
features = [{ name = "x", low = 1, high = 1, of = { source = "qpos", index = 0 } }]"#,
            "\"x\": bounds [1, 1]",
        ),
        (
            r#"kind = "max"
features = [{ name = "x", low = 0, high = 1, of = { source = "body_pos", body = "cart", axis = 3 } }]"#,
            "axis 3",
        ),
    ] {
        let e = err(descriptor);
        assert!(e.contains(says), "{descriptor}: {e:?} should say {says:?}");
    }
}

/// The sized arena changes nothing of the physics: the same controls from
/// the same state give bit-identical trajectories with MuJoCo's own arena
/// size, for every built-in task; and a pooled `MjData` (a closed session's)
/// replays a fresh one's episode exactly.
#[test]
fn the_sized_arena_and_pooled_data_leave_every_trajectory_bit_identical() {
    use mujoco_rs::prelude::*;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    for name in builtin::names() {
        let t = task(name);
        let toml = builtin::TASKS.iter().find(|(n, _)| *n == name).unwrap().1;
        let def = ccqd_envserver::taskdef::TaskDef::from_toml(toml, name).unwrap();
        let xml = builtin::model_xml(&def.model).unwrap();
        let full = Arc::new(builtin::load_model(xml, name).unwrap());
        assert!(
            full.narena() > t.model.narena(),
            "{name}: the arena is sized down"
        );
        let mut a = MjData::new(full.clone());
        let mut b = MjData::new(t.model.clone());
        for (d, q) in [(&mut a, 0.01), (&mut b, 0.01)] {
            d.qpos_mut().iter_mut().for_each(|x| *x += q);
        }
        for _ in 0..300 {
            let ctrl: Vec<f64> = (0..t.act_dim())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            a.ctrl_mut().copy_from_slice(&ctrl);
            b.ctrl_mut().copy_from_slice(&ctrl);
            a.step();
            b.step();
        }
        assert_eq!(a.qpos(), b.qpos(), "{name}");
        assert_eq!(a.qvel(), b.qvel(), "{name}");
        assert_eq!(a.contact().len(), b.contact().len(), "{name}");
    }
    // A session built from pooled data replays a fresh session's episodes.
    let t = task("ant_uni");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let run = |t: &Arc<Task>| {
        let mut s = Session::new(t.clone(), 8, 3, 50, AutoresetMode::Disabled);
        s.reset(&pool, Some(&[1, 2, 3, 4, 5, 6, 7, 8])).unwrap();
        let mut out = Vec::new();
        for k in 0..50 {
            let a = vec![((k % 7) as f32 - 3.0) / 3.0; 8 * 8];
            out.push(s.step(&pool, &a).unwrap().observations);
        }
        out
    };
    let fresh = run(&t);
    assert!(t.pooled() >= 8, "a closed session's data is pooled");
    assert_eq!(run(&t), fresh);
}
