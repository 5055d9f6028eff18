//! The example messages committed under `schemas/golden/` (MessagePack, with
//! a JSON twin for reading). Rust tests and the Python client's tests decode
//! the files and compare them with these values; regenerate the files with
//! `cargo run -p ccqd-schemas --example write_golden` after a deliberate change.

use crate::messages::env::*;
use crate::messages::error::{ErrorCode, ErrorReply};
use crate::messages::policy::*;
use crate::messages::rollout::*;
use crate::wire::array::{Array, DType};
use crate::wire::codec::Reply;
use crate::PROTOCOL_VERSION;

fn elite_info() -> EliteInfo {
    EliteInfo {
        cell: 3,
        descriptor: vec![0.25],
        fitness: 812.5,
        reset_seed: Some(2_718_281_828),
    }
}

/// A run's archive listing: a (2 -> 2 -> 1) policy layout, one elite.
pub fn list_reply() -> ListReply {
    ListReply {
        run_id: "hopper_uni-pga-me-s1".into(),
        task: "hopper_uni".into(),
        layout: vec![2, 2, 1],
        network: Some(crate::nets::layout::PolicyLayout::Mlp(
            crate::nets::mlp::MlpLayout {
                sizes: vec![2, 2, 1],
            },
        )),
        num_cells: 8,
        generation: 40,
        elites: vec![elite_info()],
    }
}

pub fn params_request() -> ParamsRequest {
    ParamsRequest {
        protocol_version: PROTOCOL_VERSION,
        elite: EliteSelector::Cell(3),
    }
}

pub fn params_reply() -> ParamsReply {
    ParamsReply {
        elite: elite_info(),
        layout: vec![2, 2, 1],
        network: Some(crate::nets::layout::PolicyLayout::Mlp(
            crate::nets::mlp::MlpLayout {
                sizes: vec![2, 2, 1],
            },
        )),
        // W1 [2, 2], b1 [2], W2 [2, 1], b2 [1]
        params: Array::from_f32(vec![9], &[0.5, -0.5, 0.25, 1.0, 0.0, 0.1, 1.0, -1.0, 0.0]),
    }
}

/// Two observations for the elite nearest to descriptor 0.3.
pub fn act_request() -> ActRequest {
    ActRequest {
        protocol_version: PROTOCOL_VERSION,
        elite: EliteSelector::Nearest(vec![0.3]),
        observations: Array::from_f32(vec![2, 2], &[1.0, 0.0, 0.0, 1.0]),
    }
}

pub fn act_reply() -> ActReply {
    ActReply {
        elite: elite_info(),
        actions: Array::from_f32(vec![2, 1], &[0.25, -0.5]),
    }
}

/// Two (11 -> 2 -> 3) hopper_uni policies (one and its negation) run for
/// 3 steps from reset seeds 7 and 8, with transitions.
pub fn rollout_request() -> RolloutRequest {
    let p: Vec<f32> = (0..33).map(|k| ((k * 7 % 11) as f32 - 5.0) / 8.0).collect();
    let both: Vec<f32> = p.iter().copied().chain(p.iter().map(|v| -v)).collect();
    RolloutRequest {
        protocol_version: PROTOCOL_VERSION,
        task: "hopper_uni".into(),
        layout: vec![11, 2, 3],
        params: Array::from_f32(vec![2, 33], &both),
        seeds: vec![7, 8],
        episode_len: Some(3),
        transitions: true,
    }
}

