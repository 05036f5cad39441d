//! The `sos` command: simulators (`sos env`), exact oracles (`sos oracle`), node sets and
//! training runs (`sos run | stop | ps | swap | monitor`), evaluation of learned skills
//! (`sos eval`) and benchmarks (`sos bench`). Errors print as one line and exit non-zero.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod bench;
mod bench_learner;
mod checks;
mod cli;
mod control;
mod env_cmd;
mod oracle_cmd;
mod supervise;
mod train;
mod eval_cmd;

/// The run folder is the monitor's to read and the launcher's to write.
use monitor::runs;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let args = match cli::Cli::try_parse() {
        Ok(a) => a,
        Err(e) => return cli::exit_on_clap_error(e),
    };
    match cli::dispatch(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", format!("{e:#}").replace('\n', " "));
            ExitCode::from(1)
        }
    }
}
