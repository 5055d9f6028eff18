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

/// The commands; each one's help is its struct's doc comment (`commands/`).
#[derive(Subcommand, Debug)]
enum Command {
    Run(commands::runs::Run),
    Config(commands::runs::Config),
    Resume(commands::runs::Resume),
    Serve(commands::serve::Serve),
    Router(commands::serve::Router),
    Act(commands::serve::Act),
    Study(commands::study::Study),
    Report(commands::archive::Report),
    Export(commands::archive::Export),
    Reps(commands::archive::Reps),
    Profile(commands::archive::Profile),
    Corrected(commands::archive::Corrected),
    #[command(alias = "replay")]
    Rerun(commands::archive::Rerun),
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
