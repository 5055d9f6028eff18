//! Round trips, golden files, version and malformed-input handling.

use ccqd_schemas::codec::{self, CodecError, Reply};
use ccqd_schemas::env::*;
use ccqd_schemas::policy::*;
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
