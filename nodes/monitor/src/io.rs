//! The attach loop: subscribe to the run's metrics first (nothing published from then on is
//! missed), read what the run's metrics file already holds, then follow the bus, printing a
//! snapshot every second (or one, with `--once`). The node table comes from the launcher's
//! `state.json`, with every pid checked now.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use messages::{Bus, Sub};

use runfolder::aggregate::{Aggregator, Snapshot};
use runfolder::{record, runs};

/// How often the subscriber is drained: the metrics stream buffers 256 samples per subscriber.
const POLL: Duration = Duration::from_millis(20);
const REFRESH: Duration = Duration::from_secs(1);

/// Writes to stdout; false when it is closed (a pipe whose reader left), where nothing more is
/// worth writing. Never panics, as `print!` does on a closed pipe.
fn show(text: &str) -> bool {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Ok(()) => true,
        Err(e) => e.kind() != std::io::ErrorKind::BrokenPipe,
    }
}

/// Watches `run`; a training run whose arms train at once (`train.jobs`) is watched through its
/// arms' runs, one view after the other at each refresh (one JSON line each with `--json`).
pub fn run(run: &str, once: bool, json: bool) -> Result<()> {
    let (state, live) = runs::any_state(run)?;
    if !live {
        return ended(&state, json);
    }
    let grouped = !state.parts.is_empty();
    let names = if grouped {
        state.parts.clone()
    } else {
        vec![run.to_string()]
    };
    // A part that is not running (an arm still queued behind `train.jobs`, or done) is tried
    // again at each refresh; a plain run must be there from the start.
    let mut watches: Vec<(String, Option<Watch>)> = Vec::new();
    for name in &names {
        let w = match Watch::attach(name) {
            Ok(w) => Some(w),
            Err(e) if grouped => {
                let _ = writeln!(std::io::stderr(), "[monitor] {name}: {e:#}");
                None
            }
            Err(e) => return Err(e),
        };
        watches.push((name.clone(), w));
    }
    let mut next_print = Instant::now();
    loop {
        for (_, w) in &mut watches {
            if let Some(w) = w {
                drain(&w.metrics, &mut w.agg)?;
            }
        }
        if Instant::now() >= next_print {
            next_print += REFRESH;
            if grouped && !once && runs::live_state(run).is_err() {
                show(&format!("run {run} has ended\n"));
                return Ok(());
            }
            for (name, slot) in &mut watches {
                if slot.is_none() {
                    *slot = Watch::attach(name).ok();
                }
                let Some(w) = slot else {
                    if !json && !show(&format!("run {name}: not running\n\n")) {
                        return Ok(());
                    }
                    continue;
                };
                let state = match runs::live_state(name) {
                    Ok(s) => s,
                    Err(_) if !once && !grouped => {
                        show(&format!("run {name} has ended\n"));
                        return Ok(());
                    }
                    Err(_) if grouped => {
                        *slot = None;
                        continue;
                    }
                    Err(e) => return Err(e),
                };
                // What the launcher dropped before this monitor attached, or while it was attached.
                w.agg.bad_records = w.agg.bad_records.max(state.metrics_dropped);
                let mut snap = w.agg.snapshot(name, state.nodes, state.last_change_ms);
                snap.arm = state.arm;
                let text = if json {
                    format!("{}\n", serde_json::to_string(&snap)?)
                } else {
                    view(&snap)
                };
                if !show(&text) {
                    // The reader left (`sos monitor | head`): detach.
                    return Ok(());
                }
            }
            if once {
                return Ok(());
            }
        }
        // Returns early on SIGINT / SIGTERM: detach cleanly.
        std::thread::sleep(POLL);
        if !messages::running() {
            return Ok(());
        }
    }
}

/// A run that has ended, from its files: what its metrics files hold, its nodes as its launcher
/// left them (the arms' runs of a training run whose arms trained at once, one after the other).
fn ended(state: &runs::RunState, json: bool) -> Result<()> {
    let states = if state.parts.is_empty() {
        vec![state.clone()]
    } else {
        state
            .parts
            .iter()
            .filter_map(|p| runs::any_state(p).ok().map(|(s, _)| s))
            .collect()
    };
    for s in states {
        let domain = sim::Domain::parse(&s.domain)
            .with_context(|| format!("run '{}': its state.json names no domain", s.run))?;
        let mut agg = Aggregator::new(&s.task, domain);
        read_metrics_files(&s, &mut agg)?;
        let mut snap = agg.snapshot(&s.run, s.nodes.clone(), s.last_change_ms);
        (
            snap.arm,
            snap.running,
            snap.env_steps_per_s,
            snap.remote_nodes,
        ) = (s.arm.clone(), false, 0.0, Vec::new());
        let text = if json {
            format!("{}\n", serde_json::to_string(&snap)?)
        } else {
            format!("run {} has ended; from its files:\n{}", s.run, view(&snap))
        };
        if !show(&text) {
            break;
        }
    }
    Ok(())
}

