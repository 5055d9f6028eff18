//! Serving a run's archive over zenoh (the policy service of
//! `schemas/PROTOCOL.md`): [`service`] answers requests without a
//! transport, [`server`] puts it on a zenoh session. `ccqd run --serve`
//! serves the archive while the run goes on; `ccqd serve RUN_DIR` afterwards.

pub mod server;
pub mod service;

pub use server::PolicyServer;
pub use service::{PolicyLimits, PolicyService, Snapshot};

/// A valid run id from a run directory's name: characters outside
/// letters, digits, `-`, `_` and `.` become `-`.
pub fn run_id_for(dir: &std::path::Path) -> String {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let id: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '-'
            }
        })
        .take(128)
        .collect();
    if id.is_empty() {
        "run".into()
    } else {
        id
    }
}
