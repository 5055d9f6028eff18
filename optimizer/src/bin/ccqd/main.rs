//! `ccqd`: run QD optimisation (MAP-Elites) against ccqd env servers. This
//! file parses the command line and dispatches to `commands/`.

// candle allocates a buffer per op; glibc's allocator pages the large ones
// in and out of the kernel on every step (see optimizer/src/nn/).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod args;
mod commands;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(version, about = "Quality-Diversity RL against ccqd env servers")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Start a run.
    Run(commands::runs::Run),
    /// Print the whole config a run with these flags would use, as TOML
    /// (every key and its value; docs/configuration.md says what each means).
    Config(commands::runs::Config),
    /// Continue a run from its last checkpoint.
    Resume(commands::runs::Resume),
    /// Serve a run's archive over zenoh (list elites, fetch parameters, act)
    /// until stopped; see schemas/PROTOCOL.md, "Policy service".
    Serve(commands::serve::Serve),
    /// A zenoh router and nothing else: the one address that env servers,
    /// optimizers, policy services and their clients on other networks
    /// connect to (docs/deployment.md). Runs until stopped.
    Router(commands::serve::Router),
    /// Actions of one elite for observations given as JSON with --obs, or read
    /// from standard input until it closes (`[[o1, o2, ...], ...]`, or one
    /// `[o1, o2, ...]`; a conv policy's: frame values 0 to 255); prints
    /// `{"actions": [[..], ..], "cell": ..}` (a conv policy's actions: `[[index], ..]`).
    /// The same arithmetic as evaluation and the policy service.
    Act(commands::serve::Act),
    /// Run every algorithm on every task for several seeds at one preset and
    /// budget, and write a table (medians and quartiles) to OUT/summary.md.
    Study(commands::study::Study),
    /// Figures (PNG + SVG) and a summary page per run in RUN_DIR/report/; with
    /// several runs, also a comparison (median and interquartile band).
    Report(commands::archive::Report),
    /// The archive in formats other tools read: OUT/archive.safetensors
    /// (every elite's policy tensors, descriptor and fitness; layout and
    /// task as metadata), OUT/cells.csv and OUT/cells.json.
    Export(commands::archive::Export),
    /// CCQD's representation archive: how many elites use each representation.
    Reps(commands::archive::Reps),
    /// The archive profile: elites at or above each fitness threshold (CSV on stdout).
    Profile(commands::archive::Profile),
    /// Corrected metrics: re-evaluate every elite with fresh reset noise,
    /// refill an archive with the mean fitness and descriptor, and report it.
    /// Writes RUN_DIR/corrected_archive.msgpack.
    Corrected(commands::archive::Corrected),
    /// Run elites again from the reset seeds that scored them and compare:
    /// on the same task the episodes, fitness and descriptors are the same.
    /// Prints one JSON line per elite. (`ccqd replay` before 0.2.)
    #[command(alias = "replay")]
    Rerun(commands::archive::Rerun),
    /// The README's demo: MAP-Elites on hopper_uni for a small budget, on loopback.
    Demo(commands::runs::Demo),
}

fn main_inner(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Run(c) => c.execute(),
        Command::Config(c) => c.execute(),
        Command::Resume(c) => c.execute(),
        Command::Serve(c) => c.execute(),
        Command::Router(c) => c.execute(),
        Command::Act(c) => c.execute(),
        Command::Study(c) => c.execute(),
        Command::Report(c) => c.execute(),
        Command::Export(c) => c.execute(),
        Command::Reps(c) => c.execute(),
        Command::Profile(c) => c.execute(),
        Command::Corrected(c) => c.execute(),
        Command::Rerun(c) => c.execute(),
        Command::Demo(c) => c.execute(),
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        // Colour codes only on a terminal: logs piped to files or tests stay plain.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match main_inner(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ccqd: {}", error_chain(&e));
            ExitCode::from(2)
        }
    }
}

/// `e` and its causes, `: `-separated, as `{e:#}` but leaving out a cause
/// whose text its wrapper already shows (errors that embed their source).
fn error_chain(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let cause = cause.to_string();
        if !text.ends_with(&cause) {
            text = format!("{text}: {cause}");
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use super::error_chain;

    #[test]
    fn an_error_chain_shows_each_cause_once() {
        let embedded = ccqd_optimizer::qd::emitter::EmitterError::Nn(candle_core::Error::Msg(
            "training diverged".into(),
        ));
        assert_eq!(
            error_chain(&anyhow::Error::new(embedded).context("generation 3")),
            "generation 3: network computation failed: training diverged"
        );
        let plain = anyhow::anyhow!("no such file").context("reading run.toml");
        assert_eq!(error_chain(&plain), "reading run.toml: no such file");
    }
}
