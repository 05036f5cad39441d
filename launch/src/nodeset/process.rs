//! The launcher's processes: starting a node (its binary, log and config), stopping it (SIGTERM,
//! a grace period, SIGKILL), what a node must pass before it starts, and the shared memory and
//! lock a run holds.

use agent::RunSetup;
use std::fs::{self, OpenOptions};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use config::{Backend, Node, PlannerKind, RestartPolicy, RunConfig};
use nix::fcntl::{Flock, FlockArg};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

use crate::runs::{self, RunState};

pub(crate) struct Managed {
    pub node: Node,
    pub name: &'static str,
    pub child: Option<Child>,
    pub pid: u32,
    pub restarts: u32,
    pub policy: RestartPolicy,
    pub config_path: PathBuf,
    pub started: Instant,
    /// A node that keeps failing right after start is restarted after a growing delay.
    pub quick_failures: u32,
    pub respawn_at: Option<Instant>,
    /// The newest heartbeat of this process (None: none since it started).
    pub last_beat: Option<Instant>,
}

impl Managed {
    /// Seconds since this process's last heartbeat, or since its start before its first one:
    /// what the monitor shows as silent and the hang watch acts on.
    pub(crate) fn silent_s(&self) -> f64 {
        self.last_beat
            .unwrap_or(self.started)
            .elapsed()
            .as_secs_f64()
    }
}

/// The program of a node (the high-level learner is `sos-learner --role high`).
pub fn node_binary(node: Node) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the sos binary")?;
    let path = exe.with_file_name(config::node_program(node).0);
    if !path.exists() {
        bail!(
            "node binary {} not found (build the workspace: cargo build --release)",
            path.display()
        );
    }
    Ok(path)
}

/// `sos monitor`: the monitor node's own program (`sos-monitor`, beside `sos`) in this process's
/// place, with the same arguments; it returns only when that program cannot start.
pub fn exec_monitor(run: Option<&str>, once: bool, json: bool) -> Result<()> {
    use std::os::unix::process::CommandExt;
    let exe = std::env::current_exe().context("locating the sos binary")?;
    let path = exe.with_file_name("sos-monitor");
    if !path.exists() {
        bail!(
            "the monitor's program {} not found (build the workspace: cargo build --release)",
            path.display()
        );
    }
    let mut command = std::process::Command::new(&path);
    if let Some(run) = run {
        command.args(["--run", run]);
    }
    if once {
        command.arg("--once");
    }
    if json {
        command.arg("--json");
    }
    let e = command.exec();
    Err(anyhow::anyhow!("starting {}: {e}", path.display()))
}

/// This launcher's launch id (its pid and start time in ns): see `RunState::launch_id`.
pub(crate) fn launch_id() -> &'static str {
    static ID: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    ID.get_or_init(|| {
        format!(
            "{}-{}",
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos())
        )
    })
}

pub(crate) fn spawn(run: &str, m: &mut Managed, dir: &Path) -> Result<()> {
    let log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("logs").join(format!("{}.log", m.name)))?;
    let child = Command::new(node_binary(m.node)?)
        .args(config::node_program(m.node).1)
        .arg("--run")
        .arg(run)
        .arg("--config")
        .arg(&m.config_path)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .env("RAYON_NUM_THREADS", "1")
        .env(runs::LAUNCH_ENV, format!("{run}/{}", launch_id()))
        // Own process group: a terminal's Ctrl-C reaches the launcher, which stops the nodes in order.
        .process_group(0)
        .spawn()
        .with_context(|| format!("starting node {}", m.name))?;
    m.pid = child.id();
    m.child = Some(child);
    m.started = Instant::now();
    m.respawn_at = None;
    m.last_beat = None;
    Ok(())
}

pub(crate) fn terminate(m: &mut Managed, grace: Duration) -> Option<std::process::ExitStatus> {
    m.respawn_at = None;
    let mut child = m.child.take()?;
    let _ = kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM);
    let deadline = Instant::now() + grace;
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            return child.wait().ok();
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Removes what an earlier launch of this run left behind: its nodes still alive, each proven
/// its own (`RunState::owns`) before it is signalled, and the run's shared memory. The caller
/// holds the run's locks, so no launcher of it is alive.
pub(crate) fn clean_stale(run: &str) {
    if let Ok(state) = runs::read_state(run) {
        for n in &state.nodes {
            if state.owns(n.pid) {
                let _ = kill(Pid::from_raw(n.pid as i32), Signal::SIGKILL);
            }
        }
    }
    remove_domain_files(run);
}