/// The states env 0 and env 1 pass through in [`rollout_reply`] (4 each:
/// reset, then after each of the 3 steps), as hopper_uni observes them.
const ROLLOUT_STATES: [[[f32; 11]; 4]; 2] = [
    [
        [
            1.2466799,
            0.0020427613,
            0.002267413,
            0.0010125901,
            -0.0014063563,
            -0.0041694045,
            0.0034928985,
            -0.0013553587,
            0.004899725,
            -0.0029976238,
            -0.0011572494,
        ],
        [
            1.2464302,
            -0.00016660459,
            -0.0002207987,
            0.0009611133,
            -0.002699563,
            -0.045921847,
            -0.06604904,
            -0.5499724,
            -0.62627953,
            -0.00891568,
            -0.32183683,
        ],
        [
            1.2456206,
            -0.006366758,
            -0.0072161336,
            0.0007322292,
            -0.0065788194,
            -0.083528385,
            -0.13656089,
            -0.9995996,
            -1.1219565,
            -0.048329286,
            -0.64762217,
        ],
        [
            1.2442464,
            -0.016043676,
            -0.017679466,
            -0.0004578324,
            -0.013044555,
            -0.1292315,
            -0.20737012,
            -1.4192568,
            -1.493443,
            -0.24901113,
            -0.9684884,
        ],
    ],
    [
        [
            1.2523873,
            0.0033455836,
            0.0005614181,
            0.00059288763,
            0.0034207795,
            0.0018961694,
            0.0030194013,
            -0.0010804408,
            0.00406596,
            -0.0022790406,
            -0.004245816,
        ],
        [
            1.2521287,
            0.00197799,
            0.0007101867,
            -0.0025735153,
            0.0036431625,
            -0.068047136,
            -0.067824654,
            -0.3446114,
            0.027947739,
            -0.78803545,
            0.05973103,
        ],
        [
            1.2512934,
            -0.0020580653,
            0.0009315268,
            -0.01163554,
            0.0043273023,
            -0.13061082,
            -0.14149392,
            -0.6652151,
            0.025968706,
            -1.4766339,
            0.11110454,
        ],
        [
            1.249854,
            -0.008592433,
            0.0011104271,
            -0.02601322,
            0.005390521,
            -0.18903361,
            -0.21908872,
            -0.9678298,
            0.019051379,
            -2.1171536,
            0.15443997,
        ],
    ],
];

/// What `ccqd-envserver` answers to [`rollout_request`] (a test checks it):
/// both policies last the 3 steps, truncated at the third.
pub fn rollout_reply() -> RolloutReply {
    // Step-major rows (step t: env 0, env 1): the state at t + `offset`.
    let steps = |offset: usize| -> Vec<f32> {
        (0..3)
            .flat_map(|t| (0..2).flat_map(move |e| ROLLOUT_STATES[e][t + offset]))
            .collect()
    };
    RolloutReply {
        fitness: Array::from_f64(vec![2], &[2.8031406609467595, 2.7063800825692375]),
        descriptors: Array::from_f32(vec![2, 1], &[0.0, 0.0]),
        env_steps: Array::from_i32(vec![2], &[3, 3]),
        unstable: Array::from_bool(vec![2], &[false, false]),
        transitions: Some(Transitions {
            step: Array::from_i32(vec![6], &[0, 0, 1, 1, 2, 2]),
            env: Array::from_i32(vec![6], &[0, 1, 0, 1, 0, 1]),
            observations: Array::from_f32(vec![6, 11], &steps(0)),
            actions: Array::from_f32(
                vec![6, 3],
                &[
                    -0.4389198,
                    0.07749763,
                    -0.23152591,
                    0.48489574,
                    -0.5870833,
                    0.013977718,
                    -0.35084826,
                    -0.07360066,
                    -0.23641917,
                    0.42065856,
                    -0.5198481,
                    0.00936731,
                    -0.27778077,
                    -0.1871903,
                    -0.23945542,
                    0.3891526,
                    -0.48746789,
                    0.00642898,
                ],
            ),
            rewards: Array::from_f64(
                vec![6],
                &[
                    0.974636795419939,
                    0.9664235438230339,
                    0.9350732564680739,
                    0.9002166552361712,
                    0.8934306090587467,
                    0.8397398835100324,
                ],
            ),
            next_observations: Array::from_f32(vec![6, 11], &steps(1)),
            terminated: Array::from_bool(vec![6], &[false, false, false, false, false, false]),
            truncated: Array::from_bool(vec![6], &[false, false, false, false, true, true]),
            // The foot touches nothing in the first steps.
            features: Some(Array::from_f32(vec![6, 1], &[0.0; 6])),
        }),
    }
}

/// `hopper_uni` as `ccqd-envserver` serves it (a test compares them).
pub fn task_spec() -> TaskSpec {
    TaskSpec {
        name: "hopper_uni".into(),
        description:
            "Hopper-v5 running forward; descriptor: fraction of steps the foot touches the floor"
                .into(),
        observation_space: BoxSpace {
            shape: vec![11],
            low: vec![f64::NEG_INFINITY; 11],
            high: vec![f64::INFINITY; 11],
            dtype: DType::F32,
        },
        action_space: BoxSpace {
            shape: vec![3],
            low: vec![-1.0; 3],
            high: vec![1.0; 3],
            dtype: DType::F32,
        },
        descriptor: DescriptorSpec {
            kind: DescriptorKind::FeetContact,
            dim: 1,
            low: vec![0.0],
            high: vec![1.0],
            names: vec!["foot_geom".into()],
        },
        reward_offset: 1.003,
        default_episode_len: 250,
        dt: 0.008,
    }
}

