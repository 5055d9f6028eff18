//! `ccqd-envserver`: serve the built-in QD tasks (or your own MJCF) over zenoh.

use std::process::ExitCode;

use ccqd_envserver::cli::{self, ServerArgs};
use clap::Parser;

/// Serve MuJoCo QD tasks over zenoh: batched reset/step of many envs per request.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    server: ServerArgs,
}

fn main() -> ExitCode {
    cli::init_logging();
    match cli::run(Args::parse().server, |h| h) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ccqd-envserver: {e:#}");
            ExitCode::from(2)
        }
    }
}
