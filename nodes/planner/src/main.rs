//! `sos-planner --run RUN --config FILE`: started by `sos run`; see lib.rs for what it does.

use std::process::ExitCode;

use clap::Parser;

#[derive(Parser)]
struct Args {
    /// The run (its iceoryx2 domain and service prefix).
    #[arg(long)]
    run: String,
    /// This node's resolved run configuration.
    #[arg(long)]
    config: std::path::PathBuf,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let result = config::RunConfig::load(&args.config, &[]).map_err(anyhow::Error::from).and_then(|c| planner_node::io::run(&args.run, &c));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sos-planner: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