/// One node set being watched: its bus, its metrics stream, and what it has seen so far.
struct Watch {
    // Kept open for the subscription's lifetime.
    _bus: Bus,
    metrics: Sub<messages::Metric>,
    agg: Aggregator,
}

impl Watch {
    /// Subscribes to the run's metrics first (nothing published from then on is missed), then
    /// reads what its metrics file already holds.
    fn attach(run: &str) -> Result<Watch> {
        let state = runs::live_state(run)?;
        state.has_own_nodes()?;
        let domain = sim::Domain::parse(&state.domain).with_context(|| {
            format!("run '{run}': its state.json names no domain (was it started by an older sos?)")
        })?;
        let bus = Bus::open(run, &format!("monitor-{}", std::process::id()))
            .with_context(|| format!("attaching to run '{run}'"))?;
        let metrics = bus
            .metric_subscriber()
            .context("subscribing to the run's metrics")?;
        let mut agg = Aggregator::new(&state.task, domain);
        read_metrics_files(&state, &mut agg)?;
        Ok(Watch {
            _bus: bus,
            metrics,
            agg,
        })
    }
}

fn drain(metrics: &Sub<messages::Metric>, agg: &mut Aggregator) -> Result<()> {
    while let Some(sample) = metrics.receive().context("receiving metrics")? {
        let now = messages::unix_ms();
        for m in sample.payload() {
            let _ = agg.add_metric(m, now);
        }
    }
    Ok(())
}

/// How much of the run's metrics file a monitor reads when it attaches, from the end.
const TAIL_BYTES: u64 = 16 << 20;

/// Every complete line this launcher wrote to the metrics files, oldest first: after a rotation
/// its older records are in `metrics.1.jsonl` (from `metrics_from_rotated` after the first
/// rotation; after the second, that file's start is not this launcher's first record, and the
/// history is partial). At most the newest [`TAIL_BYTES`] of them are read.
fn read_metrics_files(state: &runs::RunState, agg: &mut Aggregator) -> Result<()> {
    if state.metrics_path.is_empty() {
        return Ok(());
    }
    let current = std::path::PathBuf::from(&state.metrics_path);
    let mut files = Vec::new();
    if state.metrics_rotations > 0 {
        files.push((
            current.with_extension("1.jsonl"),
            state.metrics_from_rotated,
        ));
        agg.partial_history |= state.metrics_rotations > 1;
    }
    files.push((current, state.metrics_from));
    let mut budget = TAIL_BYTES;
    let mut texts = Vec::new();
    for (path, from) in files.iter().rev() {
        let (text, cut) = read_metrics_file(path, *from, budget)?;
        budget = budget.saturating_sub(text.len() as u64);
        agg.partial_history |= cut;
        texts.push(text);
        if cut || budget == 0 {
            agg.partial_history = true;
            break;
        }
    }
    for text in texts.iter().rev() {
        for line in text.split(|&b| b == b'\n') {
            if let Some((m, at)) = std::str::from_utf8(line).ok().and_then(record::from_json) {
                agg.add(&m, at);
            }
        }
    }
    Ok(())
}

/// The complete lines of one metrics file from byte `from`, at most its newest `budget` bytes
/// (a line still being written is waited for briefly, then left to the bus), and whether the
/// budget cut lines off. A file that is not there (between a rotation's rename and the new
/// file) reads as empty.
fn read_metrics_file(path: &std::path::Path, from: u64, budget: u64) -> Result<(Vec<u8>, bool)> {
    let mut file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok((Vec::new(), false)),
        Err(e) => {
            return Err(e).with_context(|| format!("opening the run's metrics {}", path.display()))
        }
    };
    let len = file.metadata()?.len();
    let start = from.max(len.saturating_sub(budget));
    file.seek(SeekFrom::Start(start))?;
    let mut text = Vec::new();
    file.read_to_end(&mut text)
        .with_context(|| format!("reading {}", path.display()))?;
    let cut = start > from;
    if cut {
        // Begin at the first whole line.
        let at = text
            .iter()
            .position(|&b| b == b'\n')
            .map_or(text.len(), |i| i + 1);
        text.drain(..at);
    }
    for _ in 0..10 {
        if text.is_empty() || text.ends_with(b"\n") {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
        file.read_to_end(&mut text)?;
    }
    Ok((text, cut))
}

