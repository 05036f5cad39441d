//! The run folder `runs/<RUN>/`: resolved configs, logs, metrics, the launcher's node table and
//! status snapshot, and the control requests `sos swap` leaves for the launcher. The launcher
//! writes it; the monitor and the control commands read it.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use nix::sys::signal::kill;
use nix::unistd::Pid;
use serde::{Deserialize, Serialize};

pub const RUNS_DIR: &str = "runs";

pub fn run_dir(run: &str) -> PathBuf {
    Path::new(RUNS_DIR).join(run)
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct NodeEntry {
    pub name: String,
    pub pid: u32,
    pub alive: bool,
    pub restarts: u32,
    /// Seconds since this process's last heartbeat (or its start), when longer than
    /// [`SILENT_S`]: a stopped or hung node, alive but with stale figures. The launcher sets it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub silent_s: Option<f64>,
}

/// A node's heartbeat comes every second; after this long without one it is shown as silent.
pub const SILENT_S: f64 = 3.0;

/// What the launcher writes to `state.json` whenever a node starts, stops or is swapped.
#[derive(Clone, Debug, Serialize, Deserialize, Default)]
pub struct RunState {
    pub run: String,
    pub launcher_pid: u32,
    pub nodes: Vec<NodeEntry>,
    /// Unix ms of the newest swap or restart of any node (the monitor's window starts there).
    pub last_change_ms: u64,
    /// The node set's domain and task (what a monitor needs to name tasks).
    #[serde(default)]
    pub domain: String,
    #[serde(default)]
    pub task: String,
    /// The training arm the node set runs (training runs only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arm: Option<String>,
    /// The metrics file the launcher appends every record to, and where this launcher's
    /// records start in it (a run started again under its name appends to the same file).
    #[serde(default)]
    pub metrics_path: String,
    #[serde(default)]
    pub metrics_from: u64,
    /// Metric samples the launcher dropped as malformed (they are not in the file).
    #[serde(default)]
    pub metrics_dropped: u64,
    /// A training run whose arms train at once (`train.jobs`): the runs its arms' node sets run
    /// as (`RUN-ARM`). Such a run has no nodes of its own.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub parts: Vec<String>,
    /// This launch of the run (the launcher's pid and start time): every node it starts has
    /// `SOS_LAUNCH=<run>/<launch_id>` in its environment, which is how a later launcher or
    /// `sos stop` proves a pid is this run's node before it signals it.
    #[serde(default)]
    pub launch_id: String,
    /// How often the launcher has rotated the metrics file, and where its own records start in
    /// `metrics.1.jsonl` (its first file's `metrics_from`) after the first rotation.
    #[serde(default)]
    pub metrics_rotations: u64,
    #[serde(default)]
    pub metrics_from_rotated: u64,
}

impl RunState {
    /// Refuses a training run whose arms train at once: it has no nodes of its own, so the
    /// error names its arms' runs to use instead.
    pub fn has_own_nodes(&self) -> Result<()> {
        if !self.parts.is_empty() {
            bail!("run '{}' trains its arms at once, each as a run of its own ({}): name one with --run", self.run, self.parts.join(", "));
        }
        Ok(())
    }
}

/// The environment variable that marks a node as one launch's own (see [`RunState::launch_id`]).
pub const LAUNCH_ENV: &str = "SOS_LAUNCH";

impl RunState {
    /// Whether `pid` is a live node that this launch of the run started: its environment holds
    /// `SOS_LAUNCH=<run>/<launch_id>` and its command line `--run <run>`. A pid reused by another
    /// process, or another run's node named in a stale or edited state file, is not.
    pub fn owns(&self, pid: u32) -> bool {
        if self.launch_id.is_empty() || !pid_alive(pid) {
            return false;
        }
        let mark = format!("{LAUNCH_ENV}={}/{}", self.run, self.launch_id);
        let environ = std::fs::read(format!("/proc/{pid}/environ")).unwrap_or_default();
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let run_arg = [b"--run\0".as_slice(), self.run.as_bytes(), b"\0"].concat();
        environ.split(|&b| b == 0).any(|v| v == mark.as_bytes())
            && cmdline.windows(run_arg.len()).any(|w| w == run_arg)
    }
}

/// The pid of the process holding `path`'s exclusive flock, from /proc/locks (None: nobody
/// holds it, or the file is not there). Looking takes no lock, so it cannot get in the way of a
/// launcher taking it at the same moment.
pub fn flock_holder(path: &Path) -> Option<u32> {
    use std::os::unix::fs::MetadataExt;
    let meta = std::fs::metadata(path).ok()?;
    let dev = meta.dev();
    let (major, minor) = (nix::sys::stat::major(dev), nix::sys::stat::minor(dev));
    let id = format!("{major:02x}:{minor:02x}:{}", meta.ino());
    let locks = std::fs::read_to_string("/proc/locks").ok()?;
    locks.lines().find_map(|l| {
        let f: Vec<&str> = l.split_whitespace().collect();
        // "1: FLOCK  ADVISORY  WRITE 6424 fe:00:10010787 0 EOF"
        (f.len() >= 6 && f[1] == "FLOCK" && f[3] == "WRITE" && f[5] == id)
            .then(|| f[4].parse().ok())
            .flatten()
    })
}

/// The pid of the launcher running `run` now: the holder of its run folder's lock. The lock,
/// not `state.json`'s pid (which may be stale, or reused by another process), says whether a
/// launcher lives.
pub fn launcher_of(run: &str) -> Option<u32> {
    flock_holder(&run_dir(run).join("launcher.lock"))
}

pub fn pid_alive(pid: u32) -> bool {
    pid != 0 && kill(Pid::from_raw(pid as i32), None).is_ok() && !is_zombie(pid)
}

fn is_zombie(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        s.rsplit(')')
            .next()
            .is_some_and(|rest| rest.trim_start().starts_with('Z'))
    })
}

