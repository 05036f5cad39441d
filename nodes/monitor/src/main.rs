//! `sos-monitor [--run RUN] [--once] [--json]` (also `sos monitor`); see lib.rs.

use std::io::Write;

use clap::Parser;

/// Attach to a running node set and show how it does.
#[derive(Parser, Debug)]
#[command(name = "sos-monitor")]
struct Args {
    /// The run (default: the one running under runs/). A training run whose arms train at once
    /// is shown as its arms' runs, one after the other.
    #[arg(long)]
    run: Option<String>,
    /// Print one snapshot and exit.
    #[arg(long)]
    once: bool,
    /// JSON instead of the text view.
    #[arg(long)]
    json: bool,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let result = runfolder::runs::resolve_any(args.run.as_deref())
        .and_then(|run| monitor_node::io::run(&run, args.once, args.json));
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            let _ = writeln!(
                std::io::stderr(),
                "error: {}",
                format!("{e:#}").replace('\n', " ")
            );
            std::process::ExitCode::from(1)
        }
    }
}
