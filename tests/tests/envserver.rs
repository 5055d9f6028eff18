//! The `ccqd-envserver` binary, driven over zenoh from this process.

use std::time::Duration;

use ccqd_schemas::messages::env::*;
use ccqd_schemas::wire::codec::{self, CodecError};
use ccqd_schemas::wire::keys::EnvOp;
use ccqd_schemas::wire::net::{EnvClient, NetError};
use ccqd_schemas::{Array, ErrorCode, PROTOCOL_VERSION};
use ccqd_tests::EnvServerProcess;
use rand::{Rng, SeedableRng};

const TASKS: [&str; 9] = [
    "hopper_uni",
    "walker2d_uni",
    "halfcheetah_uni",
    "ant_uni",
    "humanoid_uni",
    "ant_omni",
    "humanoid_omni",
    "point_maze",
    "ant_maze",
];

fn open(client: &EnvClient, task: &str, n: u32, seed: u64, autoreset: AutoresetMode) -> OpenReply {
    client
        .open(&OpenRequest {
            protocol_version: PROTOCOL_VERSION,
            task: task.into(),
            num_envs: n,
            seed,
            episode_len: None,
            autoreset,
        })
        .unwrap_or_else(|e| panic!("open {task}: {e}"))
}

fn zeros(n: u32, spec: &TaskSpec) -> Array {
    let a = spec.action_space.dim();
    Array::from_f32(vec![n as u64, a as u64], &vec![0.0; n as usize * a])
}

fn remote_code(e: NetError) -> ErrorCode {
    match e {
        NetError::Codec(CodecError::Remote(r)) => r.code,
        other => panic!("expected a typed error reply, got {other}"),
    }
}

#[test]
fn every_task_opens_and_matches_its_spec() {
    let server = EnvServerProcess::start("e2e-tasks", &[]);
    let session = server.client_session();
    let client = server.client(&session);
    let info = client.info().unwrap();
    assert_eq!(info.protocol_version, PROTOCOL_VERSION);
    assert_eq!(info.server_id, "e2e-tasks");
    let names: Vec<&str> = info.tasks.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names, TASKS);
    // Gymnasium v5 observation sizes of the five robots, and action sizes.
    let dims = [
        (11, 3, 1),
        (17, 6, 2),
        (17, 6, 2),
        (105, 8, 4),
        (348, 17, 2),
        (105, 8, 2),
        (348, 17, 2),
        (2, 2, 2),
        (105, 8, 2),
    ];
    for (spec, &(obs, act, desc)) in info.tasks.iter().zip(&dims) {
        assert_eq!(
            (
                spec.observation_space.dim(),
                spec.action_space.dim(),
                spec.descriptor.dim as usize
            ),
            (obs, act, desc),
            "{}",
            spec.name
        );
        let n = 3;
        let opened = open(&client, &spec.name, n, 1, AutoresetMode::Disabled);
        assert_eq!(&opened.spec, spec);
        let reset = client.reset(opened.session_id, None).unwrap();
        assert_eq!(reset.observations.shape, vec![n as u64, obs as u64]);
        assert_eq!(reset.features.shape, vec![n as u64, desc as u64]);
        let step = client.step(opened.session_id, zeros(n, spec)).unwrap();
        assert_eq!(step.observations.shape, vec![n as u64, obs as u64]);
        assert_eq!(step.rewards.shape, vec![n as u64]);
        assert_eq!(step.features.shape, vec![n as u64, desc as u64]);
        assert!(step.active.to_bool().unwrap().iter().all(|&a| a));
        assert!(step
            .observations
            .to_f32()
            .unwrap()
            .iter()
            .all(|v| v.is_finite()));
        let closed = client.close(opened.session_id).unwrap();
        assert_eq!(closed.num_envs, n);
    }
    assert_eq!(client.info().unwrap().live_envs, 0);
}

#[test]
fn a_fallen_hopper_terminates_and_stays_done() {
    let server = EnvServerProcess::start("e2e-fall", &[]);
    let session = server.client_session();
    let client = server.client(&session);
    let opened = open(&client, "hopper_uni", 2, 3, AutoresetMode::Disabled);
    client.reset(opened.session_id, None).unwrap();
    // Full torque on every joint throws the hopper over within the episode.
    let push = Array::from_f32(vec![2, 3], &[1.0; 6]);
    let mut ended_at = None;
    for t in 0..250 {
        let r = client.step(opened.session_id, push.clone()).unwrap();
        let term = r.terminated.to_bool().unwrap();
        if term.iter().all(|&x| x) {
            ended_at = Some(t);
            assert!(r.truncated.to_bool().unwrap().iter().all(|&x| !x));
            break;
        }
    }
    let t = ended_at.expect("a hopper under full torque falls within 250 steps");
    assert!(t < 249, "terminated, not truncated");
    // Finished envs are not simulated again: flags stay, reward 0, inactive.
    let r = client.step(opened.session_id, push).unwrap();
    assert!(r.terminated.to_bool().unwrap().iter().all(|&x| x));
    assert!(r.active.to_bool().unwrap().iter().all(|&x| !x));
    assert_eq!(r.rewards.to_f64().unwrap(), vec![0.0, 0.0]);
}