pub fn remove_domain_files(run: &str) {
    for f in messages::domain_files(run) {
        let _ = fs::remove_file(f);
    }
}

/// iceoryx2 creates one management file of a domain with mode 0666 whatever the umask: no
/// other local user may open it (they could read or inject into the run's messages).
pub(crate) fn owner_only_shared_memory(run: &str) {
    use std::os::unix::fs::PermissionsExt;
    for f in messages::domain_files(run) {
        if let Ok(meta) = fs::metadata(&f) {
            if meta.permissions().mode() & 0o077 != 0 {
                let _ = fs::set_permissions(&f, fs::Permissions::from_mode(0o600));
            }
        }
    }
}

/// What a launcher that died without stopping (`kill -9`) left: its nodes exit on their own
/// (they get SIGTERM when the launcher dies), then its shared-memory files go.
pub(crate) fn clean_up_after(run: &str, state: &RunState) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while state.nodes.iter().any(|n| state.owns(n.pid)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let files = messages::domain_files(run);
    if !files.is_empty() {
        remove_domain_files(run);
        say!("[sos] {run}: removed {} shared-memory files left by launcher pid {}, which did not stop", files.len(), state.launcher_pid);
    }
}

/// A launcher's hold on a run (or a host part): the run folder's lock, and the machine-wide lock
/// of the run's name. The kernel drops both when the launcher ends, even on kill -9.
pub(crate) struct RunLock {
    _folder: Flock<fs::File>,
    _name: Flock<fs::File>,
    name_path: PathBuf,
}

impl Drop for RunLock {
    /// The name's file goes while it is still held (the lock goes after, with the fields): a
    /// launcher that opened it meanwhile finds, once it holds it, that the path no longer names
    /// it, and takes the path's new file instead.
    fn drop(&mut self) {
        let _ = fs::remove_file(&self.name_path);
    }
}

/// An exclusive lock on the file at `path` (created 0600 if missing), held until it is dropped
/// or this process ends; None when another process holds it.
fn try_lock(path: &Path) -> Result<Option<Flock<fs::File>>> {
    use std::os::unix::fs::OpenOptionsExt;
    let file = fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    match Flock::lock(file, FlockArg::LockExclusiveNonblock) {
        Ok(lock) => Ok(Some(lock)),
        Err((_, nix::errno::Errno::EWOULDBLOCK)) => Ok(None),
        Err((_, e)) => bail!("locking {}: {e}", path.display()),
    }
}

/// Takes the run folder's launcher lock, then the machine-wide lock of the run's name, or says
/// which launcher holds them.
pub(crate) fn lock_run(run: &str, dir: &Path) -> Result<RunLock> {
    let Some(folder) = try_lock(&dir.join("launcher.lock"))? else {
        let holder = runs::launcher_of(run)
            .map(|p| format!(" (launcher pid {p})"))
            .unwrap_or_default();
        bail!("run '{run}' is already running{holder}; stop it with `sos stop --run {run}`")
    };
    let (name, name_path) = lock_name(run, dir)?;
    Ok(RunLock {
        _folder: folder,
        _name: name,
        name_path,
    })
}

/// The machine-wide lock of a run's name (`messages::launcher_lock_path`): a run's shared memory
/// is named by its name alone, so a launcher of the same name in another folder would share the
/// bus, then remove its files as stale. The holder writes its pid and run folder into the file.
fn lock_name(run: &str, dir: &Path) -> Result<(Flock<fs::File>, PathBuf)> {
    use std::io::Write;
    use std::os::unix::fs::MetadataExt;
    let path = messages::launcher_lock_path(run);
    loop {
        let Some(mut lock) = try_lock(&path)? else {
            let text = fs::read_to_string(&path).unwrap_or_default();
            let mut lines = text.lines();
            let (pid, folder) = (lines.next().unwrap_or("?"), lines.next().unwrap_or("?"));
            bail!("run '{run}' is already running on this machine from {folder} (launcher pid {pid}); a run's shared memory is named by its name alone, so give this one another name (--name)")
        };
        // The launcher before this one removes the file as it lets go of it.
        if fs::metadata(&path).map(|m| m.ino()).ok() != Some(lock.metadata()?.ino()) {
            continue;
        }
        let folder = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
        lock.set_len(0)?;
        write!(lock, "{}\n{}\n", std::process::id(), folder.display())
            .with_context(|| format!("writing {}", path.display()))?;
        return Ok((lock, path));
    }
}

