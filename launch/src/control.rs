//! `sos stop`, `sos ps` and `sos swap`: talk to a running launcher through its run folder.

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use config::{parse_overrides, RunConfig};

use crate::runs::{self, pid_alive, run_dir, write_atomic};
use crate::swap::{SwapReply, SwapRequest};

pub fn stop(run: Option<&str>) -> Result<()> {
    let run = runs::resolve_run(run)?;
    let state = runs::live_state(&run)?;
    let control = run_dir(&run).join("control");
    std::fs::create_dir_all(&control)?;
    std::fs::write(control.join("stop"), b"")?;
    let deadline = Instant::now() + Duration::from_secs(30);
    while pid_alive(state.launcher_pid) {
        if Instant::now() > deadline {
            bail!("run '{run}' did not stop within 30 s (launcher pid {})", state.launcher_pid);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    println!("stopped run {run}");
    Ok(())
}

pub fn ps(run: Option<&str>, json: bool) -> Result<()> {
    let run = runs::resolve_run(run)?;
    let state = runs::live_state(&run)?;
    if json {
        println!("{}", serde_json::to_string(&state.nodes)?);
    } else {
        println!("run {run} (launcher pid {})", state.launcher_pid);
        let print_nodes = |indent: &str, nodes: &[runs::NodeEntry]| {
            for n in nodes {
                println!("{indent}{:<9} pid {:<8} {:<5} restarts {}", n.name, n.pid, if n.alive { "alive" } else { "dead" }, n.restarts);
            }
        };
        print_nodes("  ", &state.nodes);
        // Arms trained at once (`train.jobs`): each arm's node set is a run of its own.
        for part in &state.parts {
            match runs::live_state(part) {
                Ok(p) => {
                    println!("  run {part} (arm {}):", p.arm.as_deref().unwrap_or("?"));
                    print_nodes("    ", &p.nodes);
                }
                Err(_) => println!("  run {part}: not running (its arm is done, or waits for a free job)"),
            }
        }
        // A run split over hosts: the nodes and links the launcher hears of (its status file).
        let status: serde_json::Value = std::fs::read(run_dir(&run).join("status.json")).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default();
        for n in status["remote_nodes"].as_array().into_iter().flatten() {
            println!("  {:<9} pid {:<8} on another host (heard {:.0} s ago)", n["name"].as_str().unwrap_or("?"), n["pid"], n["silent_s"].as_f64().unwrap_or(0.0));
        }
        for b in status["bridges"].as_array().into_iter().flatten() {
            let up = if b["link_up"].as_bool() == Some(true) { "up" } else { "DOWN" };
            let spooled = b["spooled"].as_u64().unwrap_or(0);
            let held = if spooled > 0 { format!(", holding {spooled} frames until the link is back") } else { String::new() };
            println!("  link of bridge pid {}: {up}, {} sent, {} received, {} missing, {} outages{held}", b["pid"], b["sent"], b["received"], b["gaps"], b["outages"]);
        }
    }
    Ok(())
}

pub fn swap(node: config::Node, run: Option<&str>, set: &[String], config_file: Option<&std::path::Path>) -> Result<()> {
    let run = runs::resolve_run(run)?;
    let state = runs::live_state(&run)?;
    state.has_own_nodes()?;
    if !state.nodes.iter().any(|n| n.name == node.name()) {
        let names: Vec<&str> = state.nodes.iter().map(|n| n.name.as_str()).collect();
        bail!("run '{run}' has no node named '{node}' (nodes: {})", names.join(", "));
    }
    let overrides = parse_overrides(set, Some(node.section())).map_err(anyhow::Error::msg)?;
    let dir = run_dir(&run);
    let current = dir.join("nodes").join(format!("{node}.toml"));
    let base = config_file.unwrap_or(&current);
    let config = RunConfig::load(base, &overrides)?;
    let old = RunConfig::load(&current, &[])?;
    if config.env != old.env {
        bail!("a swap keeps the [env] section of the running set; change only [{}] settings", node.section());
    }
    let id = format!("{}-{}", std::process::id(), messages::unix_ms());
    let req = dir.join("control").join(format!("swap-{id}.req"));
    write_atomic(&req, &serde_json::to_string(&SwapRequest { node: node.name().into(), config: config.to_toml() })?)?;
    let done = req.with_extension("done");
    let deadline = Instant::now() + Duration::from_secs(30);
    while !done.exists() {
        if Instant::now() > deadline {
            let _ = std::fs::remove_file(&req);
            bail!("the launcher of run '{run}' did not answer the swap within 30 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let reply: SwapReply = serde_json::from_str(&std::fs::read_to_string(&done)?).context("reading the swap reply")?;
    let _ = std::fs::remove_file(&done);
    if !reply.ok {
        bail!("{}", reply.message);
    }
    println!("{}", reply.message);
    Ok(())
}
