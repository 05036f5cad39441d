//! What every node binary shares: its `main` (arguments, the launcher's lifeline, the strict
//! config, one error line and a non-zero exit) and its logging through `tracing`, with levels
//! and the node's name on every line, into the node's log file (the launcher points stderr
//! there). A log line that cannot be written (a full disk) is dropped, never a panic: the
//! node goes on. Metrics are not logs: they travel on the metrics service.

use std::path::Path;

use config::RunConfig;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::registry::LookupSpan;

/// Log lines go to stderr as `<UTC time> <LEVEL> sos-<node>: <message>`; `SOS_LOG` sets the
/// most verbose level shown (error, warn, info, debug, trace; info by default).
pub fn init_logging(name: &str) {
    let level = std::env::var("SOS_LOG").ok().and_then(|l| l.parse::<tracing::Level>().ok()).unwrap_or(tracing::Level::INFO);
    let _ = tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).with_max_level(level).event_format(NodeFormat { name: format!("sos-{name}") }).try_init();
}

/// One line per event: the time, the level, the node, the message and its fields.
struct NodeFormat {
    name: String,
}

impl<S, N> FormatEvent<S, N> for NodeFormat
where
    S: tracing::Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(&self, ctx: &FmtContext<'_, S, N>, mut writer: Writer<'_>, event: &tracing::Event<'_>) -> std::fmt::Result {
        let ms = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_millis();
        let (secs, ms) = ((ms / 1000) as u64, ms % 1000);
        let (h, m, s) = (secs / 3600 % 24, secs / 60 % 60, secs % 60);
        write!(writer, "{h:02}:{m:02}:{s:02}.{ms:03}Z {:>5} {}: ", event.metadata().level(), self.name)?;
        ctx.field_format().format_fields(writer.by_ref(), event)?;
        writeln!(writer)
    }
}

/// The whole `main` of a node binary: `sos-<name> --run RUN --config FILE` loads the config
/// strictly and calls `run`; any error prints as one line and exits non-zero.
pub fn node_main<E: std::fmt::Display>(name: &str, run: impl FnOnce(&str, &RunConfig) -> Result<(), E>) -> std::process::ExitCode {
    init_logging(name);
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |flag: &str| args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).cloned();
    let (Some(run_name), Some(path)) = (value("--run"), value("--config")) else {
        tracing::error!("usage: sos-{name} --run RUN --config FILE (started by `sos run`)");
        return std::process::ExitCode::from(2);
    };
    // A node outlives no launcher: if `sos run` dies, the kernel sends this node SIGTERM, its
    // shutdown path. (A launcher that is already gone by now leaves us re-parented: exit.)
    let _ = nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM);
    if nix::unistd::getppid() == nix::unistd::Pid::from_raw(1) {
        tracing::error!("the launcher is gone; exiting");
        return std::process::ExitCode::FAILURE;
    }
    let result = match RunConfig::load(Path::new(&path), &[]) {
        Ok(config) => run(&run_name, &config).map_err(|e| format!("{e:#}")),
        Err(e) => Err(e.to_string()),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e}");
            std::process::ExitCode::FAILURE
        }
    }
}