/// Every golden message: file stem and its encoded bytes.
pub fn all() -> Vec<(&'static str, Vec<u8>, String)> {
    fn item<T: serde::Serialize>(name: &'static str, msg: T) -> (&'static str, Vec<u8>, String) {
        let bytes = crate::wire::codec::encode(&msg).expect("golden messages encode");
        let json = serde_json_like(&bytes);
        (name, bytes, json)
    }
    let v = PROTOCOL_VERSION;
    vec![
        item(
            "spec_request",
            SpecRequest {
                protocol_version: v,
            },
        ),
        item("server_info", Reply::Ok(server_info())),
        item("open_request", open_request()),
        item(
            "open_reply",
            Reply::Ok(OpenReply {
                session_id: 42,
                spec: task_spec(),
                num_envs: 2,
                episode_len: 250,
                autoreset: AutoresetMode::Disabled,
            }),
        ),
        item("reset_request", reset_request()),
        item("reset_reply", Reply::Ok(reset_reply())),
        item("step_request", step_request()),
        item("step_reply", Reply::Ok(step_reply())),
        item(
            "list_request",
            ListRequest {
                protocol_version: v,
            },
        ),
        item("list_reply", Reply::Ok(list_reply())),
        item("params_request", params_request()),
        item("params_reply", Reply::Ok(params_reply())),
        item("act_request", act_request()),
        item("act_reply", Reply::Ok(act_reply())),
        item("rollout_request", rollout_request()),
        item("rollout_reply", Reply::Ok(rollout_reply())),
        item(
            "close_request",
            CloseRequest {
                protocol_version: v,
                session_id: 42,
            },
        ),
        item(
            "close_reply",
            Reply::Ok(CloseReply {
                session_id: 42,
                num_envs: 2,
            }),
        ),
        item(
            "error_reply",
            Reply::<()>::Error(ErrorReply::new(
                ErrorCode::UnknownSession,
                "no session 43 on server demo",
            )),
        ),
    ]
}

pub fn server_info() -> ServerInfo {
    ServerInfo {
        server_id: "demo".into(),
        protocol_version: PROTOCOL_VERSION,
        tasks: vec![task_spec()],
        max_envs: 4096,
        live_envs: 2,
        threads: 2,
        max_request_bytes: Some(64 << 20),
    }
}

pub fn open_request() -> OpenRequest {
    OpenRequest {
        protocol_version: PROTOCOL_VERSION,
        task: "hopper_uni".into(),
        num_envs: 2,
        seed: 7,
        episode_len: Some(250),
        autoreset: AutoresetMode::NextStep,
    }
}

pub fn reset_request() -> ResetRequest {
    ResetRequest {
        protocol_version: PROTOCOL_VERSION,
        session_id: 42,
        seeds: Some(vec![1, 2]),
    }
}

pub fn reset_reply() -> ResetReply {
    let obs: Vec<f32> = (0..22).map(|i| i as f32 * 0.5 - 3.0).collect();
    ResetReply {
        observations: Array::from_f32(vec![2, 11], &obs),
        features: Array::from_f32(vec![2, 1], &[1.0, 0.0]),
    }
}

pub fn step_request() -> StepRequest {
    StepRequest {
        protocol_version: PROTOCOL_VERSION,
        session_id: 42,
        actions: Array::from_f32(vec![2, 3], &[0.5, -0.25, 1.0, 0.0, 0.125, -1.0]),
    }
}

pub fn step_reply() -> StepReply {
    let obs: Vec<f32> = (0..22).map(|i| i as f32 * 0.25).collect();
    StepReply {
        observations: Array::from_f32(vec![2, 11], &obs),
        rewards: Array::from_f64(vec![2], &[1.25, -0.5]),
        terminated: Array::from_bool(vec![2], &[false, true]),
        truncated: Array::from_bool(vec![2], &[false, false]),
        features: Array::from_f32(vec![2, 1], &[1.0, 0.0]),
        active: Array::from_bool(vec![2], &[true, true]),
        unstable: Array::from_bool(vec![2], &[false, false]),
    }
}