/// Writes a file atomically (temp file + rename) so readers never see half of it.
pub fn write_atomic(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("tmp");
    let result = std::fs::write(&tmp, text)
        .with_context(|| format!("writing {}", tmp.display()))
        .and_then(|()| {
            std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))
        });
    if result.is_err() {
        // The last good file stays; no half-written one is left.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

pub fn read_state(run: &str) -> Result<RunState> {
    let path = run_dir(run).join("state.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            anyhow::bail!("no run named '{run}' (no {})", path.display())
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    serde_json::from_str(&text).with_context(|| format!("{} is not a run state", path.display()))
}

/// The state of a run whose launcher is alive, with each node's liveness checked now.
pub fn live_state(run: &str) -> Result<RunState> {
    let mut state = read_state(run)?;
    let Some(launcher) = launcher_of(run) else {
        bail!("run '{run}' is not running")
    };
    state.launcher_pid = launcher;
    for n in &mut state.nodes {
        n.alive = n.alive && pid_alive(n.pid);
    }
    Ok(state)
}

/// Every run under runs/ with a state file, by name; with `top`, without the arms' runs of a
/// training run whose arms train at once (they count as that run).
pub fn all_runs(top: bool) -> Vec<String> {
    let mut runs: Vec<(String, Vec<String>)> = std::fs::read_dir(RUNS_DIR)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            read_state(&name).ok().map(|s| (name, s.parts))
        })
        .collect();
    if top {
        let parts: std::collections::BTreeSet<String> =
            runs.iter().flat_map(|(_, p)| p.clone()).collect();
        runs.retain(|(r, _)| !parts.contains(r));
    }
    let mut names: Vec<String> = runs.into_iter().map(|(r, _)| r).collect();
    names.sort();
    names
}

/// The runs whose launcher lives, by name (arms' runs counted as their training run).
pub fn live_runs() -> Vec<String> {
    all_runs(true)
        .into_iter()
        .filter(|r| launcher_of(r).is_some())
        .collect()
}

/// `--run` if given; otherwise the one live run under runs/ (the arms' runs of a training run
/// whose arms train at once count as that run).
pub fn resolve_run(run: Option<&str>) -> Result<String> {
    if let Some(r) = run {
        messages::check_part_name(r)?;
        return Ok(r.to_string());
    }
    let mut live = live_runs();
    match live.len() {
        1 => Ok(live.remove(0)),
        0 => bail!("no run is running (start one with `sos run CONFIG`)"),
        _ => bail!(
            "several runs are running ({}): name one with --run",
            live.join(", ")
        ),
    }
}

/// As [`resolve_run`], for commands that also read a finished run from its files: `--run` must
/// name a run under runs/; without it, the one live run, or with none live the one run there.
pub fn resolve_any(run: Option<&str>) -> Result<String> {
    if let Some(r) = run {
        messages::check_part_name(r)?;
        read_state(r)?;
        return Ok(r.to_string());
    }
    let live = live_runs();
    if !live.is_empty() {
        return resolve_run(None);
    }
    let mut all = all_runs(true);
    match all.len() {
        1 => Ok(all.remove(0)),
        0 => bail!("no run in {RUNS_DIR}/ (start one with `sos run CONFIG`)"),
        _ => bail!(
            "no run is running, and {RUNS_DIR}/ holds {}: name one with --run",
            all.join(", ")
        ),
    }
}

/// A run's state: checked live when its launcher lives, else as its launcher left it, every node
/// taken for gone (`Ok((state, false))`).
pub fn any_state(run: &str) -> Result<(RunState, bool)> {
    if launcher_of(run).is_some() {
        return Ok((live_state(run)?, true));
    }
    let mut state = read_state(run)?;
    for n in &mut state.nodes {
        n.alive = false;
        n.silent_s = None;
    }
    Ok((state, false))
}