#[test]
fn next_step_autoreset_resets_the_step_after_the_end() {
    let server = EnvServerProcess::start("e2e-autoreset", &[]);
    let session = server.client_session();
    let client = server.client(&session);
    let opened = client
        .open(&OpenRequest {
            protocol_version: PROTOCOL_VERSION,
            task: "halfcheetah_uni".into(),
            num_envs: 2,
            seed: 0,
            episode_len: Some(5),
            autoreset: AutoresetMode::NextStep,
        })
        .unwrap();
    client.reset(opened.session_id, None).unwrap();
    for t in 0..5 {
        let r = client
            .step(opened.session_id, zeros(2, &opened.spec))
            .unwrap();
        assert_eq!(r.truncated.to_bool().unwrap(), vec![t == 4; 2], "step {t}");
    }
    let r = client
        .step(opened.session_id, zeros(2, &opened.spec))
        .unwrap();
    assert_eq!(
        r.active.to_bool().unwrap(),
        vec![false; 2],
        "the autoreset step simulates nothing"
    );
    assert_eq!(r.truncated.to_bool().unwrap(), vec![false; 2]);
    assert_eq!(r.rewards.to_f64().unwrap(), vec![0.0; 2]);
    let r = client
        .step(opened.session_id, zeros(2, &opened.spec))
        .unwrap();
    assert_eq!(
        r.active.to_bool().unwrap(),
        vec![true; 2],
        "then the new episode runs"
    );
}

#[test]
fn an_ant_at_rest_has_all_four_feet_on_the_floor_and_a_hopper_in_the_air_none() {
    let server = EnvServerProcess::start("e2e-contact", &["--tasks", "ant_uni,hopper_uni"]);
    let session = server.client_session();
    let client = server.client(&session);
    let ant = open(&client, "ant_uni", 2, 0, AutoresetMode::Disabled);
    client.reset(ant.session_id, None).unwrap();
    let mut last = None;
    for _ in 0..150 {
        last = Some(client.step(ant.session_id, zeros(2, &ant.spec)).unwrap());
    }
    // Features are of the state before the last step: after it drops and
    // bounces, the unpowered ant rests on its four ankles.
    assert_eq!(last.unwrap().features.to_f32().unwrap(), vec![1.0; 8]);
    let hopper = open(&client, "hopper_uni", 2, 0, AutoresetMode::Disabled);
    let reset = client.reset(hopper.session_id, None).unwrap();
    // The hopper starts with its foot 4 cm above the floor.
    assert_eq!(reset.features.to_f32().unwrap(), vec![0.0; 2]);
}

fn rollout(client: &EnvClient, task: &str, seed: u64, steps: usize) -> Vec<Vec<u8>> {
    let opened = open(client, task, 8, seed, AutoresetMode::NextStep);
    let a = opened.spec.action_space.dim();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = vec![codec::encode(&client.reset(opened.session_id, None).unwrap()).unwrap()];
    for _ in 0..steps {
        let actions: Vec<f32> = (0..8 * a).map(|_| rng.random_range(-1.0..1.0)).collect();
        let r = client
            .step(
                opened.session_id,
                Array::from_f32(vec![8, a as u64], &actions),
            )
            .unwrap();
        out.push(codec::encode(&r).unwrap());
    }
    client.close(opened.session_id).unwrap();
    out
}

#[test]
fn results_are_bit_identical_across_thread_counts() {
    let one = EnvServerProcess::start(
        "e2e-det-1",
        &["--threads", "1", "--tasks", "hopper_uni,ant_uni"],
    );
    let two = EnvServerProcess::start(
        "e2e-det-2",
        &["--threads", "2", "--tasks", "hopper_uni,ant_uni"],
    );
    let (s1, s2) = (one.client_session(), two.client_session());
    let (c1, c2) = (one.client(&s1), two.client(&s2));
    for task in ["hopper_uni", "ant_uni"] {
        let a = rollout(&c1, task, 11, 120);
        let b = rollout(&c2, task, 11, 120);
        assert!(a == b, "{task}: replies differ between 1 and 2 threads");
        // And a different seed gives a different rollout, so the check can fail.
        assert!(rollout(&c1, task, 12, 5) != a[..6].to_vec());
    }
}

#[test]
fn per_env_reset_seeds_reproduce_episodes() {
    let server = EnvServerProcess::start("e2e-seeds", &["--tasks", "walker2d_uni"]);
    let session = server.client_session();
    let client = server.client(&session);
    let s1 = open(&client, "walker2d_uni", 3, 100, AutoresetMode::Disabled);
    let s2 = open(&client, "walker2d_uni", 3, 200, AutoresetMode::Disabled);
    let r1 = client.reset(s1.session_id, Some(vec![5, 6, 7])).unwrap();
    let r2 = client.reset(s2.session_id, Some(vec![5, 6, 7])).unwrap();
    assert_eq!(r1, r2, "per-env seeds override the session seed");
    let r3 = client.reset(s1.session_id, Some(vec![7, 6, 5])).unwrap();
    let (o1, o3) = (
        r1.observations.to_f32().unwrap(),
        r3.observations.to_f32().unwrap(),
    );
    assert_eq!(o1[..17], o3[34..], "env 0 seeded 5 equals env 2 seeded 5");
    assert_ne!(o1[..17], o1[17..34]);
}

