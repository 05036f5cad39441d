//! `sos run CONFIG`: check every node's config, then run one node set, or a training run's arms
//! and stages in turn (each a node set, `supervise`), resuming what is already trained.

use agent::RunSetup;
use std::collections::VecDeque;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use config::{Arm, Node, RunConfig, NODES};

use crate::nodeset::process::{clean_up_after, lock_run, node_binary, preflight};
use crate::nodeset::supervise::{supervise, Outcome};
use crate::runs::{self, run_dir, write_atomic};

pub fn run(
    config_path: &Path,
    name: Option<&str>,
    host: Option<&str>,
    set: &[String],
    parent_pid: Option<u32>,
) -> Result<()> {
    // A run outlives its output: a closed or full stdout or stderr costs lines, never the run.
    crate::say::keep_going();
    if let Some(parent) = parent_pid {
        // Started by `sos experiment`: its end (even kill -9) stops this run as SIGTERM does,
        // from its checkpoints. A parent already gone leaves us re-parented: stop at once.
        nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM)
            .context("asking for the parent's end")?;
        if nix::unistd::getppid().as_raw() as u32 != parent {
            bail!("the experiment that started this run (pid {parent}) is gone");
        }
    }
    // A run's files (configs, logs, replay snapshots, checkpoints, control requests) and its
    // nodes' shared memory are the owner's alone; the nodes inherit the mask.
    nix::sys::stat::umask(nix::sys::stat::Mode::from_bits_truncate(0o077));
    // Every node's config is checked before any node starts.
    let mut overrides = config::parse_overrides(set, None).map_err(anyhow::Error::msg)?;
    overrides.extend(host.map(|h| ("run.host".to_string(), format!("\"{h}\""))));
    let config = RunConfig::load(config_path, &overrides)?;
    let mut run = match name {
        Some(n) => n.to_string(),
        None => config_path
            .file_stem()
            .map(|s| s.to_string_lossy().replace('.', "_"))
            .unwrap_or_else(|| "run".into()),
    };
    messages::check_run_name(&run)?;
    let training = !config.train.arms().is_empty();
    if training && crate::training::train::arms_at_once(&config) {
        for &arm in config.train.arms() {
            messages::check_run_name(&crate::training::train::arm_run(&run, &config, arm))
                .with_context(|| format!("train.jobs = {}: each arm runs as RUN-ARM, so the run's name must be shorter", config.train.jobs))?;
        }
    }
    if let Some(host) = host {
        if training {
            bail!("--host starts one host's part of a node set; a training run's arms and stages (train.arms) do not split over hosts yet: run it on one host");
        }
        // This host's part: its own run folder and shared-memory domain, the run's id.
        run = messages::part_name(&run, host);
    } else if !config.hosts.is_empty() {
        say!(
            "[sos] {run}: the config splits the run over hosts ({}); without --host every node runs here, with no bridge",
            config.hosts.keys().cloned().collect::<Vec<_>>().join(", ")
        );
    }
    check_memory(&peak_tables(&config, &run_dir(&run))?)?;
    let needed: Vec<Node> = if training {
        NODES.to_vec()
    } else {
        config.nodes()
    };
    // (`high_learner` is the learner's binary again.)
    for &n in &needed {
        node_binary(n)?;
    }
    let dir = run_dir(&run);
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    // One launcher per run: an exclusive lock on the run folder, held until this process ends
    // (the kernel drops it even on kill -9), so two launchers started together cannot both run.
    // Holding them proves no other launcher of this run lives, whatever pid state.json names.
    let _lock = lock_run(&run, &dir)?;
    fs::create_dir_all(dir.join("logs"))
        .with_context(|| format!("creating {}", dir.join("logs").display()))?;
    crate::say::log_to(&dir.join("logs").join("launcher.log"));
    if let Ok(state) = runs::read_state(&run) {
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
    let stopped = if crate::training::train::arms_at_once(&config) {
        train_arms_at_once(&run, &config, &dir)?
    } else {
        let mut stopped = false;
        for &arm in config.train.arms() {
            if train_arm(&run, &config, arm, &dir, &dir)? {
                stopped = true;
                break;
            }
        }
        stopped
    };
    if stopped {
        say!("[sos] {run}: stopped; `sos run` again resumes from its checkpoints");
        return Ok(());
    }
    say!(
        "[sos] {run}: training done in {:.0} s; evaluating",
        started.elapsed().as_secs_f64()
    );
    // Where the wall time went: each arm's stages, and how much of them waited on a learner.
    for &arm in config.train.arms() {
        let line = crate::training::train::wall_line(&dir.join(arm.name()));
        if !line.is_empty() {
            say!("[sos] {run}: arm {arm}: {line}");
        }
    }
    crate::eval_cmd::eval(&run, None, false, &[])
}

