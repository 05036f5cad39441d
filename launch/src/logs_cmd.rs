//! `sos logs RUN [NODE]`: a run's log, live or ended: the launcher's (what `sos run` said), or one
//! node's (`runs/RUN/logs/NODE.log`); `-f` follows it until the run ends.

use std::io::{Read, Seek, SeekFrom};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use crate::cli::LogsArgs;
use crate::runs::{self, run_dir};

pub fn logs(a: &LogsArgs) -> Result<()> {
    let run = runs::resolve_any(Some(&a.run))?;
    let dir = run_dir(&run).join("logs");
    let node = a.node.as_deref().unwrap_or("launcher");
    let path = dir.join(format!("{node}.log"));
    if !path.exists() {
        let mut have: Vec<String> = std::fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                e.file_name()
                    .to_string_lossy()
                    .strip_suffix(".log")
                    .map(str::to_string)
            })
            .collect();
        have.sort();
        let state = runs::read_state(&run)?;
        if !state.parts.is_empty() {
            bail!("run '{run}' trained its arms at once, each as a run of its own with its logs: `sos logs` one of {}", state.parts.join(", "));
        }
        let near = config::nearest(node, have.iter().map(String::as_str))
            .map(|n| format!("did you mean `{n}`? "))
            .unwrap_or_default();
        bail!(
            "run '{run}' has no log of '{node}' ({near}logs: {})",
            if have.is_empty() {
                "none yet".to_string()
            } else {
                have.join(", ")
            }
        );
    }
    let mut file =
        std::fs::File::open(&path).with_context(|| format!("opening {}", path.display()))?;
    let mut text = Vec::new();
    file.read_to_end(&mut text)
        .with_context(|| format!("reading {}", path.display()))?;
    let mut start = 0;
    if let Some(n) = a.lines {
        // The last n lines (a last line without its newline counts as one).
        let body = text.strip_suffix(b"\n").unwrap_or(&text);
        start = body
            .iter()
            .enumerate()
            .rev()
            .filter(|(_, &b)| b == b'\n')
            .nth(n.saturating_sub(1))
            .map_or(0, |(i, _)| i + 1);
        if n == 0 {
            start = text.len();
        }
    }
    crate::say::print(&String::from_utf8_lossy(&text[start..]));
    if a.follow {
        follow(&run, path, file, text.len() as u64)?;
    }
    Ok(())
}

/// Prints what is appended to `path` until the run ends (its launcher gone and the file quiet
/// for a second) or Ctrl-C.
fn follow(run: &str, path: PathBuf, mut file: std::fs::File, mut at: u64) -> Result<()> {
    let mut quiet = Instant::now();
    while messages::running() {
        let len = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        if len < at {
            // Written afresh (a run started again under its name): from its start.
            file = std::fs::File::open(&path)
                .with_context(|| format!("opening {}", path.display()))?;
            at = 0;
        }
        if len > at {
            file.seek(SeekFrom::Start(at))?;
            let mut more = Vec::new();
            file.read_to_end(&mut more)?;
            // Whole lines only; a line being written waits for its end.
            let whole = more.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
            crate::say::print(&String::from_utf8_lossy(&more[..whole]));
            at += whole as u64;
            quiet = Instant::now();
        } else if runs::launcher_of(run).is_none() && quiet.elapsed() > Duration::from_secs(1) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok(())
}