#[test]
fn many_clients_step_their_sessions_at_once() {
    let server = EnvServerProcess::start("e2e-many", &["--tasks", "hopper_uni"]);
    let reference = {
        let session = server.client_session();
        rollout(&server.client(&session), "hopper_uni", 21, 40)
    };
    let endpoint = server.endpoint();
    let handles: Vec<_> = (0..4)
        .map(|_| {
            let endpoint = endpoint.clone();
            std::thread::spawn(move || {
                let session = ccqd_tests::client_session(&[endpoint]);
                let client = ccqd_tests::connect(&session, "e2e-many");
                rollout(&client, "hopper_uni", 21, 40)
            })
        })
        .collect();
    for h in handles {
        assert!(
            h.join().unwrap() == reference,
            "a concurrent client saw different results"
        );
    }
}

#[test]
fn idle_sessions_expire() {
    let server = EnvServerProcess::start(
        "e2e-idle",
        &["--tasks", "hopper_uni", "--idle-timeout", "0.5"],
    );
    let session = server.client_session();
    let client = server.client(&session);
    let opened = open(&client, "hopper_uni", 4, 0, AutoresetMode::Disabled);
    client.reset(opened.session_id, None).unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let e = client
        .step(opened.session_id, zeros(4, &opened.spec))
        .unwrap_err();
    assert_eq!(remote_code(e), ErrorCode::UnknownSession);
    assert_eq!(client.info().unwrap().live_envs, 0);
}

/// One server for the bad-input cases, each a test below.
fn bad_input_server(id: &str) -> (EnvServerProcess, zenoh::Session) {
    let server = EnvServerProcess::start(
        id,
        &[
            "--tasks",
            "hopper_uni",
            "--max-envs",
            "64",
            "--max-request-bytes",
            "65536",
        ],
    );
    let session = server.client_session();
    (server, session)
}

fn hopper(client: &EnvClient, n: u32) -> OpenReply {
    let o = open(client, "hopper_uni", n, 0, AutoresetMode::Disabled);
    client.reset(o.session_id, None).unwrap();
    o
}

/// After a bad request the server still serves a good one.
fn still_serves(server: &mut EnvServerProcess, client: &EnvClient, good: &OpenReply) {
    assert!(server.is_running(), "the server process died");
    client
        .step(good.session_id, zeros(good.num_envs, &good.spec))
        .expect("other sessions keep working");
}

#[test]
fn bad_input_wrong_action_shape() {
    let (mut server, session) = bad_input_server("bad-shape");
    let client = server.client(&session);
    let s = hopper(&client, 4);
    let good = hopper(&client, 2);
    for shape in [vec![4u64, 2], vec![3, 3], vec![12]] {
        let n: u64 = shape.iter().product();
        let e = client
            .step(s.session_id, Array::from_f32(shape, &vec![0.0; n as usize]))
            .unwrap_err();
        assert_eq!(remote_code(e), ErrorCode::InvalidShape);
    }
    // Bytes that do not match the declared shape.
    let mut a = Array::from_f32(vec![4, 3], &[0.0; 12]);
    a.data.truncate(40);
    assert_eq!(
        remote_code(client.step(s.session_id, a).unwrap_err()),
        ErrorCode::InvalidShape
    );
    // A dtype that is not a float.
    let a = Array::from_bool(vec![4, 3], &[false; 12]);
    assert_eq!(
        remote_code(client.step(s.session_id, a).unwrap_err()),
        ErrorCode::InvalidShape
    );
    still_serves(&mut server, &client, &good);
}

#[test]
fn bad_input_nan_and_infinite_actions() {
    let (mut server, session) = bad_input_server("bad-nan");
    let client = server.client(&session);
    let s = hopper(&client, 2);
    let good = hopper(&client, 2);
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut v = [0.0f32; 6];
        v[4] = bad;
        let e = client
            .step(s.session_id, Array::from_f32(vec![2, 3], &v))
            .unwrap_err();
        assert_eq!(remote_code(e), ErrorCode::InvalidValue);
    }
    // The rejected session is untouched and steps normally afterwards.
    client.step(s.session_id, zeros(2, &s.spec)).unwrap();
    still_serves(&mut server, &client, &good);
}

#[test]
fn bad_input_unknown_session_and_task() {
    let (mut server, session) = bad_input_server("bad-unknown");
    let client = server.client(&session);
    let good = hopper(&client, 2);
    assert_eq!(
        remote_code(
            client
                .step(good.session_id + 1000, zeros(2, &good.spec))
                .unwrap_err()
        ),
        ErrorCode::UnknownSession
    );
    assert_eq!(
        remote_code(client.reset(12345, None).unwrap_err()),
        ErrorCode::UnknownSession
    );
    assert_eq!(
        remote_code(client.close(12345).unwrap_err()),
        ErrorCode::UnknownSession
    );
    let e = client
        .open(&OpenRequest {
            protocol_version: PROTOCOL_VERSION,
            task: "nope".into(),
            num_envs: 1,
            seed: 0,
            episode_len: None,
            autoreset: AutoresetMode::Disabled,
        })
        .unwrap_err();
    assert_eq!(remote_code(e), ErrorCode::UnknownTask);
    still_serves(&mut server, &client, &good);
}

#[test]
fn bad_input_too_many_envs() {
    let (mut server, session) = bad_input_server("bad-cap");
    let client = server.client(&session);
    let good = hopper(&client, 32);
    let req = |n| OpenRequest {
        protocol_version: PROTOCOL_VERSION,
        task: "hopper_uni".into(),
        num_envs: n,
        seed: 0,
        episode_len: None,
        autoreset: AutoresetMode::Disabled,
    };
    assert_eq!(
        remote_code(client.open(&req(33)).unwrap_err()),
        ErrorCode::TooManyEnvs
    );
    assert_eq!(
        remote_code(client.open(&req(0)).unwrap_err()),
        ErrorCode::InvalidValue
    );
    let fits = client.open(&req(32)).unwrap();
    client.close(fits.session_id).unwrap();
    still_serves(&mut server, &client, &good);
}