/// What a node would refuse at start, checked by the launcher first: the checkpoint the
/// learned executor or the dqn planner is told to act from must load into its network.
pub fn preflight(node: Node, config: &RunConfig) -> Result<()> {
    let (path, spec) = match node {
        Node::Executor
            if config.executor.backend == Backend::Learned
                && !config.executor.checkpoint.is_empty() =>
        {
            (&config.executor.checkpoint, config.skills_spec())
        }
        Node::Planner
            if config.planner.kind == PlannerKind::Dqn && !config.planner.checkpoint.is_empty() =>
        {
            (&config.planner.checkpoint, config.high_spec())
        }
        _ => return Ok(()),
    };
    let spec = spec.map_err(anyhow::Error::msg)?;
    agent::learner::load_policy(Path::new(path), &spec)
        .with_context(|| format!("{node}.checkpoint"))?;
    Ok(())
}

/// Failures in a row, each within 5 s of its start, after which a node stops its run.
pub(crate) const CRASH_LOOP: u32 = 5;

/// The line of a node's log that says why it failed: its newest line, passing over what Rust
/// prints after the cause (the backtrace hint, a backtrace), with a panic's location joined to
/// its message.
pub(crate) fn last_line(path: &Path) -> Option<String> {
    let text = fs::read(path).ok()?;
    failure_line(&String::from_utf8_lossy(
        &text[text.len().saturating_sub(16384)..],
    ))
}

fn failure_line(text: &str) -> Option<String> {
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    // A backtrace's frames ("12: name", "at src/x.rs:1:2") and the lines around them.
    let noise = |l: &str| {
        l.starts_with("note: run with `RUST_BACKTRACE")
            || l.starts_with("note: Some details are omitted")
            || l == "stack backtrace:"
            || l.starts_with("at ")
            || l.split_once(": ")
                .is_some_and(|(n, _)| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
    };
    let i = lines.iter().rposition(|l| !noise(l))?;
    let cause = lines[i];
    match i.checked_sub(1).map(|j| lines[j]) {
        Some(p) if p.starts_with("thread '") && p.contains("panicked at") => {
            Some(format!("{} {cause}", p.trim_end_matches(':')))
        }
        _ => Some(cause.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::failure_line;

    #[test]
    fn a_failures_cause_is_quoted_not_the_backtrace_hint() {
        let alloc = "INFO replay: starting\nmemory allocation of 1152000000000 bytes failed\nnote: run with `RUST_BACKTRACE=1` environment variable to display a backtrace\n";
        assert_eq!(
            failure_line(alloc).unwrap(),
            "memory allocation of 1152000000000 bytes failed"
        );
        let panic =
            "thread 'main' panicked at nodes/learner/src/io.rs:10:5:\nlearning rate is not finite\nnote: run with `RUST_BACKTRACE=1` environment variable to display a backtrace\n";
        assert_eq!(
            failure_line(panic).unwrap(),
            "thread 'main' panicked at nodes/learner/src/io.rs:10:5 learning rate is not finite"
        );
        let traced = "thread 'main' panicked at src/a.rs:1:2:\nboom\nstack backtrace:\n   0: std::panicking::begin_panic\n             at /rustc/x/library/std/src/panicking.rs:1:2\n   1: main\nnote: Some details are omitted, run with `RUST_BACKTRACE=full` for a verbose backtrace.\n";
        assert_eq!(
            failure_line(traced).unwrap(),
            "thread 'main' panicked at src/a.rs:1:2 boom"
        );
        assert_eq!(
            failure_line("ERROR learner: checkpoint does not load\n\n").unwrap(),
            "ERROR learner: checkpoint does not load"
        );
        assert_eq!(failure_line(""), None);
    }
}
