//! The replay node's only iceoryx2 code.

use std::time::{Duration, Instant};

use agent::replay::{RateLimiter, ReplayConfig};
use anyhow::{Context, Result};
use config::RunConfig;
use messages::{send, ActiveSample, Bus, Metric, ReplayStatus, METRIC_REPLAY, NODE_REPLAY};

use crate::{snapshot_path, ReplayServer};


pub fn run(run: &str, config: &RunConfig) -> Result<()> {
    let rc = &config.replay;
    let l = &config.learner;
    let limiter = RateLimiter { samples_per_insert: l.batch as f64 / l.replay_frequency as f64, min_size: rc.min_size, tolerance: rc.tolerance_inserts as f64 * l.batch as f64 / l.replay_frequency as f64 };
    let mut server = ReplayServer::new(ReplayConfig { capacity: rc.capacity, alpha: rc.alpha, eps: rc.eps }, limiter, config.run.seed);
    let snap_path = snapshot_path(&config.state_dir(run));
    if snap_path.exists() {
        let bytes = std::fs::read(&snap_path).with_context(|| format!("reading {}", snap_path.display()))?;
        server.restore(&bytes).with_context(|| format!("restoring {}", snap_path.display()))?;
        eprintln!("sos-replay: restored {} transitions ({} inserts, {} samples) from {}", server.table.len(), server.table.inserts, server.table.samples, snap_path.display());
    }
    let bus = Bus::open(run, "replay").context("opening the bus")?;
    let transitions = bus.transition_subscriber()?;
    let sampling = bus.sample_server()?;
    let status_pub = bus.replay_status_publisher()?;
    let metric_pub = bus.metric_publisher()?;
    let listener = bus.wake_listener("replay")?;
    let wake_learner = bus.wake_notifier("learner")?;
    let wake_executor = bus.wake_notifier("executor")?;
    let mut pending: Option<ActiveSample> = None;
    let mut batch = Vec::with_capacity(messages::MAX_BATCH);
    let (mut foreign, mut last_accepting) = (0u64, None);
    let mut last_status = Instant::now() - Duration::from_secs(1);
    let mut last_snapshot = Instant::now();
    let mut last_stats = (Instant::now(), server.table.inserts, server.table.samples);
    let (mut held, mut polls) = (0u64, 0u64);
    // Ticks whose transitions never arrived (the executor sends one sample per tick).
    let (mut last_tick, mut missed_ticks, mut last_sender) = (None::<u64>, 0u64, 0u32);
    while bus.alive() {
        messages::wait(&listener, config.spin(), Duration::from_millis(50));
        while let Some(s) = transitions.receive()? {
            if s.user_header().run_id != bus.run_id {
                foreign += 1;
                continue;
            }
            let tick = s.user_header().tick;
            if let Some(last) = last_tick {
                if tick > last + 1 && s.user_header().sender_pid == last_sender {
                    missed_ticks += tick - last - 1;
                    eprintln!("sos-replay: transitions of ticks {}..{tick} never arrived", last + 1);
                }
            }
            last_tick = Some(tick);
            last_sender = s.user_header().sender_pid;
            for t in s.payload() {
                server.insert(t);
            }
        }
        while let Some(req) = sampling.receive()? {
            if req.payload().run_id != bus.run_id {
                foreign += 1;
                continue;
            }
            server.apply_updates(req.payload());
            // The newest request wins: an older one's client has given up on it.
            pending = Some(req);
        }
        if let Some(req) = pending.take() {
            if !req.is_connected() {
                // The learner went away (restart); its successor sends a new request.
            } else if server.try_sample(req.payload(), &mut batch) {
                let mut resp = req.loan_slice_uninit(batch.len()).map_err(|e| anyhow::anyhow!("loaning a batch: {e:?}"))?;
                *resp.user_header_mut() = bus.header(server.table.inserts, 0);
                let resp = resp.write_from_slice(&batch);
                resp.send().map_err(|e| anyhow::anyhow!("sending a batch: {e:?}"))?;
                let _ = wake_learner.notify();
            } else {
                pending = Some(req);
            }
        }
        let accepting = server.accepting();
        polls += 1;
        if !accepting {
            held += 1;
        }
        if last_accepting != Some(accepting) || last_status.elapsed() >= Duration::from_millis(200) {
            send(&status_pub, bus.header(server.table.inserts, 0), &[status(&server, accepting)])?;
            if accepting {
                let _ = wake_executor.notify();
            }
            last_accepting = Some(accepting);
            last_status = Instant::now();
        }
        if config.replay.snapshot_every_s > 0.0 && last_snapshot.elapsed().as_secs_f64() >= config.replay.snapshot_every_s {
            // Hold the actors while writing, so that no transition arrives faster than it is
            // taken in (they resume on the next status).
            send(&status_pub, bus.header(server.table.inserts, 0), &[status(&server, false)])?;
            write_snapshot(&server, &snap_path)?;
            last_snapshot = Instant::now();
            last_accepting = None;
        }
        let (t0, i0, s0) = last_stats;
        if t0.elapsed() >= Duration::from_secs(1) {
            let dt = t0.elapsed().as_secs_f64();
            let mut m = Metric::node_counters(NODE_REPLAY, server.table.inserts, [server.table.inserts, server.stale_updates, missed_ticks, foreign]);
            send(&metric_pub, bus.header(m.tick, 0), &[m])?;
            m.kind = METRIC_REPLAY;
            m.counters = [server.table.inserts, server.table.samples, server.table.len() as u64, server.over_inserts];
            m.values = [((server.table.inserts - i0) as f64 / dt) as f32, ((server.table.samples - s0) as f64 / dt) as f32, held as f32 / polls.max(1) as f32, 0.0];
            send(&metric_pub, bus.header(m.tick, 0), &[m])?;
            last_stats = (Instant::now(), server.table.inserts, server.table.samples);
            (held, polls) = (0, 0);
        }
    }
    if config.replay.snapshot_every_s > 0.0 {
        write_snapshot(&server, &snap_path)?;
    }
    Ok(())
}

fn status(server: &ReplayServer, accepting: bool) -> ReplayStatus {
    let t = &server.table;
    ReplayStatus { inserts: t.inserts, samples: t.samples, size: t.len() as u64, unix_ms: messages::unix_ms(), accepting: accepting as u8, _pad: [0; 7] }
}

fn write_snapshot(server: &ReplayServer, path: &std::path::Path) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    agent::snapshot::write_atomic(path, &server.snapshot()).with_context(|| format!("writing {}", path.display()))
}
