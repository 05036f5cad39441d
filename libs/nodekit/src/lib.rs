//! What every node binary shares: its `main` (arguments, the launcher's lifeline, the strict
//! config, one error line and a non-zero exit) and its logging through `tracing`, with levels
//! and the node's name on every line, into the node's log file (the launcher points stderr
//! there). A log line that cannot be written (a full disk) is dropped, never a panic: the
//! node goes on. Metrics are not logs: they travel on the metrics service.

use std::path::Path;

use config::RunConfig;
use tracing_subscriber::filter::Targets;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::registry::LookupSpan;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::Layer;

/// Log lines go to stderr as `<UTC time> <LEVEL> sos-<node>: <message>`; `SOS_LOG` sets the
/// most verbose level shown (error, warn, info, debug, trace; info by default). The bridge's
/// Zenoh session logs its own start-up and links at info: those lines show only at debug and
/// trace, its warnings and errors always.
pub fn init_logging(name: &str) {
    let level = std::env::var("SOS_LOG")
        .ok()
        .and_then(|l| l.parse::<tracing::Level>().ok())
        .unwrap_or(tracing::Level::INFO);
    let layer = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(false)
        .event_format(NodeFormat {
            name: format!("sos-{name}"),
        })
        .with_filter(log_filter(level));
    let _ = tracing_subscriber::registry().with(layer).try_init();
}

/// What shows at `level`: everything up to it, Zenoh's crates (targets `zenoh…`) up to warn
/// unless `level` is debug or trace.
fn log_filter(level: tracing::Level) -> Targets {
    let zenoh = if level > tracing::Level::INFO {
        level
    } else {
        level.min(tracing::Level::WARN)
    };
    Targets::new()
        .with_default(level)
        .with_target("zenoh", zenoh)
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
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        let ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_millis();
        let (secs, ms) = ((ms / 1000) as u64, ms % 1000);
        let (h, m, s) = (secs / 3600 % 24, secs / 60 % 60, secs % 60);
        write!(
            writer,
            "{h:02}:{m:02}:{s:02}.{ms:03}Z {:>5} {}: ",
            event.metadata().level(),
            self.name
        )?;
        ctx.field_format().format_fields(writer.by_ref(), event)?;
        writeln!(writer)
    }
}

/// The whole `main` of a node binary: `sos-<name> --run RUN --config FILE` loads the config
/// strictly and calls `run`; any error prints as one line and exits non-zero.
/// An error that restarting the node cannot mend: the node exits with
/// [`messages::EXIT_REFUSED`], and the launcher stops the run with this message.
#[derive(Debug)]
pub struct Refused(pub String);

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Refused {}

pub fn node_main(
    name: &str,
    run: impl FnOnce(&str, &RunConfig) -> anyhow::Result<()>,
) -> std::process::ExitCode {
    init_logging(name);
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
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
        Ok(config) => run(&run_name, &config),
        Err(e) => Err(e.into()),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            if e.downcast_ref::<Refused>().is_some() {
                std::process::ExitCode::from(messages::EXIT_REFUSED)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use tracing::Level;

    use super::log_filter;

    #[test]
    fn zenoh_info_lines_show_only_when_asked_for() {
        let info = log_filter(Level::INFO);
        assert!(info.would_enable("sos_node_bridge::io", &Level::INFO));
        assert!(
            !info.would_enable("zenoh::net::runtime", &Level::INFO),
            "zenoh's start-up lines"
        );
        assert!(!info.would_enable("zenoh_transport::unicast", &Level::INFO));
        assert!(
            info.would_enable("zenoh_transport::unicast", &Level::WARN),
            "zenoh's warnings always"
        );
        let debug = log_filter(Level::DEBUG);
        assert!(debug.would_enable("zenoh::net::runtime", &Level::DEBUG));
        assert!(!debug.would_enable("zenoh::net::runtime", &Level::TRACE));
        let error = log_filter(Level::ERROR);
        assert!(
            !error.would_enable("zenoh::net::runtime", &Level::WARN),
            "never more than asked for"
        );
        assert!(!error.would_enable("sos_node_bridge::io", &Level::WARN));
    }
}

/// How often a node sends its heartbeat (its `NodeRecord` on the metrics service): the launcher
/// counts a node silent, and then hung, from the heartbeats it misses.
pub const HEARTBEAT: std::time::Duration = std::time::Duration::from_secs(1);

/// A node loop's heartbeat clock: [`Heartbeat::due`] once every [`HEARTBEAT`].
pub struct Heartbeat {
    last: std::time::Instant,
}

impl Heartbeat {
    /// A clock whose first heartbeat is due one [`HEARTBEAT`] from now.
    pub fn new() -> Heartbeat {
        Heartbeat {
            last: std::time::Instant::now(),
        }
    }

    /// When a heartbeat is due, the seconds since the last one (the clock then starts again);
    /// None before.
    pub fn due(&mut self) -> Option<f64> {
        let elapsed = self.last.elapsed();
        if elapsed < HEARTBEAT {
            return None;
        }
        self.last = std::time::Instant::now();
        Some(elapsed.as_secs_f64())
    }
}

impl Default for Heartbeat {
    fn default() -> Heartbeat {
        Heartbeat::new()
    }
}

#[cfg(test)]
mod heartbeat_tests {
    use super::*;

    #[test]
    fn a_heartbeat_is_due_once_a_period_and_reports_the_time_since_the_last() {
        let mut beat = Heartbeat {
            last: std::time::Instant::now() - HEARTBEAT,
        };
        let first = beat.due().expect("due at once");
        assert!(first >= HEARTBEAT.as_secs_f64());
        assert!(beat.due().is_none(), "not again until a period has passed");
        let mut fresh = Heartbeat::new();
        assert!(fresh.due().is_none());
    }
}
