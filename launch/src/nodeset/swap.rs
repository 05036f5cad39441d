//! Live swaps: `sos swap NODE --set …` leaves a request in the run's `control/` folder; the
//! launcher checks the new config, stops the old process and starts the new one.

use std::fs;
use std::path::Path;
use std::time::Duration;

use config::RunConfig;
use serde::{Deserialize, Serialize};

use crate::nodeset::process::{preflight, spawn, terminate, Managed};
use crate::runs::write_atomic;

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

pub(crate) fn serve_swap(
    run: &str,
    req_path: &Path,
    nodes: &mut [Managed],
    dir: &Path,
    grace: Duration,
) -> SwapReply {
    let fail = |message: String| SwapReply {
        ok: false,
        message,
        old_pid: 0,
        new_pid: 0,
    };
    let req: SwapRequest = match fs::read_to_string(req_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
    {
        Some(r) => r,
        None => return fail("unreadable swap request".into()),
    };
    let Some(m) = nodes.iter_mut().find(|m| m.name == req.node) else {
        return fail(format!(
            "run '{run}' has no node named '{}' (it runs {})",
            req.node,
            nodes.iter().map(|m| m.name).collect::<Vec<_>>().join(", ")
        ));
    };
    match RunConfig::parse(&req.config, &format!("swap of {}", req.node), &[]) {
        Err(e) => return fail(e.to_string()),
        // A node that could not start with this config keeps the old one running.
        Ok(c) => {
            if let Err(e) = preflight(m.node, &c) {
                return fail(format!("{e:#}; {} (pid {}) keeps running", m.name, m.pid));
            }
            // The swapped config's restart policy governs the new process.
            m.policy = c.restart_policy(m.node);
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
    SwapReply {
        ok: true,
        message: format!("swapped {} (pid {old_pid} → {})", m.name, m.pid),
        old_pid,
        new_pid: m.pid,
    }
}
