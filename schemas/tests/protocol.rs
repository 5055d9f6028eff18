//! Round trips, golden files, version and malformed-input handling.

use ccqd_schemas::messages::env::*;
use ccqd_schemas::messages::policy::*;
use ccqd_schemas::wire::codec::{self, CodecError, Reply};
use ccqd_schemas::{golden, ErrorCode, ErrorReply, PROTOCOL_VERSION};
use serde::{de::DeserializeOwned, Serialize};
use std::fmt::Debug;

fn golden_bytes(name: &str) -> Vec<u8> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("golden")
        .join(format!("{name}.msgpack"));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn round_trip<T: Serialize + DeserializeOwned + PartialEq + Debug>(msg: &T) {
    let bytes = codec::encode(msg).unwrap();
    let back: T = codec::decode(&bytes).unwrap();
    assert_eq!(&back, msg);
}

#[test]
fn every_message_round_trips() {
    round_trip(&SpecRequest {
        protocol_version: PROTOCOL_VERSION,
    });
    round_trip(&Reply::Ok(golden::server_info()));
    round_trip(&golden::open_request());
    round_trip(&Reply::Ok(OpenReply {
        session_id: 1,
        spec: golden::task_spec(),
        num_envs: 3,
        episode_len: 9,
        autoreset: AutoresetMode::NextStep,
    }));
    round_trip(&golden::reset_request());
    round_trip(&ResetRequest {
        protocol_version: PROTOCOL_VERSION,
        session_id: 1,
        seeds: None,
    });
    round_trip(&Reply::Ok(golden::reset_reply()));
    round_trip(&golden::step_request());
    round_trip(&golden::rollout_request());
    round_trip(&Reply::Ok(golden::rollout_reply()));
    round_trip(&Reply::Ok(golden::step_reply()));
    round_trip(&CloseRequest {
        protocol_version: PROTOCOL_VERSION,
        session_id: 1,
    });
    round_trip(&Reply::Ok(CloseReply {
        session_id: 1,
        num_envs: 3,
    }));
    round_trip(&Reply::<()>::Error(ErrorReply::new(
        ErrorCode::TooManyEnvs,
        "x",
    )));
}

fn check_golden<T: DeserializeOwned + Serialize + PartialEq + Debug>(name: &str, want: T) {
    let bytes = golden_bytes(name);
    let got: T = codec::decode(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(got, want, "{name} decodes to a different value");
    assert_eq!(
        codec::encode(&want).unwrap(),
        bytes,
        "{name}: encoding changed; regenerate deliberately"
    );
}

#[test]
fn golden_files_decode_to_the_documented_values() {
    let v = PROTOCOL_VERSION;
    check_golden(
        "spec_request",
        SpecRequest {
            protocol_version: v,
        },
    );
    check_golden("server_info", Reply::Ok(golden::server_info()));
    check_golden("open_request", golden::open_request());
    check_golden(
        "open_reply",
        Reply::Ok(OpenReply {
            session_id: 42,
            spec: golden::task_spec(),
            num_envs: 2,
            episode_len: 250,
            autoreset: AutoresetMode::Disabled,
        }),
    );
    check_golden("reset_request", golden::reset_request());
    check_golden("reset_reply", Reply::Ok(golden::reset_reply()));
    check_golden("step_request", golden::step_request());
    check_golden("step_reply", Reply::Ok(golden::step_reply()));
    check_golden(
        "list_request",
        ListRequest {
            protocol_version: v,
        },
    );
    check_golden("list_reply", Reply::Ok(golden::list_reply()));
    check_golden("params_request", golden::params_request());
    check_golden("params_reply", Reply::Ok(golden::params_reply()));
    check_golden("act_request", golden::act_request());
    check_golden("act_reply", Reply::Ok(golden::act_reply()));
    check_golden(
        "close_request",
        CloseRequest {
            protocol_version: v,
            session_id: 42,
        },
    );
    check_golden(
        "close_reply",
        Reply::Ok(CloseReply {
            session_id: 42,
            num_envs: 2,
        }),
    );
    check_golden(
        "error_reply",
        Reply::<()>::Error(ErrorReply::new(
            ErrorCode::UnknownSession,
            "no session 43 on server demo",
        )),
    );
    // Every golden message is listed above and every file has a message.
    let files = std::fs::read_dir(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("golden"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "msgpack")
        })
        .count();
    assert_eq!(files, golden::all().len());
}