/// The live text view.
pub fn view(s: &Snapshot) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "run {}  task {}  tick {}  env steps {} ({:.0}/s)  episodes {}",
        s.run, s.task, s.tick, s.env_steps, s.env_steps_per_s, s.episodes
    );
    for n in &s.nodes {
        let life = match (n.alive, n.silent_s) {
            (false, _) => "DEAD ".to_string(),
            (true, Some(s)) => format!("SILENT {s:.0} s (stopped or hung)"),
            (true, None) => "alive".to_string(),
        };
        let _ = writeln!(
            out,
            "  {:<9} pid {:<8} {life}  restarts {}",
            n.name, n.pid, n.restarts
        );
    }
    for n in &s.remote_nodes {
        let _ = writeln!(
            out,
            "  {:<9} pid {:<8} on another host, heard {:.0} s ago",
            n.name, n.pid, n.silent_s
        );
    }
    for b in &s.bridges {
        let _ = writeln!(
            out,
            "  link (bridge pid {}): {}, {} outages; {} messages sent, {} received; {} missing, {} duplicates, {} late",
            b.pid,
            if b.link_up { "up" } else { "DOWN" },
            b.outages,
            b.sent,
            b.received,
            b.gaps,
            b.duplicates,
            b.reorders
        );
        if b.spooled > 0 {
            let _ = writeln!(
                out,
                "    holding {} frames until the link is back",
                b.spooled
            );
        }
    }
    let w = &s.window;
    let _ = writeln!(
        out,
        "  window (last {} episodes since the newest swap/restart): success {:.1}%  return {:.3}",
        w.episodes,
        100.0 * w.success_rate,
        w.return_mean
    );
    for (order, st) in &s.by_order {
        let _ = writeln!(
            out,
            "    order {order:<4} {} episodes  success {:.1}%  return {:.3}",
            st.episodes,
            100.0 * st.success_rate,
            st.return_mean
        );
    }
    if s.by_task.len() > 1 {
        for (task, st) in &s.by_task {
            let _ = writeln!(
                out,
                "    task {task:<10} {} episodes  success {:.1}%  return {:.3}",
                st.episodes,
                100.0 * st.success_rate,
                st.return_mean
            );
        }
    }
    if s.tick_p50_us > 0 {
        let _ = writeln!(
            out,
            "  tick round trip: p50 {} µs, p99 {} µs",
            s.tick_p50_us, s.tick_p99_us
        );
    }
    for (node, d) in &s.dropped {
        if d.stale + d.invalid + d.foreign > 0 {
            let _ = writeln!(
                out,
                "  {node} dropped: {} stale, {} invalid, {} from another run",
                d.stale, d.invalid, d.foreign
            );
        }
    }
    if let Some(arm) = &s.arm {
        let _ = writeln!(out, "  training arm {arm}");
    }
    if let Some(l) = &s.learner {
        let _ = writeln!(
            out,
            "  learner: {} updates ({:.0}/s), policy v{}, td loss {:.5}, mean Q {:.3}, sample age {:.0} inserts",
            l.updates, l.updates_per_s, l.policy_version, l.td_loss, l.mean_q, l.sample_age
        );
    }
    if let Some(l) = &s.high_learner {
        let _ = writeln!(
            out,
            "  high-level learner: {} updates ({:.0}/s) over {} env steps, policy v{}, td loss {:.5}, mean Q {:.3}",
            l.updates, l.updates_per_s, l.env_steps, l.policy_version, l.td_loss, l.mean_q
        );
        let _ = writeln!(
            out,
            "  high-level return over the window: {:.3} (success {:.2}, {} episodes)",
            s.window.return_mean, s.window.success_rate, s.window.episodes
        );
    }
    if let Some(r) = &s.replay {
        let _ = writeln!(
            out,
            "  replay: {} transitions, {:.0} inserts/s, {:.0} samples/s, actors held {:.0}% of the time",
            r.size,
            r.inserts_per_s,
            r.samples_per_s,
            100.0 * s.actors_held.unwrap_or(r.actor_blocked)
        );
        if r.high_size > 0 {
            let _ = writeln!(
                out,
                "  replay, high-level table: {} transitions",
                r.high_size
            );
        }
    }
    out.push('\n');
    out
}
