//! One node set under supervision: start it, restart its nodes per policy and watch them for
//! hangs, serve swap requests, collect metrics into the run folder, and stop cleanly on Ctrl-C
//! or `sos stop` (SIGTERM, a grace period, SIGKILL, and no shared-memory file left).

use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use config::{Arm, Node, RestartPolicy, RunConfig};
use messages::{Bus, Metric, Sub};
use runfolder::Aggregator;

use crate::nodeset::process::{
    clean_stale, last_line, owner_only_shared_memory, remove_domain_files, spawn, terminate,
    Managed, CRASH_LOOP,
};
use crate::nodeset::swap::serve_swap;
use crate::runs::{write_atomic, NodeEntry, RunState};
use crate::training::checks::{Check, Checks};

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
    checks: Option<Checks>,
) -> Result<Outcome> {
    Supervisor::start(run, config, dir, arm, checks)?.run()
}

/// The launcher's side of one node set: its processes, its bus, the metrics file and the run
/// folder's state and status, and the figures aggregated from the metrics.
struct Supervisor<'a> {
    run: String,
    config: &'a RunConfig,
    dir: &'a Path,
    arm: Option<Arm>,
    checks: Option<Checks>,
    grace: Duration,
    /// Before the bus: a port goes before its node.
    metrics: Sub<Metric>,
    bus: Bus,
    file: MetricsFile,
    soft: SoftWrites,
    agg: Aggregator,
    /// When a node last started, stopped or was swapped (unix ms).
    last_change_ms: u64,
    /// The learners: the node set is finished when each has spent its budget.
    learners: Vec<&'static str>,
    finished: Vec<&'static str>,
    state_dir: PathBuf,
    /// A node that keeps failing at once stops the run with its error.
    crash: Option<String>,
    /// Last: dropped after the bus, so that its drop stops what still runs and removes the
    /// run's shared memory once nothing holds it.
    nodes: NodeSet,
}

