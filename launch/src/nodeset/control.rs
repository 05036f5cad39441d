//! `sos stop`, `sos ps` and `sos swap`: talk to a running launcher through its run folder.

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use config::{parse_overrides, RunConfig};

use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

use crate::nodeset::swap::{SwapReply, SwapRequest};
use crate::runs::{self, run_dir, write_atomic};

/// How long `sos stop` waits for the launcher to stop its run before it stops it itself.
const STOP_WAIT: Duration = Duration::from_secs(30);

/// Asks the launcher to stop (the run folder's stop file) and waits while it holds the run's
/// lock. A launcher stopped by SIGSTOP is continued first; one that still holds the lock after
/// [`STOP_WAIT`] is killed, and so are the nodes proven its own, and the run's shared memory goes.
pub fn stop(run: Option<&str>) -> Result<()> {
    let run = runs::resolve_run(run)?;
    let state = runs::live_state(&run)?;
    let launcher = state.launcher_pid;
    let control = run_dir(&run).join("control");
    std::fs::create_dir_all(&control)?;
    std::fs::write(control.join("stop"), b"")?;
    if process_stopped(launcher) {
        say!("[sos] {run}: launcher pid {launcher} is stopped (SIGSTOP); continuing it so that it can stop the run");
        let _ = kill(Pid::from_raw(launcher as i32), Signal::SIGCONT);
    }
    let deadline = Instant::now() + STOP_WAIT;
    while runs::launcher_of(&run).is_some() {
        if Instant::now() > deadline {
            return force_stop(&run, launcher);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    out!("stopped run {run}");
    Ok(())
}

/// A launcher that did not stop its run in time: killed (it holds the run's lock, so it is that
/// run's), then the nodes its launch started, each proven before it is signalled.
fn force_stop(run: &str, launcher: u32) -> Result<()> {
    say!("[sos] {run}: launcher pid {launcher} did not stop the run within {} s; killing it and its nodes", STOP_WAIT.as_secs());
    let state = runs::read_state(run)?;
    if runs::launcher_of(run) == Some(launcher) {
        let _ = kill(Pid::from_raw(launcher as i32), Signal::SIGKILL);
    }
    let deadline = Instant::now() + Duration::from_secs(5);
    while runs::launcher_of(run).is_some() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    if let Some(other) = runs::launcher_of(run) {
        bail!("run '{run}' is held by launcher pid {other}, which did not die");
    }
    let stragglers: Vec<u32> = state
        .nodes
        .iter()
        .map(|n| n.pid)
        .filter(|&p| state.owns(p))
        .collect();
    for &p in &stragglers {
        let _ = kill(Pid::from_raw(p as i32), Signal::SIGTERM);
    }
    let deadline = Instant::now() + Duration::from_secs(5);
    while stragglers.iter().any(|&p| state.owns(p)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    for &p in stragglers.iter().filter(|&&p| state.owns(p)) {
        let _ = kill(Pid::from_raw(p as i32), Signal::SIGKILL);
    }
    crate::nodeset::process::remove_domain_files(run);
    out!("stopped run {run} (its launcher, pid {launcher}, was killed)");
    Ok(())
}

/// Whether `pid` is stopped by a signal (state T in /proc).
fn process_stopped(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        s.rsplit(')')
            .next()
            .is_some_and(|rest| rest.trim_start().starts_with('T'))
    })
}

/// `sos ps`: with `--run`, that run, live or ended; without, every live run.
pub fn ps(run: Option<&str>, json: bool) -> Result<()> {
    let runs = match run {
        Some(r) => vec![runs::resolve_any(Some(r))?],
        None => runs::live_runs(),
    };
    if runs.is_empty() {
        let ended = runs::all_runs(true);
        if json {
            out!("[]");
        } else if ended.is_empty() {
            out!("no run is running (start one with `sos run CONFIG`)");
        } else {
            out!(
                "no run is running; ended runs in runs/: {} (`sos ps --run NAME` shows one)",
                ended.join(", ")
            );
        }
        return Ok(());
    }
    if json {
        // One run: its nodes, as before; several: one object per run.
        if run.is_some() || runs.len() == 1 {
            out!(
                "{}",
                serde_json::to_string(&runs::any_state(&runs[0])?.0.nodes)?
            );
        } else {
            let all: Vec<serde_json::Value> = runs
                .iter()
                .map(|r| runs::any_state(r).map(|(s, live)| serde_json::json!({"run": r, "running": live, "launcher_pid": s.launcher_pid, "nodes": s.nodes})))
                .collect::<Result<_>>()?;
            out!("{}", serde_json::to_string(&all)?);
        }
        return Ok(());
    }
    for (i, run) in runs.iter().enumerate() {
        if i > 0 {
            out!();
        }
        show_run(run)?;
    }
    Ok(())
}

/// One run's block of `sos ps`.
fn show_run(run: &str) -> Result<()> {
    let (state, live) = runs::any_state(run)?;
    if live {
        out!("run {run} (launcher pid {})", state.launcher_pid);
    } else {
        out!(
            "run {run}: not running (ended; its nodes as its launcher, pid {}, left them)",
            state.launcher_pid
        );
    }
    let print_nodes = |indent: &str, nodes: &[runs::NodeEntry]| {
        for n in nodes {
            let life = if n.alive {
                "alive"
            } else if live {
                "dead"
            } else {
                "ended"
            };
            out!(
                "{indent}{:<9} pid {:<8} {:<5} restarts {}",
                n.name,
                n.pid,
                life,
                n.restarts
            );
        }
    };
    print_nodes("  ", &state.nodes);
    // Arms trained at once (`train.jobs`): each arm's node set is a run of its own.
    for part in &state.parts {
        match runs::any_state(part) {
            Ok((p, true)) => {
                out!("  run {part} (arm {}):", p.arm.as_deref().unwrap_or("?"));
                print_nodes("    ", &p.nodes);
            }
            Ok((p, false)) => out!("  run {part} (arm {}): not running (its arm is done, stopped, or waits for a free job)", p.arm.as_deref().unwrap_or("?")),
            Err(_) => out!("  run {part}: not started yet"),
        }
    }
    if !live {
        return Ok(());
    }
    // A run split over hosts: the nodes and links the launcher hears of (its status file).
    let status: serde_json::Value = std::fs::read(run_dir(run).join("status.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    for n in status["remote_nodes"].as_array().into_iter().flatten() {
        out!(
            "  {:<9} pid {:<8} on another host (heard {:.0} s ago)",
            n["name"].as_str().unwrap_or("?"),
            n["pid"],
            n["silent_s"].as_f64().unwrap_or(0.0)
        );
    }
    for b in status["bridges"].as_array().into_iter().flatten() {
        let up = if b["link_up"].as_bool() == Some(true) {
            "up"
        } else {
            "DOWN"
        };
        let spooled = b["spooled"].as_u64().unwrap_or(0);
        let held = if spooled > 0 {
            format!(", holding {spooled} frames until the link is back")
        } else {
            String::new()
        };
        out!(
            "  link of bridge pid {}: {up}, {} sent, {} received, {} missing, {} outages{held}",
            b["pid"],
            b["sent"],
            b["received"],
            b["gaps"],
            b["outages"]
        );
    }
    Ok(())
}

pub fn swap(
    node: config::Node,
    run: Option<&str>,
    set: &[String],
    config_file: Option<&std::path::Path>,
) -> Result<()> {
    let run = runs::resolve_run(run)?;
    let state = runs::live_state(&run)?;
    state.has_own_nodes()?;
    if !state.nodes.iter().any(|n| n.name == node.name()) {
        let names: Vec<&str> = state.nodes.iter().map(|n| n.name.as_str()).collect();
        bail!(
            "run '{run}' has no node named '{node}' (nodes: {})",
            names.join(", ")
        );
    }
    let overrides = parse_overrides(set, Some(node.section())).map_err(anyhow::Error::msg)?;
    let dir = run_dir(&run);
    let current = dir.join("nodes").join(format!("{node}.toml"));
    let base = config_file.unwrap_or(&current);
    let config = RunConfig::load(base, &overrides)?;
    let old = RunConfig::load(&current, &[])?;
    if config.env != old.env {
        if node == config::Node::Env {
            bail!("a swap keeps the running set's [env] section, which every node of the set was started with: `swap env` restarts the env with it unchanged; to change [env], stop the run and start it with the new settings");
        }
        bail!(
            "a swap keeps the [env] section of the running set; change only [{}] settings",
            node.section()
        );
    }
    let id = format!("{}-{}", std::process::id(), messages::unix_ms());
    let req = dir.join("control").join(format!("swap-{id}.req"));
    write_atomic(
        &req,
        &serde_json::to_string(&SwapRequest {
            node: node.name().into(),
            config: config.to_toml(),
        })?,
    )?;
    let done = req.with_extension("done");
    let deadline = Instant::now() + Duration::from_secs(30);
    while !done.exists() {
        if runs::launcher_of(&run).is_none() {
            let _ = std::fs::remove_file(&req);
            bail!("run '{run}' stopped before its launcher answered the swap");
        }
        if Instant::now() > deadline {
            let _ = std::fs::remove_file(&req);
            bail!("the launcher of run '{run}' did not answer the swap within 30 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let reply: SwapReply =
        serde_json::from_str(&std::fs::read_to_string(&done)?).context("reading the swap reply")?;
    let _ = std::fs::remove_file(&done);
    if !reply.ok {
        bail!("{}", reply.message);
    }
    out!("{}", reply.message);
    Ok(())
}