/// Over zenoh, one malformed request per operation (every kind of bad
/// bytes, per operation, is envserver's `Service` unit tests' matter).
#[test]
fn bad_input_malformed_bytes_and_oversized_requests() {
    let (mut server, session) = bad_input_server("bad-bytes");
    let client = server.client(&session);
    let good = hopper(&client, 2);
    for op in EnvOp::ALL {
        let reply = client.call_raw(op, vec![0xc1]).unwrap();
        match codec::decode_reply::<()>(&reply).unwrap_err() {
            CodecError::Remote(r) => assert_eq!(r.code, ErrorCode::Malformed, "{}", op.as_str()),
            other => panic!("{other}"),
        }
    }
    let huge = client.call_raw(EnvOp::Step, vec![0u8; 70_000]).unwrap();
    match codec::decode_reply::<()>(&huge).unwrap_err() {
        CodecError::Remote(r) => assert_eq!(r.code, ErrorCode::TooLarge),
        other => panic!("{other}"),
    }
    still_serves(&mut server, &client, &good);
}

#[test]
fn bad_input_wrong_protocol_version() {
    let (mut server, session) = bad_input_server("bad-version");
    let client = server.client(&session);
    let good = hopper(&client, 2);
    let req = StepRequest {
        protocol_version: 99,
        session_id: good.session_id,
        actions: zeros(2, &good.spec),
    };
    let reply = client
        .call_raw(EnvOp::Step, codec::encode(&req).unwrap())
        .unwrap();
    match codec::decode_reply::<StepReply>(&reply).unwrap_err() {
        CodecError::Remote(r) => {
            assert_eq!(r.code, ErrorCode::VersionMismatch);
            assert!(
                r.message.contains("99") && r.message.contains('1'),
                "{}",
                r.message
            );
        }
        other => panic!("{other}"),
    }
    still_serves(&mut server, &client, &good);
}

#[test]
fn bad_input_step_before_reset_and_wrong_seed_count() {
    let (mut server, session) = bad_input_server("bad-order");
    let client = server.client(&session);
    let good = hopper(&client, 2);
    let fresh = open(&client, "hopper_uni", 2, 0, AutoresetMode::Disabled);
    assert_eq!(
        remote_code(
            client
                .step(fresh.session_id, zeros(2, &fresh.spec))
                .unwrap_err()
        ),
        ErrorCode::BadState
    );
    assert_eq!(
        remote_code(client.reset(fresh.session_id, Some(vec![1])).unwrap_err()),
        ErrorCode::InvalidValue
    );
    still_serves(&mut server, &client, &good);
}

#[test]
fn exploding_physics_ends_the_env_with_a_flag_and_a_custom_model_is_served() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures");
    let model = dir.join("slider.xml");
    let task = dir.join("slider.toml");
    let mut server = EnvServerProcess::start(
        "bad-physics",
        &[
            "--model",
            model.to_str().unwrap(),
            "--task",
            task.to_str().unwrap(),
        ],
    );
    let session = server.client_session();
    let client = server.client(&session);
    let info = client.info().unwrap();
    assert_eq!(info.tasks.len(), 1);
    assert_eq!(info.tasks[0].name, "slider");
    assert_eq!(
        (
            info.tasks[0].observation_space.dim(),
            info.tasks[0].action_space.dim()
        ),
        (2, 1)
    );
    let o = open(&client, "slider", 2, 0, AutoresetMode::Disabled);
    client.reset(o.session_id, None).unwrap();
    // Env 0 idles, env 1 is driven with a 1e15 N motor.
    let r = client
        .step(o.session_id, Array::from_f32(vec![2, 1], &[0.0, 1.0]))
        .unwrap();
    assert_eq!(r.unstable.to_bool().unwrap(), vec![false, true]);
    assert_eq!(r.terminated.to_bool().unwrap(), vec![false, true]);
    assert!(r
        .observations
        .to_f32()
        .unwrap()
        .iter()
        .all(|v| v.is_finite()));
    assert!(r.rewards.to_f64().unwrap().iter().all(|v| v.is_finite()));
    // The stable env keeps going; the server keeps serving.
    let r = client
        .step(o.session_id, Array::from_f32(vec![2, 1], &[0.0, 0.0]))
        .unwrap();
    assert_eq!(r.active.to_bool().unwrap(), vec![true, false]);
    assert!(server.is_running());
}

/// A rollout request of `n` (8, 8) policies on hopper_uni, parameters from `rng`.
fn rollout_request(
    n: usize,
    rng: &mut impl Rng,
) -> ccqd_schemas::messages::rollout::RolloutRequest {
    let layout = ccqd_schemas::nets::mlp::MlpLayout::new(11, &[8, 8], 3);
    let p = layout.num_params();
    let params: Vec<f32> = (0..n * p).map(|_| rng.random_range(-0.6..0.6)).collect();
    ccqd_schemas::messages::rollout::RolloutRequest {
        protocol_version: PROTOCOL_VERSION,
        task: "hopper_uni".into(),
        layout: layout.sizes.iter().map(|&s| s as u32).collect(),
        params: Array::from_f32(vec![n as u64, p as u64], &params),
        seeds: (0..n as u64).map(|i| 100 + i).collect(),
        episode_len: Some(200),
        transitions: true,
    }
}

