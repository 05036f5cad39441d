//! One node set under supervision: start it, restart its nodes per policy and watch them for
//! hangs, serve swap requests, collect metrics into the run folder, and stop cleanly on Ctrl-C
//! or `sos stop` (SIGTERM, a grace period, SIGKILL, and no shared-memory file left).

use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use config::{Arm, Node, RestartPolicy, RunConfig};
use messages::Bus;
use runfolder::Aggregator;

use crate::checks::{Check, Checks};
use crate::process::{
    clean_stale, last_line, owner_only_shared_memory, remove_domain_files, spawn, terminate,
    Managed, CRASH_LOOP,
};
use crate::runs::{write_atomic, NodeEntry, RunState};
use crate::swap::serve_swap;

/// How a node set ended.
pub enum Outcome {
    /// The learner spent its budget (training arm) or the env-step budget ran out.
    Finished,
    /// Ctrl-C, SIGTERM or `sos stop`.
    Stopped,
}

/// Runs one node set until it is stopped or its budget is spent.
pub(crate) fn supervise(
    run: &str,
    config: &RunConfig,
    dir: &Path,
    arm: Option<Arm>,
    mut checks: Option<Checks>,
) -> Result<Outcome> {
    let run = run.to_string();
    clean_stale(&run);
    for sub in ["logs", "nodes", "control"] {
        fs::create_dir_all(dir.join(sub))
            .with_context(|| format!("creating {}", dir.join(sub).display()))?;
    }
    for e in fs::read_dir(dir.join("control"))?.flatten() {
        let _ = fs::remove_file(e.path());
    }
    let resolved = config.to_toml();
    let grace = Duration::from_secs_f64(config.run.grace_s);
    let mut nodes = NodeSet {
        run: run.clone(),
        nodes: Vec::new(),
        grace,
    };
    for n in config.nodes() {
        let path = dir.join("nodes").join(format!("{n}.toml"));
        write_atomic(&path, &resolved)?;
        nodes.push(Managed {
            node: n,
            name: n.name(),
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
    let mut metrics_file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)?;
    // Where this launcher's records start in the file (0 again after a rotation), and its size.
    let metrics_from = std::cell::Cell::new(metrics_file.metadata()?.len());
    let first_from = metrics_from.get();
    let rotations = std::cell::Cell::new(0u64);
    let mut metrics_len = metrics_from.get();
    let soft = SoftWrites::new(&run);
    let mut metrics_lost = 0u64;
    let domain = config.env.domain().map_err(anyhow::Error::msg)?;
    let mut agg = Aggregator::new(&config.env.task, domain);
    let mut last_change_ms = messages::unix_ms();
    for m in nodes.iter_mut() {
        spawn(&run, m, dir)?;
        say!("[sos] {run}: started {} (pid {})", m.name, m.pid);
    }
    // `metrics_dropped`: the aggregate's count of metric samples no node sends.
    let write_state =
        |nodes: &[Managed], last_change_ms: u64, metrics_dropped: u64| -> Result<RunState> {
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
                        silent_s: Some(m.silent_s())
                            .filter(|&s| m.child.is_some() && s > runfolder::runs::SILENT_S),
                    })
                    .collect(),
                last_change_ms,
                domain: config.env.domain.name().into(),
                task: config.env.task.clone(),
                arm: arm.map(|a| a.name().to_string()),
                metrics_path: metrics_path.display().to_string(),
                metrics_from: metrics_from.get(),
                metrics_dropped,
                parts: Vec::new(),
                launch_id: crate::process::launch_id().to_string(),
                metrics_rotations: rotations.get(),
                metrics_from_rotated: if rotations.get() == 1 { first_from } else { 0 },
            };
            soft.check(
                &dir.join("state.json"),
                write_atomic(
                    &dir.join("state.json"),
                    &serde_json::to_string_pretty(&state)?,
                ),
            );
            Ok(state)
        };
    write_state(&nodes, last_change_ms, agg.bad_records)?;
    say!("[sos] {run}: running; `sos monitor --run {run}` to watch, `sos stop --run {run}` or Ctrl-C to stop");
    let mut last_status = Instant::now();
    let mut last_progress = Instant::now();
    let mut stop_reason = "stopped";
    let mut outcome = Outcome::Stopped;
    // A node set with learners is finished when each of them has spent its budget.
    let learners: Vec<&str> = config
        .nodes()
        .into_iter()
        .filter(|n| matches!(n, Node::Learner | Node::HighLearner))
        .map(Node::name)
        .collect();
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
            // Another host's node may have a local node's name and pid: only this part's count.
            let here = sample.user_header().origin == bus.origin;
            for m in sample.payload() {
                // A sample no node sends is counted by the aggregate and not written.
                let Some(record) = agg.add_metric(m, now) else {
                    continue;
                };
                if let (true, messages::Record::Node(beat)) = (here, &record) {
                    let name = messages::NODE_NAMES[beat.detail.node() as usize];
                    if let Some(n) = nodes
                        .iter_mut()
                        .find(|n| n.name == name && n.pid == beat.pid)
                    {
                        n.last_beat = Some(Instant::now());
                    }
                }
                let line = runfolder::record::to_json(&record, now);
                // A full disk loses records from the file (counted), not the run.
                match writeln!(metrics_file, "{line}") {
                    Ok(()) => metrics_len += line.len() as u64 + 1,
                    Err(e) => {
                        metrics_lost += 1;
                        soft.check(
                            &metrics_path,
                            Err(anyhow::Error::from(e).context(format!(
                                "{metrics_lost} metric records not written so far"
                            ))),
                        );
                        continue;
                    }
                }
                if metrics_lost > 0 {
                    soft.check(&metrics_path, Ok(()));
                    say!("[sos] {run}: {metrics_lost} metric records could not be written to {} (the monitor counted them)", metrics_path.display());
                    metrics_lost = 0;
                }
            }
            if metrics_len > config.run.metrics_rotate_mb << 20 {
                // The newest records stay in metrics.jsonl, the ones before in metrics.1.jsonl
                // (replacing older ones): a long run at K = 64 writes ~1.6 MB/s.
                let old = metrics_path.with_extension("1.jsonl");
                fs::rename(&metrics_path, &old).with_context(|| {
                    format!("rotating {} to {}", metrics_path.display(), old.display())
                })?;
                metrics_file = OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&metrics_path)
                    .with_context(|| format!("opening {}", metrics_path.display()))?;
                metrics_from.set(0);
                rotations.set(rotations.get() + 1);
                metrics_len = 0;
                write_state(&nodes, last_change_ms, agg.bad_records)?;
            }
        }
        // Supervision.
        let mut changed = false;
        for m in nodes.iter_mut() {
            if m.respawn_at.is_some_and(|t| Instant::now() >= t) {
                m.restarts += 1;
                spawn(&run, m, dir)?;
                say!(
                    "[sos] {run}: node {} restarted as pid {} (restart {})",
                    m.name,
                    m.pid,
                    m.restarts
                );
                last_change_ms = messages::unix_ms();
                changed = true;
                continue;
            }
            let silent = m.silent_s();
            let Some(child) = m.child.as_mut() else {
                continue;
            };
            if config.run.hang_s > 0.0 && silent > config.run.hang_s {
                // Hung (stopped, deadlocked): killed here, restarted below by its policy.
                say!("[sos] {run}: node {} (pid {}) sent no heartbeat for {silent:.0} s (run.hang_s {}); killing it as hung", m.name, m.pid, config.run.hang_s);
                let _ = child.kill();
                // Once: the kill lands within a tick, and the restart below resets the watch.
                m.last_beat = Some(Instant::now());
            }
            if let Ok(Some(status)) = child.try_wait() {
                m.child = None;
                if learners.contains(&m.name)
                    && status.success()
                    && finished_marker(m.name).exists()
                {
                    say!("[sos] {run}: {} finished its budget", m.name);
                    finished.push(m.name);
                    continue;
                }
                let refused = status.code() == Some(messages::EXIT_REFUSED as i32);
                let restart = !refused
                    && match m.policy {
                        RestartPolicy::Always => true,
                        RestartPolicy::OnFailure => !status.success(),
                        RestartPolicy::Never => false,
                    };
                let log = dir.join("logs").join(format!("{}.log", m.name));
                let said = if status.success() {
                    String::new()
                } else {
                    last_line(&log)
                        .map(|l| format!(": {l}"))
                        .unwrap_or_default()
                };
                if refused {
                    crash = Some(format!(
                        "node {} refused to run as configured; stopping the run{said}",
                        m.name
                    ));
                    say!("[sos] {run}: {}", crash.as_deref().unwrap_or_default());
                } else if restart {
                    // Crash loops back off: 0.1 s, 0.2 s, … up to 5 s between attempts, and
                    // end the run after CRASH_LOOP failures in a row within 5 s of starting.
                    m.quick_failures = if m.started.elapsed() < Duration::from_secs(5) {
                        m.quick_failures + 1
                    } else {
                        0
                    };
                    let delay =
                        Duration::from_millis((100u64 << m.quick_failures.min(6)).min(5000));
                    if m.quick_failures >= CRASH_LOOP {
                        crash = Some(format!("node {} failed {} times in a row within 5 s of starting; stopping the run{said}", m.name, m.quick_failures));
                        say!("[sos] {run}: {}", crash.as_deref().unwrap_or_default());
                    } else if m.quick_failures == 0 {
                        m.restarts += 1;
                        spawn(&run, m, dir)?;
                        say!("[sos] {run}: node {} exited ({status}){said}; restarted as pid {} (restart {})", m.name, m.pid, m.restarts);
                    } else {
                        m.respawn_at = Some(Instant::now() + delay);
                        say!(
                            "[sos] {run}: node {} exited ({status}) {:.1} s after start{said}; restarting in {:.1} s (see {})",
                            m.name,
                            m.started.elapsed().as_secs_f64(),
                            delay.as_secs_f64(),
                            log.display()
                        );
                    }
                } else {
                    say!(
                        "[sos] {run}: node {} exited ({status}){said}; not restarted (policy {:?})",
                        m.name,
                        m.policy
                    );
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
                write_atomic(
                    &path.with_extension("done"),
                    &serde_json::to_string(&reply)?,
                )?;
                if reply.ok {
                    say!("[sos] {run}: {}", reply.message);
                    last_change_ms = messages::unix_ms();
                    changed = true;
                }
            }
        }
        if changed {
            write_state(&nodes, last_change_ms, agg.bad_records)?;
        }
        if last_status.elapsed() >= Duration::from_millis(200) {
            last_status = Instant::now();
            owner_only_shared_memory(&run);
            let state = write_state(&nodes, last_change_ms, agg.bad_records)?;
            let mut snap = agg.snapshot(&run, state.nodes, last_change_ms);
            snap.arm = arm.map(|a| a.name().to_string());
            soft.check(
                &dir.join("status.json"),
                write_atomic(&dir.join("status.json"), &serde_json::to_string(&snap)?),
            );
            if arm.is_some() && last_progress.elapsed() >= Duration::from_secs(10) {
                last_progress = Instant::now();
                say!(
                    "[sos] {run}/{}: {}",
                    arm.map_or("", Arm::name),
                    runfolder::progress_line(&snap, config.stage_budget())
                );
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
            say!("[sos] {run}: stopped {} ({status})", m.name);
        }
    }
    if let (Some(c), Outcome::Finished) = (checks.as_mut(), &outcome) {
        report_check(&run, arm, c.poll(true));
    }
    write_state(&nodes, last_change_ms, agg.bad_records)?;
    drop(metrics);
    drop(bus);
    remove_domain_files(&run);
    let _ = fs::remove_file(dir.join("control").join("stop"));
    if let Some(why) = crash {
        bail!(
            "run '{run}': {why} (logs in {})",
            dir.join("logs").display()
        );
    }
    say!(
        "[sos] {run}: {stop_reason}; logs and metrics in {}",
        dir.display()
    );
    Ok(outcome)
}