/// Trains one arm's stages in turn, skipping those already trained: its node sets run as
/// `part` in folder `part_dir`, its checkpoints go to `<run dir>/<arm>`. True if it was stopped.
fn train_arm(
    part: &str,
    config: &RunConfig,
    arm: Arm,
    dir: &Path,
    part_dir: &Path,
) -> Result<bool> {
    for stage in crate::training::train::stages(config) {
        let arm_config = crate::training::train::stage_config(config, arm, stage, dir)?;
        let state_dir = PathBuf::from(&arm_config.run.state_dir);
        if crate::training::train::stage_done(&arm_config, stage) {
            say!(
                "[sos] {part}: arm {arm}, {} already trained ({}); skipping",
                stage.name(),
                state_dir.join(stage.learner_node()).display()
            );
            continue;
        }
        let budget = arm_config.dqn(stage.high()).budget_env_steps;
        say!(
            "[sos] {part}: arm {arm}, {} (chains {}) for {budget} env steps",
            stage.name(),
            arm_config.planner.chains.join(", ")
        );
        let checks = crate::training::checks::Checks::new(config, &arm_config, stage, &state_dir)?;
        let stage_started = Instant::now();
        let outcome = supervise(part, &arm_config, part_dir, Some(arm), checks);
        crate::training::train::add_wall_time(
            &state_dir,
            stage,
            stage_started.elapsed().as_secs_f64(),
        );
        match outcome? {
            Outcome::Finished => say!(
                "[sos] {part}: arm {arm}, {} done in {:.0} s ({})",
                stage.name(),
                stage_started.elapsed().as_secs_f64(),
                crate::training::train::wall_line(&state_dir)
            ),
            Outcome::Stopped => {
                say!("[sos] {part}: stopped during arm {arm} ({})", stage.name());
                return Ok(true);
            }
        }
    }
    Ok(false)
}