/// A readable rendering of MessagePack bytes (bin as hex, floats exact).
fn serde_json_like(bytes: &[u8]) -> String {
    let value: rmpv_lite::Value = rmp_serde::from_slice(bytes).expect("golden bytes decode");
    let mut s = String::new();
    value.render(&mut s, 0);
    s.push('\n');
    s
}

/// Minimal MessagePack value tree, only for rendering golden files.
mod rmpv_lite {
    use serde::de::{Deserialize, Deserializer, MapAccess, SeqAccess, Visitor};
    use std::fmt::Write;

    pub enum Value {
        Nil,
        Bool(bool),
        Int(i128),
        Float(f64),
        Str(String),
        Bin(Vec<u8>),
        Seq(Vec<Value>),
        Map(Vec<(Value, Value)>),
    }

    impl<'de> Deserialize<'de> for Value {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            struct V;
            impl<'de> Visitor<'de> for V {
                type Value = Value;
                fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                    f.write_str("any msgpack value")
                }
                fn visit_unit<E>(self) -> Result<Value, E> {
                    Ok(Value::Nil)
                }
                fn visit_none<E>(self) -> Result<Value, E> {
                    Ok(Value::Nil)
                }
                fn visit_bool<E>(self, v: bool) -> Result<Value, E> {
                    Ok(Value::Bool(v))
                }
                fn visit_i64<E>(self, v: i64) -> Result<Value, E> {
                    Ok(Value::Int(v as i128))
                }
                fn visit_u64<E>(self, v: u64) -> Result<Value, E> {
                    Ok(Value::Int(v as i128))
                }
                fn visit_f32<E>(self, v: f32) -> Result<Value, E> {
                    Ok(Value::Float(v as f64))
                }
                fn visit_f64<E>(self, v: f64) -> Result<Value, E> {
                    Ok(Value::Float(v))
                }
                fn visit_str<E>(self, v: &str) -> Result<Value, E> {
                    Ok(Value::Str(v.into()))
                }
                fn visit_bytes<E>(self, v: &[u8]) -> Result<Value, E> {
                    Ok(Value::Bin(v.into()))
                }
                fn visit_byte_buf<E>(self, v: Vec<u8>) -> Result<Value, E> {
                    Ok(Value::Bin(v))
                }
                fn visit_seq<A: SeqAccess<'de>>(self, mut a: A) -> Result<Value, A::Error> {
                    let mut out = Vec::new();
                    while let Some(x) = a.next_element()? {
                        out.push(x);
                    }
                    Ok(Value::Seq(out))
                }
                fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> Result<Value, A::Error> {
                    let mut out = Vec::new();
                    while let Some(kv) = a.next_entry()? {
                        out.push(kv);
                    }
                    Ok(Value::Map(out))
                }
            }
            d.deserialize_any(V)
        }
    }

    impl Value {
        pub fn render(&self, s: &mut String, indent: usize) {
            let pad = "  ".repeat(indent + 1);
            match self {
                Value::Nil => s.push_str("null"),
                Value::Bool(b) => write!(s, "{b}").unwrap(),
                Value::Int(i) => write!(s, "{i}").unwrap(),
                Value::Float(f) if f.is_finite() => write!(s, "{f:?}").unwrap(),
                Value::Float(f) => write!(s, "\"{f}\"").unwrap(),
                Value::Str(t) => write!(s, "{t:?}").unwrap(),
                Value::Bin(b) => {
                    s.push_str("\"bin:");
                    for x in b {
                        write!(s, "{x:02x}").unwrap();
                    }
                    s.push('"');
                }
                Value::Seq(items) => {
                    s.push('[');
                    for (i, x) in items.iter().enumerate() {
                        if i > 0 {
                            s.push_str(", ");
                        }
                        x.render(s, indent);
                    }
                    s.push(']');
                }
                Value::Map(kvs) => {
                    s.push_str("{\n");
                    for (i, (k, v)) in kvs.iter().enumerate() {
                        s.push_str(&pad);
                        k.render(s, indent + 1);
                        s.push_str(": ");
                        v.render(s, indent + 1);
                        if i + 1 < kvs.len() {
                            s.push(',');
                        }
                        s.push('\n');
                    }
                    s.push_str(&"  ".repeat(indent));
                    s.push('}');
                }
            }
        }
    }
}
