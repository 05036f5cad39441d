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

use crate::monitor::Aggregator;
use crate::runs::{self, pid_alive, run_dir, write_atomic, NodeEntry, RunState};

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
}

pub fn node_binary(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the sos binary")?;
    let path = exe.with_file_name(format!("sos-{name}"));
    if !path.exists() {
        bail!("node binary {} not found (build the workspace: cargo build --release)", path.display());
    }
    Ok(path)
}

fn spawn(run: &str, m: &mut Managed, dir: &Path) -> Result<()> {
    let log = OpenOptions::new().create(true).append(true).open(dir.join("logs").join(format!("{}.log", m.name)))?;
    let child = Command::new(node_binary(m.name)?)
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
    Ok(())
}

fn terminate(m: &mut Managed, grace: Duration) -> Option<std::process::ExitStatus> {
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

pub fn run(config_path: &Path, name: Option<&str>) -> Result<()> {
    // Every node's config is checked before any node starts.
    let config = RunConfig::load(config_path, &[])?;
    let run = match name {
        Some(n) => n.to_string(),
        None => config_path.file_stem().map(|s| s.to_string_lossy().replace('.', "_")).unwrap_or_else(|| "run".into()),
    };
    messages::check_run_name(&run)?;
    for n in NODES {
        node_binary(n)?;
    }
    if let Ok(state) = runs::read_state(&run) {
        if pid_alive(state.launcher_pid) && state.launcher_pid != std::process::id() {
            bail!("run '{run}' is already running (launcher pid {}); stop it with `sos stop --run {run}`", state.launcher_pid);
        }
    }
    clean_stale(&run);
    let dir = run_dir(&run);
    for sub in ["logs", "nodes", "control"] {
        fs::create_dir_all(dir.join(sub)).with_context(|| format!("creating {}", dir.join(sub).display()))?;
    }
    for e in fs::read_dir(dir.join("control"))?.flatten() {
        let _ = fs::remove_file(e.path());
    }
    let resolved = config.to_toml();
    write_atomic(&dir.join("config.toml"), &resolved)?;
    let mut nodes: Vec<Managed> = Vec::new();
    for n in NODES {
        let path = dir.join("nodes").join(format!("{n}.toml"));
        write_atomic(&path, &resolved)?;
        nodes.push(Managed { name: n, child: None, pid: 0, restarts: 0, policy: config.restart_policy(n), config_path: path });
    }
    let bus = Bus::open(&run, "launcher").context("opening the bus")?;
    let metrics = bus.metric_subscriber()?;
    let mut metrics_file = OpenOptions::new().create(true).append(true).open(dir.join("metrics.jsonl"))?;
    let mut agg = Aggregator::new(&config.env.task);
    let grace = Duration::from_secs_f64(config.run.grace_s);
    let mut last_change_ms = messages::unix_ms();
    for m in nodes.iter_mut() {
        spawn(&run, m, &dir)?;
        eprintln!("[sos] {run}: started {} (pid {})", m.name, m.pid);
    }
    let write_state = |nodes: &[Managed], last_change_ms: u64| -> Result<RunState> {
        let state = RunState {
            run: run.clone(),
            launcher_pid: std::process::id(),
            nodes: nodes.iter().map(|m| NodeEntry { name: m.name.into(), pid: m.pid, alive: m.child.is_some(), restarts: m.restarts }).collect(),
            last_change_ms,
        };
        write_atomic(&dir.join("state.json"), &serde_json::to_string_pretty(&state)?)?;
        Ok(state)
    };
    write_state(&nodes, last_change_ms)?;
    eprintln!("[sos] {run}: running; `sos monitor --run {run}` to watch, `sos stop --run {run}` or Ctrl-C to stop");
    let mut last_status = Instant::now();
    let mut stop_reason = "stopped";
    loop {
        if !bus.alive() || dir.join("control").join("stop").exists() {
            break;
        }
        // Metrics: into the run folder and the monitor's aggregate.
        while let Some(sample) = metrics.receive()? {
            for m in sample.payload() {
                agg.add(m);
                writeln!(metrics_file, "{}", metric_json(m))?;
            }
        }
        // Supervision.
        let mut changed = false;
        for m in nodes.iter_mut() {
            let Some(child) = m.child.as_mut() else { continue };
            if let Ok(Some(status)) = child.try_wait() {
                m.child = None;
                let restart = match m.policy {
                    RestartPolicy::Always => true,
                    RestartPolicy::OnFailure => !status.success(),
                    RestartPolicy::Never => false,
                };
                if restart {
                    m.restarts += 1;
                    spawn(&run, m, &dir)?;
                    eprintln!("[sos] {run}: node {} exited ({status}); restarted as pid {} (restart {})", m.name, m.pid, m.restarts);
                } else {
                    eprintln!("[sos] {run}: node {} exited ({status}); not restarted (policy {:?})", m.name, m.policy);
                }
                last_change_ms = messages::unix_ms();
                changed = true;
            }
        }
        // Swap requests.
        for e in fs::read_dir(dir.join("control"))?.flatten() {
            let path = e.path();
            if path.extension().is_some_and(|x| x == "req") {
                let reply = serve_swap(&run, &path, &mut nodes, &dir, grace);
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
            let state = write_state(&nodes, last_change_ms)?;
            let snap = agg.snapshot(&run, state.nodes, last_change_ms);
            write_atomic(&dir.join("status.json"), &serde_json::to_string(&snap)?)?;
            if config.run.max_env_steps > 0 && snap.env_steps >= config.run.max_env_steps {
                stop_reason = "finished its env-step budget";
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
    write_state(&nodes, last_change_ms)?;
    drop(metrics);
    drop(bus);
    remove_domain_files(&run);
    let _ = fs::remove_file(dir.join("control").join("stop"));
    eprintln!("[sos] {run}: {stop_reason}; logs and metrics in {}", dir.display());
    Ok(())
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
    if let Err(e) = RunConfig::parse(&req.config, &format!("swap of {}", req.node), &[]) {
        return fail(e.to_string());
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

fn metric_json(m: &messages::Metric) -> String {
    match m.kind {
        messages::METRIC_EPISODE => format!(
            "{{\"kind\":\"episode\",\"episode\":{},\"order\":{},\"success\":{},\"return\":{},\"steps\":{},\"tick\":{},\"start_unix_ms\":{},\"end_unix_ms\":{}}}",
            m.episode, m.order, m.success != 0, m.ret, m.steps, m.tick, m.start_unix_ms, m.end_unix_ms
        ),
        _ => format!(
            "{{\"kind\":\"node\",\"node\":\"{}\",\"pid\":{},\"tick\":{},\"counters\":{{\"ticks\":{},\"stale\":{},\"invalid\":{},\"foreign\":{}}}}}",
            messages::NODE_NAMES.get(m.node as usize).copied().unwrap_or("?"),
            m.pid,
            m.tick,
            m.counters[0],
            m.counters[1],
            m.counters[2],
            m.counters[3]
        ),
    }
}