/// `train.jobs` above 1: up to that many arms train at once, each as its own run `RUN-ARM`
/// (`train::arm_run`). The training run's own state names them and has no nodes. Stopping it
/// (`sos stop --run RUN`), stopping any arm's run, or an arm's failure stops every arm, each from
/// its checkpoints. True if stopped.
fn train_arms_at_once(run: &str, config: &RunConfig, dir: &Path) -> Result<bool> {
    let arms = config.train.arms();
    let parts: Vec<String> = arms
        .iter()
        .map(|&a| crate::training::train::arm_run(run, config, a))
        .collect();
    let mut locks = Vec::new();
    for part in &parts {
        let part_dir = run_dir(part);
        fs::create_dir_all(&part_dir)
            .with_context(|| format!("creating {}", part_dir.display()))?;
        locks.push(lock_run(part, &part_dir)?);
        if let Ok(state) = runs::read_state(part) {
            clean_up_after(part, &state);
        }
    }
    let state = runs::RunState {
        run: run.to_string(),
        launcher_pid: std::process::id(),
        domain: config.env.domain.name().into(),
        task: config.env.task.clone(),
        parts: parts.clone(),
        ..Default::default()
    };
    write_atomic(
        &dir.join("state.json"),
        &serde_json::to_string_pretty(&state)?,
    )?;
    let stop_file = dir.join("control").join("stop");
    fs::create_dir_all(dir.join("control"))?;
    let _ = fs::remove_file(&stop_file);
    say!(
        "[sos] {run}: training {} arms at once, as runs {}; `sos stop --run {run}` stops them all",
        config.train.jobs.min(arms.len()),
        parts.join(", ")
    );
    let queue = Mutex::new(
        arms.iter()
            .copied()
            .zip(parts.iter().cloned())
            .collect::<VecDeque<_>>(),
    );
    let stop = AtomicBool::new(false);
    let outcomes: Vec<Result<bool>> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..config.train.jobs.min(arms.len()))
            .map(|_| {
                s.spawn(|| -> Result<bool> {
                    loop {
                        if stop.load(Ordering::SeqCst) {
                            return Ok(true);
                        }
                        let Some((arm, part)) = queue.lock().unwrap().pop_front() else {
                            return Ok(false);
                        };
                        let outcome = train_arm(&part, config, arm, dir, &run_dir(&part));
                        if !matches!(outcome, Ok(false)) {
                            stop.store(true, Ordering::SeqCst);
                            return outcome.with_context(|| format!("arm {arm} (run {part})"));
                        }
                    }
                })
            })
            .collect();
        while !workers.iter().all(|w| w.is_finished()) {
            if stop_file.exists() || !messages::running() {
                stop.store(true, Ordering::SeqCst);
            }
            if stop.load(Ordering::SeqCst) {
                // Again every tick: an arm that starts a stage after this sees it too.
                for part in &parts {
                    let control = run_dir(part).join("control");
                    if fs::create_dir_all(&control).is_ok() {
                        let _ = fs::write(control.join("stop"), b"");
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        workers
            .into_iter()
            .map(|w| {
                w.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("an arm's thread panicked")))
            })
            .collect()
    });
    let _ = fs::remove_file(&stop_file);
    for part in &parts {
        let _ = fs::remove_file(run_dir(part).join("control").join("stop"));
    }
    drop(locks);
    let mut stopped = false;
    for o in outcomes {
        stopped |= o?;
    }
    Ok(stopped)
}

/// The replay tables a run holds at once at its peak: a node set's own; in a training run, its
/// largest stage's, once for every arm trained at the same time.
fn peak_tables(config: &RunConfig, dir: &Path) -> Result<Vec<(&'static str, usize, u64)>> {
    let arms = config.train.arms();
    let Some(&arm) = arms.first() else {
        return Ok(config.replay_tables());
    };
    let mut peak = Vec::new();
    for stage in crate::training::train::stages(config) {
        let tables = crate::training::train::stage_config(config, arm, stage, dir)?.replay_tables();
        if tables.iter().map(|t| t.2).sum::<u64>()
            > peak.iter().map(|t: &(&str, usize, u64)| t.2).sum::<u64>()
        {
            peak = tables;
        }
    }
    let at_once = if crate::training::train::arms_at_once(config) {
        config.train.jobs.min(arms.len()) as u64
    } else {
        1
    };
    Ok(peak
        .into_iter()
        .map(|(key, capacity, bytes)| (key, capacity, bytes * at_once))
        .collect())
}

/// Refuses, before anything starts, replay tables larger than the memory this machine has
/// available, naming the keys that size them.
fn check_memory(tables: &[(&str, usize, u64)]) -> Result<()> {
    let need: u64 = tables.iter().map(|t| t.2).sum();
    let Some(available) = mem_available() else {
        return Ok(());
    };
    if need <= available {
        return Ok(());
    }
    let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
    let each: Vec<String> = tables
        .iter()
        .map(|(key, capacity, bytes)| format!("{key} = {capacity} needs {:.1} GiB", gib(*bytes)))
        .collect();
    bail!("the replay tables do not fit in memory: {}, and this machine has {:.1} GiB available; lower the capacity", each.join(", "), gib(available))
}

/// `MemAvailable` of /proc/meminfo, in bytes.
fn mem_available() -> Option<u64> {
    let text = fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replay_larger_than_memory_is_refused_naming_its_key() {
        let mut config = RunConfig::default();
        config.learner.enabled = true;
        config.replay.capacity = 2_000_000_000;
        let e = check_memory(&peak_tables(&config, Path::new("runs/x")).unwrap())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("replay.capacity = 2000000000 needs") && e.contains("available"),
            "{e}"
        );
        config.replay.capacity = 1_000_000;
        check_memory(&peak_tables(&config, Path::new("runs/x")).unwrap()).unwrap();
    }
}
