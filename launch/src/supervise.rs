//! `sos run CONFIG`: check every node's config, start the node set, supervise it (restart per
//! policy, serve swap requests), collect metrics into the run folder, and stop cleanly on
//! Ctrl-C or `sos stop`: SIGTERM, a grace period, SIGKILL, and no shared-memory file left.

use std::fs::{self, OpenOptions};
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use config::{RestartPolicy, RunConfig, NODES};
use messages::Bus;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use serde::{Deserialize, Serialize};

use crate::checks::{Check, Checks};
use crate::runs::{self, pid_alive, run_dir, write_atomic, NodeEntry, RunState};
use monitor::Aggregator;

/// A swap request left in `control/` by `sos swap`.
#[derive(Serialize, Deserialize, Debug)]
pub struct SwapRequest {
    pub node: String,
    pub config: String,
}

#[derive(Serialize, Deserialize, Debug)]
pub struct SwapReply {
    pub ok: bool,
    pub message: String,
    pub old_pid: u32,
    pub new_pid: u32,
}

struct Managed {
    name: &'static str,
    child: Option<Child>,
    pid: u32,
    restarts: u32,
    policy: RestartPolicy,
    config_path: PathBuf,
    started: Instant,
    /// A node that keeps failing right after start is restarted after a growing delay.
    quick_failures: u32,
    respawn_at: Option<Instant>,
    /// The newest heartbeat of this process (None: none since it started).
    last_beat: Option<Instant>,
}

impl Managed {
    /// Seconds since this process's last heartbeat, or since its start before its first one:
    /// what the monitor shows as silent and the hang watch acts on.
    fn silent_s(&self) -> f64 {
        self.last_beat.unwrap_or(self.started).elapsed().as_secs_f64()
    }
}

/// The program of node `name` (the high-level learner is `sos-learner --role high`).
pub fn node_binary(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the sos binary")?;
    let path = exe.with_file_name(config::node_program(name).0);
    if !path.exists() {
        bail!("node binary {} not found (build the workspace: cargo build --release)", path.display());
    }
    Ok(path)
}