impl<'a> Supervisor<'a> {
    /// Prepares the run folder, opens the bus and the metrics file, and starts every node.
    fn start(
        run: &str,
        config: &'a RunConfig,
        dir: &'a Path,
        arm: Option<Arm>,
        checks: Option<Checks>,
    ) -> Result<Supervisor<'a>> {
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
        fs::create_dir_all(&state_dir)
            .with_context(|| format!("creating {}", state_dir.display()))?;
        let bus = Bus::open(&run, "launcher").context("opening the bus")?;
        let metrics = bus.metric_subscriber()?;
        let file =
            MetricsFile::open(std::env::current_dir()?.join(state_dir.join("metrics.jsonl")))?;
        let domain = config.env.domain().map_err(anyhow::Error::msg)?;
        let agg = Aggregator::new(&config.env.task, domain);
        for m in nodes.iter_mut() {
            spawn(&run, m, dir)?;
            say!("[sos] {run}: started {} (pid {})", m.name, m.pid);
        }
        let learners = config
            .nodes()
            .into_iter()
            .filter(|n| matches!(n, Node::Learner | Node::HighLearner))
            .map(Node::name)
            .collect();
        let s = Supervisor {
            soft: SoftWrites::new(&run),
            run,
            config,
            dir,
            arm,
            checks,
            grace,
            metrics,
            bus,
            file,
            agg,
            last_change_ms: messages::unix_ms(),
            learners,
            finished: Vec::new(),
            state_dir,
            crash: None,
            nodes,
        };
        s.write_state()?;
        let run = &s.run;
        say!("[sos] {run}: running; `sos monitor --run {run}` to watch, `sos stop --run {run}` or Ctrl-C to stop");
        Ok(s)
    }

    /// Supervises until the run is stopped, a node crash-loops or refuses, or the budget is
    /// spent; then stops every node.
    fn run(mut self) -> Result<Outcome> {
        let mut last_status = Instant::now();
        let mut last_progress = Instant::now();
        let mut ended = ("stopped", Outcome::Stopped);
        loop {
            let stop = self.dir.join("control").join("stop");
            if !self.bus.alive() || stop.exists() || self.crash.is_some() {
                break;
            }
            self.drain_metrics()?;
            let mut changed = self.watch_nodes()?;
            if !self.learners.is_empty() && self.learners.iter().all(|l| self.finished.contains(l))
            {
                ended = ("finished its training budget", Outcome::Finished);
                break;
            }
            changed |= self.serve_swaps()?;
            if changed {
                self.write_state()?;
            }
            if last_status.elapsed() >= Duration::from_millis(200) {
                last_status = Instant::now();
                let progress = last_progress.elapsed() >= Duration::from_secs(10);
                if progress {
                    last_progress = Instant::now();
                }
                if self.publish_status(progress)? {
                    ended = ("finished its env-step budget", Outcome::Finished);
                    break;
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.finish(ended.0, ended.1)
    }

    /// Writes `state.json`: the node table and where this launcher's metrics are.
    fn write_state(&self) -> Result<RunState> {
        let state = RunState {
            run: self.run.clone(),
            launcher_pid: std::process::id(),
            nodes: self
                .nodes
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
            last_change_ms: self.last_change_ms,
            domain: self.config.env.domain.name().into(),
            task: self.config.env.task.clone(),
            arm: self.arm.map(|a| a.name().to_string()),
            metrics_path: self.file.path.display().to_string(),
            metrics_from: self.file.from,
            // The aggregate's count of metric samples no node sends.
            metrics_dropped: self.agg.bad_records,
            parts: Vec::new(),
            launch_id: crate::nodeset::process::launch_id().to_string(),
            metrics_rotations: self.file.rotations,
            metrics_from_rotated: if self.file.rotations == 1 {
                self.file.first_from
            } else {
                0
            },
        };
        let path = self.dir.join("state.json");
        self.soft.check(
            &path,
            write_atomic(&path, &serde_json::to_string_pretty(&state)?),
        );
        Ok(state)
    }

    /// Metrics: into the run folder's file and the monitor's aggregate; heartbeats mark their
    /// nodes alive.
    fn drain_metrics(&mut self) -> Result<()> {
        let run = &self.run;
        while let Some(sample) = self.metrics.receive()? {
            let now = messages::unix_ms();
            // Another host's node may have a local node's name and pid: only this part's count.
            let here = sample.user_header().origin == self.bus.origin;
            for m in sample.payload() {
                // A sample no node sends is counted by the aggregate and not written.
                let Some(record) = self.agg.add_metric(m, now) else {
                    continue;
                };
                if let (true, messages::Record::Node(beat)) = (here, &record) {
                    let name = messages::NODE_NAMES[beat.detail.node() as usize];
                    if let Some(n) = self
                        .nodes
                        .iter_mut()
                        .find(|n| n.name == name && n.pid == beat.pid)
                    {
                        n.last_beat = Some(Instant::now());
                    }
                }
                let line = runfolder::record::to_json(&record, now);
                self.file.write(&line, &self.soft, run);
            }
            if self.file.len > self.config.run.metrics_rotate_mb << 20 {
                self.file.rotate()?;
                self.write_state()?;
            }
        }
        Ok(())
    }

    /// Restarts due, hung nodes killed, exits handled by each node's policy. Returns whether a
    /// node started or stopped.
    fn watch_nodes(&mut self) -> Result<bool> {
        let mut changed = false;
        for i in 0..self.nodes.len() {
            let m = &mut self.nodes[i];
            if m.respawn_at.is_some_and(|t| Instant::now() >= t) {
                m.restarts += 1;
                spawn(&self.run, m, self.dir)?;
                say!(
                    "[sos] {}: node {} restarted as pid {} (restart {})",
                    self.run,
                    m.name,
                    m.pid,
                    m.restarts
                );
                self.last_change_ms = messages::unix_ms();
                changed = true;
                continue;
            }
            let silent = m.silent_s();
            let Some(child) = m.child.as_mut() else {
                continue;
            };
            let hang_s = self.config.run.hang_s;
            if hang_s > 0.0 && silent > hang_s {
                // Hung (stopped, deadlocked): killed here, restarted below by its policy.
                say!("[sos] {}: node {} (pid {}) sent no heartbeat for {silent:.0} s (run.hang_s {hang_s}); killing it as hung", self.run, m.name, m.pid);
                let _ = child.kill();
                // Once: the kill lands within a tick, and the restart below resets the watch.
                m.last_beat = Some(Instant::now());
            }
            if let Ok(Some(status)) = child.try_wait() {
                m.child = None;
                if self.node_exited(i, status)? {
                    self.last_change_ms = messages::unix_ms();
                    changed = true;
                }
            }
        }
        Ok(changed)
    }

    /// Node `i` exited with `status`: a learner done with its budget is finished; otherwise it
    /// is restarted by its policy, at once or after a crash loop's back-off, or ends the run when
    /// it refused its config or keeps failing. Returns whether the node table changed.
    fn node_exited(&mut self, i: usize, status: std::process::ExitStatus) -> Result<bool> {
        let (run, dir) = (&self.run, self.dir);
        let m = &mut self.nodes[i];
        if self.learners.contains(&m.name)
            && status.success()
            && self.state_dir.join(m.name).join("finished.json").exists()
        {
            say!("[sos] {run}: {} finished its budget", m.name);
            self.finished.push(m.name);
            return Ok(false);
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
            let why = format!(
                "node {} refused to run as configured; stopping the run{said}",
                m.name
            );
            say!("[sos] {run}: {why}");
            self.crash = Some(why);
        } else if restart {
            // Crash loops back off: 0.1 s, 0.2 s, … up to 5 s between attempts, and end the
            // run after CRASH_LOOP failures in a row within 5 s of starting.
            m.quick_failures = if m.started.elapsed() < Duration::from_secs(5) {
                m.quick_failures + 1
            } else {
                0
            };
            let delay = Duration::from_millis((100u64 << m.quick_failures.min(6)).min(5000));
            if m.quick_failures >= CRASH_LOOP {
                let why = format!("node {} failed {} times in a row within 5 s of starting; stopping the run{said}", m.name, m.quick_failures);
                say!("[sos] {run}: {why}");
                self.crash = Some(why);
            } else if m.quick_failures == 0 {
                m.restarts += 1;
                spawn(run, m, dir)?;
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
        Ok(true)
    }

    /// Serves the swap requests `sos swap` left in the control folder. Returns whether a node
    /// was swapped.
    fn serve_swaps(&mut self) -> Result<bool> {
        let mut changed = false;
        for e in fs::read_dir(self.dir.join("control"))?.flatten() {
            let path = e.path();
            if path.extension().is_some_and(|x| x == "req") {
                let reply = serve_swap(&self.run, &path, &mut self.nodes, self.dir, self.grace);
                let _ = fs::remove_file(&path);
                write_atomic(
                    &path.with_extension("done"),
                    &serde_json::to_string(&reply)?,
                )?;
                if reply.ok {
                    say!("[sos] {}: {}", self.run, reply.message);
                    self.last_change_ms = messages::unix_ms();
                    changed = true;
                }
            }
        }
        Ok(changed)
    }

    /// The status snapshot (every 200 ms): `state.json`, `status.json`, a progress line when
    /// `progress`, the composed checks. Returns whether the env-step budget is spent.
    fn publish_status(&mut self, progress: bool) -> Result<bool> {
        let run = &self.run;
        owner_only_shared_memory(run);
        let state = self.write_state()?;
        let mut snap = self.agg.snapshot(run, state.nodes, self.last_change_ms);
        snap.arm = self.arm.map(|a| a.name().to_string());
        let status = self.dir.join("status.json");
        self.soft.check(
            &status,
            write_atomic(&status, &serde_json::to_string(&snap)?),
        );
        if self.arm.is_some() && progress {
            say!(
                "[sos] {run}/{}: {}",
                self.arm.map_or("", Arm::name),
                runfolder::progress_line(&snap, self.config.stage_budget())
            );
        }
        if let Some(c) = self.checks.as_mut() {
            report_check(run, self.arm, c.poll(false));
        }
        let max = self.config.run.max_env_steps;
        Ok(max > 0 && snap.env_steps >= max)
    }

    /// Stops every node (reverse start order), runs the last check of a finished stage, writes
    /// the final state and removes the run's shared memory.
    fn finish(mut self, reason: &str, outcome: Outcome) -> Result<Outcome> {
        for m in self.nodes.iter_mut().rev() {
            if let Some(status) = terminate(m, self.grace) {
                say!("[sos] {}: stopped {} ({status})", self.run, m.name);
            }
        }
        if let (Some(c), Outcome::Finished) = (self.checks.as_mut(), &outcome) {
            report_check(&self.run, self.arm, c.poll(true));
        }
        if self.arm.is_some() {
            let stage = if self.config.high.enabled {
                crate::training::train::Stage::High
            } else {
                crate::training::train::Stage::Skills
            };
            crate::training::train::add_held_time(&self.state_dir, stage, self.agg.held_s);
        }
        self.write_state()?;
        let Supervisor {
            run,
            dir,
            bus,
            metrics,
            crash,
            nodes,
            ..
        } = self;
        drop(metrics);
        drop(bus);
        remove_domain_files(&run);
        let _ = fs::remove_file(dir.join("control").join("stop"));
        drop(nodes);
        if let Some(why) = crash {
            bail!(
                "run '{run}': {why} (logs in {})",
                dir.join("logs").display()
            );
        }
        say!(
            "[sos] {run}: {reason}; logs and metrics in {}",
            dir.display()
        );
        Ok(outcome)
    }
}

/// The run's metrics file `metrics.jsonl`, appended to as records arrive and rotated to
/// `metrics.1.jsonl` past `run.metrics_rotate_mb`.
struct MetricsFile {
    path: PathBuf,
    file: fs::File,
    /// Where this launcher's records start in the file (0 again after a rotation).
    from: u64,
    /// Where they started before the first rotation.
    first_from: u64,
    rotations: u64,
    /// The file's size.
    len: u64,
    /// Records not written since the last one that was (a full disk).
    lost: u64,
}

impl MetricsFile {
    fn open(path: PathBuf) -> Result<MetricsFile> {
        let file = OpenOptions::new().create(true).append(true).open(&path)?;
        let len = file.metadata()?.len();
        Ok(MetricsFile {
            path,
            file,
            from: len,
            first_from: len,
            rotations: 0,
            len,
            lost: 0,
        })
    }

    /// Appends one record's line. A full disk loses records from the file (counted and said),
    /// not the run.
    fn write(&mut self, line: &str, soft: &SoftWrites, run: &str) {
        match writeln!(self.file, "{line}") {
            Ok(()) => self.len += line.len() as u64 + 1,
            Err(e) => {
                self.lost += 1;
                soft.check(
                    &self.path,
                    Err(anyhow::Error::from(e)
                        .context(format!("{} metric records not written so far", self.lost))),
                );
                return;
            }
        }
        if self.lost > 0 {
            soft.check(&self.path, Ok(()));
            say!("[sos] {run}: {} metric records could not be written to {} (the monitor counted them)", self.lost, self.path.display());
            self.lost = 0;
        }
    }

    /// The newest records stay in metrics.jsonl, the ones before in metrics.1.jsonl (replacing
    /// older ones): a long run at K = 64 writes ~1.6 MB/s.
    fn rotate(&mut self) -> Result<()> {
        let old = self.path.with_extension("1.jsonl");
        fs::rename(&self.path, &old)
            .with_context(|| format!("rotating {} to {}", self.path.display(), old.display()))?;
        self.file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .with_context(|| format!("opening {}", self.path.display()))?;
        self.from = 0;
        self.rotations += 1;
        self.len = 0;
        Ok(())
    }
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