/// A server-side rollout equals the same episodes stepped over a session
/// with the protocol's MLP and episode accounting: fitness, descriptors,
/// step counts and every transition, in step-major order.
#[test]
fn a_rollout_equals_the_same_episodes_stepped_one_request_at_a_time() {
    use ccqd_schemas::episodes::Episodes;
    use ccqd_schemas::nets::mlp::{forward, MlpLayout};
    let server = EnvServerProcess::start("e2e-rollout", &["--tasks", "hopper_uni"]);
    let session = server.client_session();
    let client = server.client(&session);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let n = 6;
    let req = rollout_request(n, &mut rng);
    let got = client.rollout(&req).unwrap();

    let layout = MlpLayout {
        sizes: req.layout.iter().map(|&s| s as usize).collect(),
    };
    let (p, offsets) = (layout.num_params(), layout.offsets());
    let params = req.params.to_f32().unwrap();
    let o = client
        .open(&OpenRequest {
            protocol_version: PROTOCOL_VERSION,
            task: "hopper_uni".into(),
            num_envs: n as u32,
            seed: 0,
            episode_len: req.episode_len,
            autoreset: AutoresetMode::Disabled,
        })
        .unwrap();
    let mut obs = client
        .reset(o.session_id, Some(req.seeds.clone()))
        .unwrap()
        .observations
        .to_f32()
        .unwrap();
    let mut ep = Episodes::new(n, 1, DescriptorKind::FeetContact);
    let (mut env_col, mut act_col, mut feat_col) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..200 {
        let mut actions = vec![0.0f32; n * 3];
        for k in 0..n {
            if ep.done()[k] {
                continue;
            }
            let (mut x, mut y) = (obs[k * 11..(k + 1) * 11].to_vec(), Vec::new());
            forward(&offsets, &params[k * p..(k + 1) * p], &mut x, &mut y);
            actions[k * 3..(k + 1) * 3].copy_from_slice(&x);
        }
        let r = client
            .step(o.session_id, Array::from_f32(vec![n as u64, 3], &actions))
            .unwrap();
        let (rw, f) = (r.rewards.to_f64().unwrap(), r.features.to_f32().unwrap());
        let (te, tr, ac) = (
            r.terminated.to_bool().unwrap(),
            r.truncated.to_bool().unwrap(),
            r.active.to_bool().unwrap(),
        );
        for k in 0..n {
            if ep.record(k, ac[k], rw[k], &f[k..k + 1], te[k], tr[k]) {
                env_col.push(k as i32);
                act_col.extend_from_slice(&actions[k * 3..(k + 1) * 3]);
                feat_col.push(f[k]);
            }
        }
        obs = r.observations.to_f32().unwrap();
        if ep.all_done() {
            break;
        }
    }
    let (fitness, descriptors, valid) = ep.finish();
    assert_eq!(got.fitness.to_f64().unwrap(), fitness);
    assert_eq!(got.descriptors.to_f32().unwrap(), descriptors);
    let steps: Vec<i32> = valid.iter().map(|&v| v as i32).collect();
    assert_eq!(got.env_steps.to_i32().unwrap(), steps);
    let t = got.transitions.unwrap();
    assert_eq!(t.env.to_i32().unwrap(), env_col);
    assert_eq!(t.actions.to_f32().unwrap(), act_col);
    // Each transition's state descriptor is its step's features.
    assert_eq!(t.features.unwrap().to_f32().unwrap(), feat_col);
    assert!(feat_col.contains(&1.0) && feat_col.contains(&0.0));
    assert!(fitness.iter().any(|&f| f != 0.0));
    assert_eq!(
        server_live_envs(&client),
        n as u64,
        "only this test's session is live: the rollout's envs were released"
    );
}

fn server_live_envs(client: &EnvClient) -> u64 {
    client.info().unwrap().live_envs
}