#[test]
fn fields_travel_as_named_map_keys() {
    let bytes = golden_bytes("step_request");
    // A map (fixmap 0x8N), and the key strings appear verbatim.
    assert_eq!(bytes[0] & 0xf0, 0x80);
    for key in [
        "protocol_version",
        "session_id",
        "actions",
        "dtype",
        "shape",
        "data",
    ] {
        assert!(
            bytes.windows(key.len()).any(|w| w == key.as_bytes()),
            "{key} missing"
        );
    }
}

#[test]
fn wrong_protocol_version_is_a_typed_error() {
    let mut req = golden::step_request();
    req.protocol_version = 2;
    let bytes = codec::encode(&req).unwrap();
    let err = codec::decode_request::<StepRequest>(&bytes).unwrap_err();
    assert!(
        matches!(err, CodecError::VersionMismatch { got: 2, want: 1 }),
        "{err}"
    );
    assert_eq!(err.to_reply().code, ErrorCode::VersionMismatch);
}

#[test]
fn version_is_checked_before_the_rest_of_the_layout() {
    // A future message with other fields still gets version_mismatch, not malformed.
    #[derive(Serialize)]
    struct Future {
        protocol_version: u32,
        something_new: Vec<String>,
    }
    let bytes = codec::encode(&Future {
        protocol_version: 9,
        something_new: vec!["x".into()],
    })
    .unwrap();
    let err = codec::decode_request::<StepRequest>(&bytes).unwrap_err();
    assert_eq!(err.to_reply().code, ErrorCode::VersionMismatch);
}

#[test]
fn malformed_bytes_are_a_typed_error() {
    for bytes in [
        &b""[..],
        &b"\xc1"[..],
        &b"not msgpack at all"[..],
        &golden_bytes("step_request")[..20],
    ] {
        let err = codec::decode_request::<StepRequest>(bytes).unwrap_err();
        assert_eq!(err.to_reply().code, ErrorCode::Malformed, "{err}");
    }
    // Right version, wrong message.
    let bytes = codec::encode(&golden::reset_request()).unwrap();
    let err = codec::decode_request::<StepRequest>(&bytes).unwrap_err();
    assert_eq!(err.to_reply().code, ErrorCode::Malformed, "{err}");
}

#[test]
fn error_replies_surface_as_remote_errors() {
    let bytes = golden_bytes("error_reply");
    let err = codec::decode_reply::<CloseReply>(&bytes).unwrap_err();
    match err {
        CodecError::Remote(e) => assert_eq!(e.code, ErrorCode::UnknownSession),
        other => panic!("{other}"),
    }
}

/// A request as a value tree (to craft what a careless peer might send).
fn value_of<T: Serialize>(msg: &T) -> rmpv::Value {
    rmpv::decode::read_value(&mut codec::encode(msg).unwrap().as_slice()).unwrap()
}

