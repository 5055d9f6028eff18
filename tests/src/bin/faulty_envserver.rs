//! `faulty-envserver`: a real `ccqd-envserver` (same flags) that misbehaves
//! on purpose, for the fault tests and the link-latency benchmark:
//!
//! * `--delay-ms D`: every reply waits D ms first (a slow link);
//! * `--fault exit|garbage|stall|nan-features --after N`: after answering N
//!   step (or rollout) requests normally, the server exits at once without
//!   replying (killed mid-generation), replies bytes that are not a message,
//!   waits `--stall-ms` before each reply (too slow), or puts NaN into the
//!   first feature of its step replies (a simulator reporting garbage
//!   descriptors in well-formed messages).

use std::process::ExitCode;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use ccqd_envserver::cli::{self, ServerArgs};
use ccqd_schemas::messages::env::StepReply;
use ccqd_schemas::wire::codec::{self, Reply};
use ccqd_schemas::wire::keys::EnvOp;
use ccqd_schemas::Array;
use clap::{Parser, ValueEnum};

#[derive(Clone, Copy, Debug, PartialEq, ValueEnum)]
enum Fault {
    None,
    Exit,
    Garbage,
    Stall,
    NanFeatures,
}

#[derive(Parser, Debug)]
struct Args {
    #[command(flatten)]
    server: ServerArgs,
    #[arg(long, value_enum, default_value = "none")]
    fault: Fault,
    /// Step or rollout requests answered normally before the fault starts.
    #[arg(long, default_value_t = 0)]
    after: u64,
    /// Delay of each reply once stalling.
    #[arg(long, default_value_t = 10_000)]
    stall_ms: u64,
    /// Delay of every reply (link latency).
    #[arg(long, default_value_t = 0.0)]
    delay_ms: f64,
}

/// `reply` (a step reply) with its first feature set to NaN.
fn nan_features(reply: &[u8]) -> Vec<u8> {
    let Ok(mut r) = codec::decode_reply::<StepReply>(reply) else {
        return reply.to_vec(); // an error reply passes as it is
    };
    let mut f = r
        .features
        .to_f32()
        .expect("the real server's features are f32");
    if let Some(x) = f.first_mut() {
        *x = f32::NAN;
    }
    r.features = Array::from_f32(r.features.shape.clone(), &f);
    codec::encode_reply(&Reply::Ok(r)).expect("step replies encode")
}

fn main() -> ExitCode {
    cli::init_logging();
    let args = Args::parse();
    let (fault, after, stall, delay) = (
        args.fault,
        args.after,
        Duration::from_millis(args.stall_ms),
        Duration::from_secs_f64(args.delay_ms.max(0.0) / 1e3),
    );
    let steps = Arc::new(AtomicU64::new(0));
    let result = cli::run(args.server, move |inner| {
        Arc::new(move |op, bytes: &[u8]| {
            if !delay.is_zero() {
                std::thread::sleep(delay);
            }
            if matches!(op, EnvOp::Step | EnvOp::Rollout)
                && steps.fetch_add(1, Ordering::SeqCst) >= after
            {
                match fault {
                    Fault::None => {}
                    Fault::Exit => {
                        eprintln!("faulty-envserver: exiting mid-request as told");
                        std::process::exit(3);
                    }
                    Fault::Garbage => return b"\xc1 not a message".to_vec(),
                    Fault::Stall => std::thread::sleep(stall),
                    Fault::NanFeatures if op == EnvOp::Step => {
                        return nan_features(&inner(op, bytes));
                    }
                    Fault::NanFeatures => {}
                }
            }
            inner(op, bytes)
        })
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("faulty-envserver: {e:#}");
            ExitCode::from(2)
        }
    }
}