/// A node set's processes. However `supervise` ends (an error on the way included), what is
/// still running is stopped in reverse start order and the run's shared memory is removed.
struct NodeSet {
    run: String,
    nodes: Vec<Managed>,
    grace: Duration,
}

impl std::ops::Deref for NodeSet {
    type Target = Vec<Managed>;
    fn deref(&self) -> &Vec<Managed> {
        &self.nodes
    }
}

impl std::ops::DerefMut for NodeSet {
    fn deref_mut(&mut self) -> &mut Vec<Managed> {
        &mut self.nodes
    }
}

impl Drop for NodeSet {
    fn drop(&mut self) {
        for m in self.nodes.iter_mut().rev() {
            if let Some(status) = terminate(m, self.grace) {
                say!("[sos] {}: stopped {} ({status})", self.run, m.name);
            }
        }
        remove_domain_files(&self.run);
    }
}

/// The files the launcher keeps writing while it supervises (state, status, metrics). One that
/// cannot be written (a full disk) is said once, with its path, and again when it is written
/// again; the run goes on, with the previous whole file in place.
struct SoftWrites {
    run: String,
    failing: std::cell::RefCell<std::collections::BTreeSet<PathBuf>>,
}

impl SoftWrites {
    fn new(run: &str) -> Self {
        SoftWrites {
            run: run.into(),
            failing: Default::default(),
        }
    }

    fn check(&self, path: &Path, result: Result<()>) {
        let mut failing = self.failing.borrow_mut();
        match result {
            Ok(()) if failing.remove(path) => {
                say!("[sos] {}: writing {} again", self.run, path.display())
            }
            Ok(()) => {}
            Err(e) => {
                if failing.insert(path.to_path_buf()) {
                    say!("[sos] {}: cannot write {}: {e:#}; the run goes on, the file keeps its last good contents", self.run, path.display());
                }
            }
        }
    }
}

fn report_check(run: &str, arm: Option<Arm>, check: Result<Option<Check>>) {
    let arm = arm.map_or("", Arm::name);
    match check {
        Ok(Some(c)) => say!(
            "[sos] {run}/{arm}: composed check at {} env steps (update {}): success {:.2}, return {:.2} over {} episodes at order {} ({:.1} s)",
            c.env_steps,
            c.updates,
            c.success,
            c.return_mean,
            c.episodes,
            c.order,
            c.seconds
        ),
        Ok(None) => {}
        Err(e) => say!("[sos] {run}/{arm}: composed check failed: {e:#}"),
    }
}
