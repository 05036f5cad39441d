//! The `sos` command: simulators (`sos env`), exact oracles (`sos oracle`), node sets and
//! training runs (`sos run | stop | ps | swap | monitor`), evaluation of learned skills
//! (`sos eval`) and benchmarks (`sos bench`). Errors print as one line and exit non-zero.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

// First: its `say!` is used by the modules after it.
#[macro_use]
mod say;
mod bench;
mod cli;
mod config_cmd;
mod env_cmd;
mod eval_cmd;
mod export_cmd;
mod logs_cmd;
mod nodeset;
mod oracle_cmd;
mod run_cmd;
mod train_high_cmd;
mod training;

/// The run folder is the monitor's to read and the launcher's to write.
use runfolder::runs;

use std::io::Write;
use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    quiet_on_closed_stdout();
    let args = match cli::Cli::try_parse() {
        Ok(a) => a,
        Err(e) => return cli::exit_on_clap_error(e),
    };
    match cli::dispatch(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            say!("error: {}", format!("{e:#}").replace('\n', " "));
            ExitCode::from(1)
        }
    }
}

/// A closed pipe (`sos … | head -0`) ends the command quietly with 141, the status of a Unix
/// tool killed by SIGPIPE, and a stdout that cannot be written (`> /dev/full`) is one error line
/// and exit 1, not a panic with a backtrace.
fn quiet_on_closed_stdout() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let message = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if message.starts_with("failed printing to stdout") {
            if message.contains("Broken pipe") {
                std::process::exit(141);
            }
            let _ = writeln!(std::io::stderr(), "error: {}", message.replace('\n', " "));
            std::process::exit(1);
        }
        default(info);
    }));
}