#[test]
fn bad_input_rollouts() {
    use ccqd_schemas::messages::rollout::RolloutRequest;
    let (mut server, session) = bad_input_server("bad-rollout");
    let client = server.client(&session);
    let good = hopper(&client, 2);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let base = rollout_request(2, &mut rng);
    let check = |what: &str, req: RolloutRequest, code: ErrorCode| {
        let e = client.rollout(&req).unwrap_err();
        assert_eq!(remote_code(e), code, "{what}");
    };
    check(
        "layout not fitting the task",
        RolloutRequest {
            layout: vec![10, 8, 8, 3],
            ..base.clone()
        },
        ErrorCode::InvalidShape,
    );
    check(
        "zero-width layer",
        RolloutRequest {
            layout: vec![11, 0, 3],
            ..base.clone()
        },
        ErrorCode::InvalidShape,
    );
    let mut short = base.clone();
    short.params.shape = vec![2, 10];
    short.params.data.truncate(80);
    check("params of the wrong shape", short, ErrorCode::InvalidShape);
    let mut nan = base.clone();
    nan.params.data[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
    check("NaN parameters", nan, ErrorCode::InvalidValue);
    check(
        "no seeds",
        RolloutRequest {
            seeds: vec![],
            ..base.clone()
        },
        ErrorCode::InvalidValue,
    );
    check(
        "seeds not matching the policies",
        RolloutRequest {
            seeds: vec![1, 2, 3],
            ..base.clone()
        },
        ErrorCode::InvalidShape,
    );
    check(
        "unknown task",
        RolloutRequest {
            task: "nope".into(),
            ..base.clone()
        },
        ErrorCode::UnknownTask,
    );
    check(
        "zero episode length",
        RolloutRequest {
            episode_len: Some(0),
            ..base.clone()
        },
        ErrorCode::InvalidValue,
    );
    // 2 envs are live; 63 more would pass the cap of 64.
    let many = rollout_request(63, &mut rng);
    check("more envs than the cap", many, ErrorCode::TooManyEnvs);
    // 100 policies of (8, 8) are ~78 kB, over this server's 64 KiB limit:
    // the client refuses it unsent, and sent anyway it gets `too_large`.
    let big = rollout_request(100, &mut rng);
    assert!(matches!(
        client.rollout(&big),
        Err(NetError::TooLarge { .. })
    ));
    let reply = client
        .call_raw(EnvOp::Rollout, codec::encode(&big).unwrap())
        .unwrap();
    match codec::decode_reply::<()>(&reply).unwrap_err() {
        CodecError::Remote(r) => assert_eq!(r.code, ErrorCode::TooLarge),
        other => panic!("{other}"),
    }
    client.rollout(&base).expect("a good rollout still runs");
    still_serves(&mut server, &client, &good);
}

#[test]
fn replies_larger_than_a_batch_arrive_whole() {
    // 100 humanoid envs: a reset reply of 100 x 348 observations is ~140 kB,
    // fragmented over several zenoh batches. A reply sent from the query
    // callback must get them all out: with zenoh's transmitter on the same
    // single worker as the callback (a runtime layout tried for its shorter
    // round trips) it waits for batches that never drain, and times out.
    let server = EnvServerProcess::start("big-replies", &[]);
    let session = server.client_session();
    let client = server.client(&session);
    let spec = client
        .info()
        .unwrap()
        .tasks
        .into_iter()
        .find(|t| t.name == "humanoid_uni")
        .unwrap();
    let opened = open(&client, "humanoid_uni", 100, 3, AutoresetMode::Disabled);
    let obs_dim = spec.observation_space.dim() as u64;
    for _ in 0..3 {
        let reset = client
            .reset(opened.session_id, None)
            .expect("a large reset reply");
        assert_eq!(reset.observations.shape, vec![100, obs_dim]);
        assert!(
            reset.observations.data.len() > 100_000,
            "the reply spans several batches"
        );
        let step = client
            .step(opened.session_id, zeros(100, &spec))
            .expect("a large step reply");
        assert_eq!(step.observations.shape, vec![100, obs_dim]);
    }
}

#[test]
fn a_wildcard_spec_query_sees_every_server_each_on_its_own_key() {
    use zenoh::Wait;
    let ids = ["disc-a", "disc-b", "disc-c"];
    let servers: Vec<EnvServerProcess> = ids
        .iter()
        .map(|id| EnvServerProcess::start(id, &["--tasks", "point_maze"]))
        .collect();
    let endpoints: Vec<String> = servers.iter().map(|s| s.endpoint()).collect();
    let session = ccqd_tests::client_session(&endpoints);
    for id in ids {
        ccqd_tests::connect(&session, id); // each answers
    }
    // Zenoh's default consolidation merges replies on the same key: each
    // server replies on its own, so a plain get sees all three.
    let bytes = codec::encode(&SpecRequest {
        protocol_version: PROTOCOL_VERSION,
    })
    .unwrap();
    let replies = session
        .get("ccqd/env/*/spec")
        .payload(bytes)
        .timeout(Duration::from_secs(3))
        .wait()
        .unwrap();
    let mut keys = Vec::new();
    while let Ok(reply) = replies.recv() {
        let sample = reply.result().unwrap();
        let info: ServerInfo = codec::decode_reply(&sample.payload().to_bytes()).unwrap();
        assert_eq!(
            sample.key_expr().as_str(),
            format!("ccqd/env/{}/spec", info.server_id)
        );
        keys.push(info.server_id);
    }
    keys.sort();
    assert_eq!(keys, ids);
    let found = ccqd_schemas::wire::net::discover(&session, Duration::from_secs(3)).unwrap();
    let found: Vec<&str> = found.iter().map(|i| i.server_id.as_str()).collect();
    assert_eq!(found, ids);
}

/// Rollouts of two clients run side by side: every reply waits 1.5 s on the
/// server (`--delay-ms`), so one after the other the second would end 3 s
/// after both were sent.
#[test]
fn rollouts_from_two_clients_overlap_in_time() {
    if std::thread::available_parallelism().map_or(1, |n| n.get()) < 2 {
        eprintln!("skipped: one core runs one rollout at a time");
        return;
    }
    let delay = Duration::from_millis(1500);
    let server = ccqd_tests::faulty_server(
        "e2e-overlap",
        &["--tasks", "hopper_uni", "--delay-ms", "1500"],
    );
    let session = server.client_session();
    let clients = [server.client(&session), server.client(&session)];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let requests = [rollout_request(4, &mut rng), rollout_request(4, &mut rng)];
    let start = std::time::Instant::now();
    let spans: Vec<(Duration, Duration)> = std::thread::scope(|s| {
        let handles: Vec<_> = clients
            .iter()
            .zip(&requests)
            .map(|(c, r)| {
                s.spawn(move || {
                    let sent = start.elapsed();
                    c.rollout(r).unwrap();
                    (sent, start.elapsed())
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let last_sent = spans.iter().map(|s| s.0).max().unwrap();
    let first_done = spans.iter().map(|s| s.1).min().unwrap();
    let last_done = spans.iter().map(|s| s.1).max().unwrap();
    assert!(
        last_sent < first_done,
        "the two requests overlap: {spans:?}"
    );
    assert!(
        last_done < delay * 2 - Duration::from_millis(300),
        "both ran at once, not one after the other: {spans:?}"
    );
}

/// A memory figure of process `pid` in bytes, from Linux's
/// `/proc/PID/status`: `VmRSS` (resident now) or `VmHWM` (peak resident).
fn memory(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap();
    kb * 1024
}

/// The size limit bounds memory too: a request far over it is dropped by
/// the transport before it is reassembled; one just over it gets a typed
/// `too_large`; the server serves on.
#[test]
fn an_oversized_request_does_not_raise_the_servers_memory_beyond_its_limit() {
    use zenoh::Wait;
    let limit: usize = 4 << 20;
    let mut server = EnvServerProcess::start(
        "e2e-big",
        &[
            "--tasks",
            "point_maze",
            "--max-request-bytes",
            &limit.to_string(),
        ],
    );
    let session = server.client_session();
    let client = server.client(&session);
    client.info().unwrap();
    let pid = server.0.child.id();
    let before = memory(pid, "VmHWM");
    let get = |bytes: usize| {
        let replies = session
            .get("ccqd/env/e2e-big/step")
            .payload(vec![0x80u8; bytes])
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap();
        let mut got = Vec::new();
        while let Ok(r) = replies.recv() {
            // zenoh's own "Timeout" error reply is no reply from the server.
            if let Ok(sample) = r.result() {
                got.push(sample.payload().to_bytes().into_owned());
            }
        }
        got
    };
    let far_over = get(96 << 20);
    assert!(far_over.is_empty(), "dropped by the transport: no reply");
    let grown = memory(pid, "VmHWM").saturating_sub(before);
    eprintln!("peak RSS grew by {grown} bytes for a 96 MiB request, limit {limit}");
    assert!(
        grown < 2 * limit as u64 + (4 << 20),
        "a 96 MiB request raised the peak RSS by {grown} bytes for a limit of {limit}"
    );
    let just_over = get(limit + 1000);
    assert_eq!(just_over.len(), 1);
    let e = codec::decode_reply::<StepReply>(&just_over[0]).unwrap_err();
    assert!(
        matches!(e, CodecError::Remote(ref r) if r.code == ErrorCode::TooLarge),
        "{e:?}"
    );
    client.info().unwrap();
    assert!(server.is_running());
}

/// A finite f64 action beyond f32's range is clipped to the action space
/// like any other, not refused as infinite; session ids stay below 2^53.
#[test]
fn huge_finite_f64_actions_are_clipped_and_session_ids_fit_a_double() {
    let server = EnvServerProcess::start("e2e-huge-action", &["--tasks", "hopper_uni"]);
    let session = server.client_session();
    let client = server.client(&session);
    let mut obs = Vec::new();
    for action in [1e300f64, 1.0] {
        let o = open(&client, "hopper_uni", 1, 0, AutoresetMode::Disabled);
        assert!(o.session_id < 1 << 53, "{}", o.session_id);
        client.reset(o.session_id, Some(vec![9])).unwrap();
        let r = client
            .step(
                o.session_id,
                Array::from_f64(vec![1, 3], &[action, -action, action]),
            )
            .unwrap();
        obs.push(r.observations.to_f32().unwrap());
    }
    assert_eq!(obs[0], obs[1], "1e300 acts as the bound 1.0");
}

/// Envs' memory is reused across sessions (resident memory does not climb
/// over open/close cycles), and the byte cap refuses what would exceed it.
#[test]
fn sessions_reuse_env_memory_and_the_cap_counts_bytes() {
    let per_env = ccqd_envserver::builtin::task("hopper_uni")
        .unwrap()
        .bytes_per_env;
    let cap = 3000 * per_env;
    let server = EnvServerProcess::start(
        "e2e-mem",
        &["--tasks", "hopper_uni", "--max-env-bytes", &cap.to_string()],
    );
    let session = server.client_session();
    let client = server.client(&session);
    let pid = server.0.child.id();
    let mut after = Vec::new();
    for c in 0..5 {
        let o = open(&client, "hopper_uni", 2000, c, AutoresetMode::NextStep);
        client.reset(o.session_id, None).unwrap();
        client
            .step(o.session_id, Array::from_f32(vec![2000, 3], &[0.1; 6000]))
            .unwrap();
        client.close(o.session_id).unwrap();
        after.push(memory(pid, "VmRSS"));
    }
    let ratio = after[4] as f64 / after[0] as f64;
    assert!(ratio < 1.5, "resident memory climbs: {after:?}");
    // 3000 envs' worth of bytes: 2000 fit, 2000 more do not, whatever --max-envs says.
    let held = open(&client, "hopper_uni", 2000, 9, AutoresetMode::Disabled);
    let refused = client
        .open(&OpenRequest {
            protocol_version: PROTOCOL_VERSION,
            task: "hopper_uni".into(),
            num_envs: 2000,
            seed: 0,
            episode_len: None,
            autoreset: AutoresetMode::Disabled,
        })
        .unwrap_err();
    assert_eq!(remote_code(refused), ErrorCode::TooManyEnvs);
    assert_eq!(
        client.info().unwrap().live_envs,
        2000,
        "a refusal holds nothing"
    );
    client.close(held.session_id).unwrap();
    open(&client, "hopper_uni", 2000, 10, AutoresetMode::Disabled);
}

/// The golden files hold real hopper_uni values: the spec the server
/// serves, and its exact reply to the golden rollout request.
#[test]
fn the_golden_spec_and_rollout_are_what_the_server_answers() {
    let server = EnvServerProcess::start("e2e-golden", &["--tasks", "hopper_uni"]);
    let session = server.client_session();
    let client = server.client(&session);
    let info = client.info().unwrap();
    assert_eq!(info.tasks, ccqd_schemas::golden::server_info().tasks);
    let got = client
        .rollout(&ccqd_schemas::golden::rollout_request())
        .unwrap();
    let want = ccqd_schemas::golden::rollout_reply();
    // Exact on this machine; to 1e-5 elsewhere (the policy's products take
    // an FMA path only where the CPU has FMA).
    let close = |a: &Array, b: &Array, what: &str| {
        assert_eq!((a.dtype, &a.shape), (b.dtype, &b.shape), "{what}");
        match a.dtype {
            ccqd_schemas::DType::F32 | ccqd_schemas::DType::F64 => {
                for (x, y) in a.to_f64().unwrap().iter().zip(b.to_f64().unwrap()) {
                    assert!(
                        (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                        "{what}: {x} vs {y}"
                    );
                }
            }
            _ => assert_eq!(a.data, b.data, "{what}"),
        }
    };
    close(&got.fitness, &want.fitness, "fitness");
    close(&got.descriptors, &want.descriptors, "descriptors");
    close(&got.env_steps, &want.env_steps, "env_steps");
    close(&got.unstable, &want.unstable, "unstable");
    let (g, w) = (got.transitions.unwrap(), want.transitions.unwrap());
    close(&g.step, &w.step, "step");
    close(&g.env, &w.env, "env");
    close(&g.observations, &w.observations, "observations");
    close(&g.actions, &w.actions, "actions");
    close(&g.rewards, &w.rewards, "rewards");
    close(
        &g.next_observations,
        &w.next_observations,
        "next_observations",
    );
    close(&g.terminated, &w.terminated, "terminated");
    close(&g.truncated, &w.truncated, "truncated");
    close(
        g.features.as_ref().unwrap(),
        w.features.as_ref().unwrap(),
        "features",
    );
}

/// A server advertises its request size limit, and the client refuses a
/// larger request unsent, naming both sizes; the server serves on.
#[test]
fn a_client_refuses_a_request_over_the_servers_advertised_limit_before_sending_it() {
    let (mut server, session) = bad_input_server("bad-limit");
    let client = server.client(&session);
    assert_eq!(client.info().unwrap().max_request_bytes, Some(65536));
    assert_eq!(client.request_limit(), Some(65536));
    let good = hopper(&client, 2);
    let big = Array::from_f32(vec![10_000, 3], &vec![0.0; 30_000]);
    match client.step(good.session_id, big) {
        Err(e @ NetError::TooLarge { .. }) => {
            let text = e.to_string();
            assert!(text.contains("65536"), "{text}");
            assert!(text.contains("120"), "names the request's size: {text}");
        }
        other => panic!("expected a local too-large refusal, got {other:?}"),
    }
    still_serves(&mut server, &client, &good);
}

/// Closed envs' memory stays pooled for reuse, and is handed back to the
/// OS once the server has been idle for `--pool-idle-timeout`: measured as
/// the memory bench measures it, by the server process's resident set.
#[test]
fn an_idle_server_gives_pooled_env_memory_back() {
    let server = EnvServerProcess::start(
        "e2e-pool-idle",
        &["--tasks", "hopper_uni", "--pool-idle-timeout", "1"],
    );
    let session = server.client_session();
    let client = server.client(&session);
    let pid = server.0.child.id();
    let idle = memory(pid, "VmRSS");
    let n = 4000;
    let o = open(&client, "hopper_uni", n, 0, AutoresetMode::Disabled);
    client.reset(o.session_id, None).unwrap();
    client.step(o.session_id, zeros(n, &o.spec)).unwrap();
    let busy = memory(pid, "VmRSS");
    client.close(o.session_id).unwrap();
    let held = busy.saturating_sub(idle);
    assert!(
        held > 100 << 20,
        "{n} hopper envs hold {held} bytes: too few to measure"
    );
    let start = std::time::Instant::now();
    let mut now = memory(pid, "VmRSS");
    while now.saturating_sub(idle) > held / 4 && start.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(250));
        now = memory(pid, "VmRSS");
    }
    eprintln!(
        "resident: idle {idle}, with {n} envs {busy}, {:?} after closing {now}",
        start.elapsed()
    );
    assert!(
        now.saturating_sub(idle) <= held / 4,
        "after {:?} idle the server still holds {} of the {held} bytes its envs took",
        start.elapsed(),
        now.saturating_sub(idle)
    );
    // The pool refills on demand: the server still serves.
    let again = open(&client, "hopper_uni", 2, 1, AutoresetMode::Disabled);
    client.reset(again.session_id, None).unwrap();
}