fn spawn(run: &str, m: &mut Managed, dir: &Path) -> Result<()> {
    let log = OpenOptions::new().create(true).append(true).open(dir.join("logs").join(format!("{}.log", m.name)))?;
    let child = Command::new(node_binary(m.name)?)
        .args(config::node_program(m.name).1)
        .arg("--run")
        .arg(run)
        .arg("--config")
        .arg(&m.config_path)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .env("RAYON_NUM_THREADS", "1")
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

fn terminate(m: &mut Managed, grace: Duration) -> Option<std::process::ExitStatus> {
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

/// Removes what dead processes of an earlier run with this name left behind.
fn clean_stale(run: &str) {
    if let Ok(state) = runs::read_state(run) {
        for n in &state.nodes {
            let cmdline = fs::read(format!("/proc/{}/cmdline", n.pid)).unwrap_or_default();
            let ours = String::from_utf8_lossy(&cmdline).contains(&format!("sos-{}", n.name));
            if ours && pid_alive(n.pid) {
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
fn owner_only_shared_memory(run: &str) {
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
fn clean_up_after(run: &str, state: &RunState) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while state.nodes.iter().any(|n| pid_alive(n.pid)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let files = messages::domain_files(run);
    if !files.is_empty() {
        remove_domain_files(run);
        eprintln!("[sos] {run}: removed {} shared-memory files left by launcher pid {}, which did not stop", files.len(), state.launcher_pid);
    }
}

/// Takes the run folder's launcher lock, or says which launcher holds it.
fn lock_run(run: &str, dir: &Path) -> Result<nix::fcntl::Flock<fs::File>> {
    let path = dir.join("launcher.lock");
    let file = fs::OpenOptions::new().create(true).truncate(false).write(true).open(&path).with_context(|| format!("opening {}", path.display()))?;
    match nix::fcntl::Flock::lock(file, nix::fcntl::FlockArg::LockExclusiveNonblock) {
        Ok(lock) => Ok(lock),
        Err((_, nix::errno::Errno::EWOULDBLOCK)) => {
            let holder = runs::read_state(run).map(|s| format!(" (launcher pid {})", s.launcher_pid)).unwrap_or_default();
            bail!("run '{run}' is already running{holder}; stop it with `sos stop --run {run}`")
        }
        Err((_, e)) => Err(anyhow::anyhow!("locking {}: {e}", path.display())),
    }
}

pub fn run(config_path: &Path, name: Option<&str>) -> Result<()> {
    // A run's files (configs, logs, replay snapshots, checkpoints, control requests) and its
    // nodes' shared memory are the owner's alone; the nodes inherit the mask.
    nix::sys::stat::umask(nix::sys::stat::Mode::from_bits_truncate(0o077));
    // Every node's config is checked before any node starts.
    let config = RunConfig::load(config_path, &[])?;
    let run = match name {
        Some(n) => n.to_string(),
        None => config_path.file_stem().map(|s| s.to_string_lossy().replace('.', "_")).unwrap_or_else(|| "run".into()),
    };
    messages::check_run_name(&run)?;
    let training = !config.train.arms.is_empty();
    let needed: Vec<&str> = if training { NODES.to_vec() } else { config.nodes() };
    // (`high_learner` is the learner's binary again.)
    for n in &needed {
        node_binary(n)?;
    }
    let dir = run_dir(&run);
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    // One launcher per run: an exclusive lock on the run folder, held until this process ends
    // (the kernel drops it even on kill -9), so two launchers started together cannot both run.
    let _lock = lock_run(&run, &dir)?;
    if let Ok(state) = runs::read_state(&run) {
        if pid_alive(state.launcher_pid) && state.launcher_pid != std::process::id() {
            bail!("run '{run}' is already running (launcher pid {}); stop it with `sos stop --run {run}`", state.launcher_pid);
        }
        clean_up_after(&run, &state);
    }
    write_atomic(&dir.join("config.toml"), &config.to_toml())?;
    if !training {
        for n in config.nodes() {
            preflight(n, &config)?;
        }
        supervise(&run, &config, &dir, None, None)?;
        return Ok(());
    }
    let started = Instant::now();
    for arm in &config.train.arms {
        for stage in crate::train::stages(&config) {
            let arm_config = crate::train::stage_config(&config, arm, stage, &dir)?;
            let state_dir = PathBuf::from(&arm_config.run.state_dir);
            let learner = stage.learner_node();
            if state_dir.join(learner).join("finished.json").exists() {
                eprintln!("[sos] {run}: arm {arm}, {} already trained ({}); skipping", stage.name(), state_dir.join(learner).display());
                continue;
            }
            let budget = arm_config.dqn(stage.high()).budget_env_steps;
            eprintln!("[sos] {run}: arm {arm}, {} (chains {}) for {budget} env steps", stage.name(), arm_config.planner.chains.join(", "));
            let checks = crate::checks::Checks::new(&config, &arm_config, stage, &state_dir)?;
            let stage_started = Instant::now();
            match supervise(&run, &arm_config, &dir, Some(arm), checks)? {
                Outcome::Finished => eprintln!("[sos] {run}: arm {arm}, {} done in {:.0} s", stage.name(), stage_started.elapsed().as_secs_f64()),
                Outcome::Stopped => {
                    eprintln!("[sos] {run}: stopped during arm {arm} ({}); `sos run` again resumes from its checkpoints", stage.name());
                    return Ok(());
                }
            }
        }
    }
    eprintln!("[sos] {run}: training done in {:.0} s; evaluating", started.elapsed().as_secs_f64());
    crate::eval_cmd::eval(&run, None, false)
}

pub enum Outcome {
    /// The learner spent its budget (training arm) or the env-step budget ran out.
    Finished,
    /// Ctrl-C, SIGTERM or `sos stop`.
    Stopped,
}

/// Runs one node set until it is stopped or its budget is spent.
fn supervise(run: &str, config: &RunConfig, dir: &Path, arm: Option<&str>, mut checks: Option<Checks>) -> Result<Outcome> {
    let run = run.to_string();
    clean_stale(&run);
    for sub in ["logs", "nodes", "control"] {
        fs::create_dir_all(dir.join(sub)).with_context(|| format!("creating {}", dir.join(sub).display()))?;
    }
    for e in fs::read_dir(dir.join("control"))?.flatten() {
        let _ = fs::remove_file(e.path());
    }
    let resolved = config.to_toml();
    let mut nodes: Vec<Managed> = Vec::new();
    for n in config.nodes() {
        let path = dir.join("nodes").join(format!("{n}.toml"));
        write_atomic(&path, &resolved)?;
        nodes.push(Managed {
            name: n,
            child: None,
            pid: 0,
            restarts: 0,
            policy: config.restart_policy(n),
            config_path: path,
            started: Instant::now(),
            quick_failures: 0,
            respawn_at: None,
            last_beat: None,
        });
    }
    let state_dir = config.state_dir(&run);
    fs::create_dir_all(&state_dir).with_context(|| format!("creating {}", state_dir.display()))?;
    let bus = Bus::open(&run, "launcher").context("opening the bus")?;
    let metrics = bus.metric_subscriber()?;
    let metrics_path = std::env::current_dir()?.join(state_dir.join("metrics.jsonl"));
    let mut metrics_file = OpenOptions::new().create(true).append(true).open(&metrics_path)?;
    // Where this launcher's records start in the file (0 again after a rotation), and its size.
    let metrics_from = std::cell::Cell::new(metrics_file.metadata()?.len());
    let mut metrics_len = metrics_from.get();
    let domain = config.env.domain().map_err(anyhow::Error::msg)?;
    let mut agg = Aggregator::new(&config.env.task, domain);
    let grace = Duration::from_secs_f64(config.run.grace_s);
    let mut last_change_ms = messages::unix_ms();
    for m in nodes.iter_mut() {
        spawn(&run, m, dir)?;
        eprintln!("[sos] {run}: started {} (pid {})", m.name, m.pid);
    }
    let write_state = |nodes: &[Managed], last_change_ms: u64| -> Result<RunState> {
        let state = RunState {
            run: run.clone(),
            launcher_pid: std::process::id(),
            nodes: nodes
                .iter()
                .map(|m| NodeEntry {
                    name: m.name.into(),
                    pid: m.pid,
                    alive: m.child.is_some(),
                    restarts: m.restarts,
                    silent_s: Some(m.silent_s()).filter(|&s| m.child.is_some() && s > monitor::runs::SILENT_S),
                })
                .collect(),
            last_change_ms,
            domain: config.env.domain.clone(),
            task: config.env.task.clone(),
            arm: arm.map(str::to_string),
            metrics_path: metrics_path.display().to_string(),
            metrics_from: metrics_from.get(),
        };
        write_atomic(&dir.join("state.json"), &serde_json::to_string_pretty(&state)?)?;
        Ok(state)
    };
    write_state(&nodes, last_change_ms)?;
    eprintln!("[sos] {run}: running; `sos monitor --run {run}` to watch, `sos stop --run {run}` or Ctrl-C to stop");
    let mut last_status = Instant::now();
    let mut last_progress = Instant::now();
    let mut stop_reason = "stopped";
    let mut outcome = Outcome::Stopped;
    // A node set with learners is finished when each of them has spent its budget.
    let learners: Vec<&str> = config.nodes().into_iter().filter(|n| n.ends_with("learner")).collect();
    let finished_marker = |node: &str| state_dir.join(node).join("finished.json");
    let mut finished: Vec<&str> = Vec::new();
    // A node that keeps failing at once stops the run with its error (set below).
    let mut crash: Option<String> = None;
    loop {
        if !bus.alive() || dir.join("control").join("stop").exists() || crash.is_some() {
            break;
        }
        // Metrics: into the run folder and the monitor's aggregate.
        while let Some(sample) = metrics.receive()? {
            let now = messages::unix_ms();
            for m in sample.payload() {
                if m.kind == messages::METRIC_NODE {
                    let name = messages::NODE_NAMES.get(m.node as usize).copied().unwrap_or("");
                    if let Some(n) = nodes.iter_mut().find(|n| n.name == name && n.pid == m.pid) {
                        n.last_beat = Some(Instant::now());
                    }
                }
                agg.add(m, now);
                let line = monitor::record::to_json(m, now);
                writeln!(metrics_file, "{line}")?;
                metrics_len += line.len() as u64 + 1;
            }
            if metrics_len > config.run.metrics_rotate_mb << 20 {
                // The newest records stay in metrics.jsonl, the ones before in metrics.1.jsonl
                // (replacing older ones): a long run at K = 64 writes ~1.6 MB/s.
                let old = metrics_path.with_extension("1.jsonl");
                fs::rename(&metrics_path, &old).with_context(|| format!("rotating {} to {}", metrics_path.display(), old.display()))?;
                metrics_file = OpenOptions::new().create(true).append(true).open(&metrics_path).with_context(|| format!("opening {}", metrics_path.display()))?;
                metrics_from.set(0);
                metrics_len = 0;
                write_state(&nodes, last_change_ms)?;
            }
        }
        // Supervision.
        let mut changed = false;
        for m in nodes.iter_mut() {
            if m.respawn_at.is_some_and(|t| Instant::now() >= t) {
                m.restarts += 1;
                spawn(&run, m, dir)?;
                eprintln!("[sos] {run}: node {} restarted as pid {} (restart {})", m.name, m.pid, m.restarts);
                last_change_ms = messages::unix_ms();
                changed = true;
                continue;
            }
            let silent = m.silent_s();
            let Some(child) = m.child.as_mut() else { continue };
            if config.run.hang_s > 0.0 && silent > config.run.hang_s {
                // Hung (stopped, deadlocked): killed here, restarted below by its policy.
                eprintln!("[sos] {run}: node {} (pid {}) sent no heartbeat for {silent:.0} s (run.hang_s {}); killing it as hung", m.name, m.pid, config.run.hang_s);
                let _ = child.kill();
                // Once: the kill lands within a tick, and the restart below resets the watch.
                m.last_beat = Some(Instant::now());
            }
            if let Ok(Some(status)) = child.try_wait() {
                m.child = None;
                if learners.contains(&m.name) && status.success() && finished_marker(m.name).exists() {
                    eprintln!("[sos] {run}: {} finished its budget", m.name);
                    finished.push(m.name);
                    continue;
                }
                let restart = match m.policy {
                    RestartPolicy::Always => true,
                    RestartPolicy::OnFailure => !status.success(),
                    RestartPolicy::Never => false,
                };
                let log = dir.join("logs").join(format!("{}.log", m.name));
                let said = if status.success() { String::new() } else { last_line(&log).map(|l| format!(": {l}")).unwrap_or_default() };
                if restart {
                    // Crash loops back off: 0.1 s, 0.2 s, … up to 5 s between attempts, and
                    // end the run after CRASH_LOOP failures in a row within 5 s of starting.
                    m.quick_failures = if m.started.elapsed() < Duration::from_secs(5) { m.quick_failures + 1 } else { 0 };
                    let delay = Duration::from_millis((100u64 << m.quick_failures.min(6)).min(5000));
                    if m.quick_failures >= CRASH_LOOP {
                        crash = Some(format!("node {} failed {} times in a row within 5 s of starting; stopping the run{said}", m.name, m.quick_failures));
                        eprintln!("[sos] {run}: {}", crash.as_deref().unwrap_or_default());
                    } else if m.quick_failures == 0 {
                        m.restarts += 1;
                        spawn(&run, m, dir)?;
                        eprintln!("[sos] {run}: node {} exited ({status}){said}; restarted as pid {} (restart {})", m.name, m.pid, m.restarts);
                    } else {
                        m.respawn_at = Some(Instant::now() + delay);
                        eprintln!(
                            "[sos] {run}: node {} exited ({status}) {:.1} s after start{said}; restarting in {:.1} s (see {})",
                            m.name,
                            m.started.elapsed().as_secs_f64(),
                            delay.as_secs_f64(),
                            log.display()
                        );
                    }
                } else {
                    eprintln!("[sos] {run}: node {} exited ({status}){said}; not restarted (policy {:?})", m.name, m.policy);
                }
                last_change_ms = messages::unix_ms();
                changed = true;
            }
        }
        if !learners.is_empty() && learners.iter().all(|l| finished.contains(l)) {
            stop_reason = "finished its training budget";
            outcome = Outcome::Finished;
            break;
        }
        // Swap requests.
        for e in fs::read_dir(dir.join("control"))?.flatten() {
            let path = e.path();
            if path.extension().is_some_and(|x| x == "req") {
                let reply = serve_swap(&run, &path, &mut nodes, dir, grace);
                let _ = fs::remove_file(&path);
                write_atomic(&path.with_extension("done"), &serde_json::to_string(&reply)?)?;
                if reply.ok {
                    eprintln!("[sos] {run}: {}", reply.message);
                    last_change_ms = messages::unix_ms();
                    changed = true;
                }
            }
        }
        if changed {
            write_state(&nodes, last_change_ms)?;
        }
        if last_status.elapsed() >= Duration::from_millis(200) {
            last_status = Instant::now();
            owner_only_shared_memory(&run);
            let state = write_state(&nodes, last_change_ms)?;
            let mut snap = agg.snapshot(&run, state.nodes, last_change_ms);
            snap.arm = arm.map(str::to_string);
            write_atomic(&dir.join("status.json"), &serde_json::to_string(&snap)?)?;
            if arm.is_some() && last_progress.elapsed() >= Duration::from_secs(10) {
                last_progress = Instant::now();
                eprintln!("[sos] {run}/{}: {}", arm.unwrap_or(""), monitor::progress_line(&snap, config.learner.budget_env_steps));
            }
            if let Some(c) = checks.as_mut() {
                report_check(&run, arm, c.poll(false));
            }
            if config.run.max_env_steps > 0 && snap.env_steps >= config.run.max_env_steps {
                stop_reason = "finished its env-step budget";
                outcome = Outcome::Finished;
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    for m in nodes.iter_mut().rev() {
        if let Some(status) = terminate(m, grace) {
            eprintln!("[sos] {run}: stopped {} ({status})", m.name);
        }
    }
    if let (Some(c), Outcome::Finished) = (checks.as_mut(), &outcome) {
        report_check(&run, arm, c.poll(true));
    }
    write_state(&nodes, last_change_ms)?;
    drop(metrics);
    drop(bus);
    remove_domain_files(&run);
    let _ = fs::remove_file(dir.join("control").join("stop"));
    if let Some(why) = crash {
        bail!("run '{run}': {why} (logs in {})", dir.join("logs").display());
    }
    eprintln!("[sos] {run}: {stop_reason}; logs and metrics in {}", dir.display());
    Ok(outcome)
}

/// What a node would refuse at start, checked by the launcher first: the checkpoint the
/// learned executor or the dqn planner is told to act from must load into its network.
pub fn preflight(node: &str, config: &RunConfig) -> Result<()> {
    let (path, spec) = match node {
        "executor" if config.executor.backend == "learned" && !config.executor.checkpoint.is_empty() => (&config.executor.checkpoint, config.skills_spec()),
        "planner" if config.planner.kind == "dqn" && !config.planner.checkpoint.is_empty() => (&config.planner.checkpoint, config.high_spec()),
        _ => return Ok(()),
    };
    let spec = spec.map_err(anyhow::Error::msg)?;
    agent::learner::load_policy(Path::new(path), &spec).with_context(|| format!("{node}.checkpoint"))?;
    Ok(())
}

/// Failures in a row, each within 5 s of its start, after which a node stops its run.
const CRASH_LOOP: u32 = 5;

/// The last non-empty line of a node's log (its error, when it failed).
fn last_line(path: &Path) -> Option<String> {
    let text = fs::read(path).ok()?;
    let tail = &text[text.len().saturating_sub(4096)..];
    String::from_utf8_lossy(tail).lines().rev().map(str::trim).find(|l| !l.is_empty()).map(str::to_string)
}

fn report_check(run: &str, arm: Option<&str>, check: Result<Option<Check>>) {
    let arm = arm.unwrap_or("");
    match check {
        Ok(Some(c)) => eprintln!(
            "[sos] {run}/{arm}: composed check at {} env steps (update {}): success {:.2}, return {:.2} over {} episodes at order {} ({:.1} s)",
            c.env_steps, c.updates, c.success, c.return_mean, c.episodes, c.order, c.seconds
        ),
        Ok(None) => {}
        Err(e) => eprintln!("[sos] {run}/{arm}: composed check failed: {e:#}"),
    }
}

fn serve_swap(run: &str, req_path: &Path, nodes: &mut [Managed], dir: &Path, grace: Duration) -> SwapReply {
    let fail = |message: String| SwapReply { ok: false, message, old_pid: 0, new_pid: 0 };
    let req: SwapRequest = match fs::read_to_string(req_path).ok().and_then(|t| serde_json::from_str(&t).ok()) {
        Some(r) => r,
        None => return fail("unreadable swap request".into()),
    };
    let Some(m) = nodes.iter_mut().find(|m| m.name == req.node) else {
        return fail(format!("run '{run}' has no node named '{}'", req.node));
    };
    match RunConfig::parse(&req.config, &format!("swap of {}", req.node), &[]) {
        Err(e) => return fail(e.to_string()),
        // A node that could not start with this config keeps the old one running.
        Ok(c) => {
            if let Err(e) = preflight(m.name, &c) {
                return fail(format!("{e:#}; {} (pid {}) keeps running", m.name, m.pid));
            }
            // The swapped config's restart policy governs the new process.
            m.policy = c.restart_policy(m.name);
        }
    }
    if let Err(e) = write_atomic(&m.config_path, &req.config) {
        return fail(format!("{e:#}"));
    }
    let old_pid = m.pid;
    // The old process goes first, so two planners never answer the same tick.
    terminate(m, grace);
    if let Err(e) = spawn(run, m, dir) {
        return fail(format!("{e:#}"));
    }
    SwapReply { ok: true, message: format!("swapped {} (pid {old_pid} → {})", m.name, m.pid), old_pid, new_pid: m.pid }
}
