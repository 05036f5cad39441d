//! The launcher's own lines. They go to stderr while it can be written, and, once a run's folder
//! is known, to `logs/launcher.log` in it as well. A stderr that is closed (the `tee` or `head`
//! a run was piped to has gone) or full loses the line there, never the run: printing is not
//! allowed to end a node set. A command's output (`out!`: tables, JSON, what `sos ps` shows) goes
//! to stdout the same way: a reader that left early (`sos ps | head -1`) costs the rest of it,
//! never a panic.

use std::fs::File;
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

struct Sink {
    /// False once stderr answered a broken pipe: it is not tried again.
    stderr: bool,
    log: Option<File>,
}

static SINK: Mutex<Sink> = Mutex::new(Sink {
    stderr: true,
    log: None,
});

/// False once stdout failed in a command that goes on without it ([`keep_going`]).
static STDOUT: AtomicBool = AtomicBool::new(true);
/// Set by the commands that run for long (`sos run`, `sos experiment`): their stdout failing
/// costs their output, never the run.
static KEEP_GOING: AtomicBool = AtomicBool::new(false);

/// From now on a stdout that cannot be written is dropped (said once, in the launcher's log)
/// rather than the end of the command.
pub fn keep_going() {
    KEEP_GOING.store(true, Ordering::Relaxed);
}

/// Text to stdout, as it is (`out!` adds the newline). Never panics. A short command whose
/// stdout closed (`sos ps | head -0`) ends quietly with 141, the status of a Unix tool killed by
/// SIGPIPE, and one whose stdout cannot be written (`> /dev/full`) prints one error line and
/// exits 1; a long one ([`keep_going`]) goes on.
pub fn print(text: &str) {
    if !STDOUT.load(Ordering::Relaxed) {
        return;
    }
    let mut stdout = std::io::stdout().lock();
    let Err(e) = stdout
        .write_all(text.as_bytes())
        .and_then(|()| stdout.flush())
    else {
        return;
    };
    drop(stdout);
    if KEEP_GOING.load(Ordering::Relaxed) {
        STDOUT.store(false, Ordering::Relaxed);
        line(&format!("[sos] stdout cannot be written ({e}); its lines are dropped from here on, and the run goes on"));
    } else if e.kind() == std::io::ErrorKind::BrokenPipe {
        std::process::exit(141);
    } else {
        line(&format!("error: failed printing to stdout: {e}"));
        std::process::exit(1);
    }
}

/// Also writes every line from now on to `path` (appended; created if missing). A log that
/// cannot be opened is said, and stderr alone goes on.
pub fn log_to(path: &Path) {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path);
    match file {
        Ok(f) => lock().log = Some(f),
        Err(e) => line(&format!(
            "[sos] cannot write the launcher's log {}: {e}; its lines go to stderr only",
            path.display()
        )),
    }
}

fn lock() -> std::sync::MutexGuard<'static, Sink> {
    SINK.lock().unwrap_or_else(|p| p.into_inner())
}

/// One line, to stderr and the log. Never fails and never panics.
pub fn line(text: &str) {
    let mut sink = lock();
    if sink.stderr {
        if let Err(e) = writeln!(std::io::stderr(), "{text}") {
            if e.kind() == std::io::ErrorKind::BrokenPipe {
                sink.stderr = false;
            }
        }
    }
    if let Some(f) = sink.log.as_mut() {
        let _ = writeln!(f, "{text}");
    }
}

/// `eprintln!` that cannot end the process: see [`line`].
macro_rules! say {
    ($($arg:tt)*) => {
        $crate::say::line(&format!($($arg)*))
    };
}

/// `println!` that cannot end the process: see [`print`].
macro_rules! out {
    () => {
        $crate::say::print("\n")
    };
    ($($arg:tt)*) => {
        $crate::say::print(&format!("{}\n", format!($($arg)*)))
    };
}