fn bytes_of(v: &rmpv::Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

/// `v` with map entry `path` (keys, outermost first) replaced by `new`.
fn replaced(mut v: rmpv::Value, path: &[&str], new: rmpv::Value) -> rmpv::Value {
    let mut at = &mut v;
    for key in path {
        let rmpv::Value::Map(entries) = at else {
            panic!("{key}: not a map")
        };
        at = &mut entries
            .iter_mut()
            .find(|(k, _)| k.as_str() == Some(key))
            .unwrap_or_else(|| panic!("no field {key}"))
            .1;
    }
    *at = new;
    v
}

fn code_of<T: DeserializeOwned + Debug>(bytes: &[u8]) -> ErrorCode {
    codec::decode_request::<T>(bytes)
        .unwrap_err()
        .to_reply()
        .code
}

/// PROTOCOL.md, "Encoding", holds for requests: what it does not allow is
/// refused with the code it names, one case per looseness rmp-serde has.
#[test]
fn requests_are_decoded_as_strictly_as_the_document_writes_them() {
    use rmpv::Value;
    let step = value_of(&golden::step_request());
    let open = value_of(&golden::open_request());
    let malformed = |v: &Value, what: &str| {
        assert_eq!(
            code_of::<StepRequest>(&bytes_of(v)),
            ErrorCode::Malformed,
            "{what}"
        )
    };
    // Positional arrays, for the message and for an Array inside it.
    let Value::Map(fields) = &step else { panic!() };
    malformed(
        &Value::Array(fields.iter().map(|(_, v)| v.clone()).collect()),
        "a positional message",
    );
    let Value::Map(array) = fields
        .iter()
        .find(|(k, _)| k.as_str() == Some("actions"))
        .unwrap()
        .1
        .clone()
    else {
        panic!()
    };
    malformed(
        &replaced(
            step.clone(),
            &["actions"],
            Value::Array(array.into_iter().map(|(_, v)| v).collect()),
        ),
        "a positional Array",
    );
    // bin where a struct is expected; data as a string or a list of ints.
    malformed(
        &replaced(step.clone(), &["actions"], Value::Binary(vec![0; 8])),
        "bin for a struct",
    );
    malformed(
        &replaced(step.clone(), &["actions", "data"], Value::from("\0\0\0\0")),
        "data as a string",
    );
    malformed(
        &replaced(
            step.clone(),
            &["actions", "data"],
            Value::Array(vec![0.into(); 4]),
        ),
        "data as integers",
    );
    // Trailing bytes.
    let mut trailing = codec::encode(&golden::step_request()).unwrap();
    trailing.push(0xc0);
    assert_eq!(code_of::<StepRequest>(&trailing), ErrorCode::Malformed);
    // Enum variants by name only; an optional field may be nil.
    let open_with = |v: Value| {
        codec::decode_request::<OpenRequest>(&bytes_of(&replaced(open.clone(), &["autoreset"], v)))
    };
    assert_eq!(
        open_with(Value::from(1)).unwrap_err().to_reply().code,
        ErrorCode::Malformed
    );
    assert_eq!(
        open_with(Value::Nil).unwrap().autoreset,
        AutoresetMode::Disabled
    );
    assert_eq!(
        open_with(Value::from("next_step")).unwrap().autoreset,
        AutoresetMode::NextStep
    );
    // Any other version, however large, is a version mismatch.
    let huge = replaced(step.clone(), &["protocol_version"], Value::from(u64::MAX));
    assert_eq!(
        code_of::<StepRequest>(&bytes_of(&huge)),
        ErrorCode::VersionMismatch
    );
    // An unknown dtype is a wrong dtype, as the document says.
    let f16 = replaced(step.clone(), &["actions", "dtype"], Value::from("f16"));
    assert_eq!(
        code_of::<StepRequest>(&bytes_of(&f16)),
        ErrorCode::InvalidShape
    );
    // What the document writes still decodes, unknown fields ignored.
    let Value::Map(mut extra) = step.clone() else {
        panic!()
    };
    extra.push(("from_the_future".into(), Value::from(true)));
    assert_eq!(
        codec::decode_request::<StepRequest>(&bytes_of(&Value::Map(extra))).unwrap(),
        golden::step_request()
    );
}

/// Every golden request decodes as a server decodes requests (strictly),
/// to the documented value.
#[test]
fn every_golden_request_passes_the_strict_decoder() {
    fn check<T: DeserializeOwned + PartialEq + Debug>(name: &str, want: T) {
        let got: T =
            codec::decode_request(&golden_bytes(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(got, want, "{name}");
    }
    check(
        "spec_request",
        SpecRequest {
            protocol_version: PROTOCOL_VERSION,
        },
    );
    check("open_request", golden::open_request());
    check("reset_request", golden::reset_request());
    check("step_request", golden::step_request());
    check(
        "close_request",
        CloseRequest {
            protocol_version: PROTOCOL_VERSION,
            session_id: 42,
        },
    );
    check("rollout_request", golden::rollout_request());
    for name in ["list_request", "params_request", "act_request"] {
        let bytes = golden_bytes(name);
        let strict = match name {
            "list_request" => codec::decode_request::<ListRequest>(&bytes).map(|_| ()),
            "params_request" => codec::decode_request::<ParamsRequest>(&bytes).map(|_| ()),
            _ => codec::decode_request::<ActRequest>(&bytes).map(|_| ()),
        };
        strict.unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    for selector in [
        EliteSelector::Best,
        EliteSelector::Cell(3),
        EliteSelector::Nearest(vec![0.5, -1.0]),
    ] {
        let req = ParamsRequest {
            protocol_version: PROTOCOL_VERSION,
            elite: selector,
        };
        let back: ParamsRequest = codec::decode_request(&codec::encode(&req).unwrap()).unwrap();
        assert_eq!(back, req);
    }
}
