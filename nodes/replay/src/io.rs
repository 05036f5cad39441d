//! The replay node's only iceoryx2 code.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use config::RunConfig;
use messages::{
    send, ActiveSample, Bus, NodeDetail, NodeRecord, Record, ReplayRecord, ReplayStatus,
};
use replay::{RateLimiter, ReplayConfig};

use crate::{snapshot_path, ReplayServer};

pub fn run(run: &str, config: &RunConfig) -> Result<()> {
    let rc = &config.replay;
    let (l, h) = (&config.learner, &config.high);
    // Samples per env step: batch / replay frequency, for either level.
    let limiter = |batch: usize, frequency: u64, min_size: u64| {
        let per_step = batch as f64 / frequency as f64;
        RateLimiter {
            samples_per_insert: per_step,
            min_size,
            tolerance: rc.tolerance_inserts as f64 * per_step,
        }
    };
    // A table without a learner stays empty: no memory committed, no snapshot read or written
    // (the high-level stage of a training run shares its arm's folder with the skills' table).
    let active = [l.enabled, h.enabled];
    let capacity = |c: usize, on: bool| if on { c } else { 1 };
    let tables = [
        (
            ReplayConfig {
                capacity: capacity(rc.capacity, active[0]),
                alpha: rc.alpha,
                eps: rc.eps,
            },
            limiter(l.batch, l.replay_frequency, rc.min_size),
        ),
        (
            ReplayConfig {
                capacity: capacity(h.capacity, active[1]),
                alpha: rc.alpha,
                eps: rc.eps,
            },
            limiter(h.batch, h.replay_frequency, h.min_size),
        ),
    ];
    let mut server = ReplayServer::new(&tables, config.run.seed)
        .with_active(&active)
        .with_success_share(rc.success_share, config.executor.rho as f32);
    if config.run.deterministic {
        let gate = |on: bool, high: bool, batch: usize| {
            on.then(|| (config::Lockstep::of(config, high), batch as u64))
        };
        server = server.with_lockstep(&[
            gate(active[0], false, l.batch),
            gate(active[1], true, h.batch),
        ]);
    }
    let env = config.env.env_config().map_err(anyhow::Error::msg)?;
    let high_actions = if config.planner.kind == config::PlannerKind::Dqn {
        config
            .chain_set(&config.planner.chains)
            .map_err(anyhow::Error::msg)?
            .len()
    } else {
        0
    };
    server.shape = Some(crate::Shape {
        obs_len: env.obs_len(),
        skills: env.domain().num_skills(),
        high_actions,
    });
    let state_dir = config.state_dir(run);
    for table in 0..server.tables.len() {
        let path = snapshot_path(&state_dir, table);
        if server.active[table] && path.exists() {
            let bytes =
                std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
            server
                .restore(table, &bytes)
                .with_context(|| format!("restoring {}", path.display()))?;
            let t = &server.tables[table].table;
            tracing::info!(
                "restored {} transitions ({} inserts, {} samples) from {}",
                t.len(),
                t.inserts,
                t.samples,
                path.display()
            );
        }
    }
    let bus = Bus::open(run, "replay").context("opening the bus")?;
    let transitions = bus.transition_subscriber()?;
    let sampling = bus.sample_server()?;
    let status_pub = bus.replay_status_publisher()?;
    let metric_pub = bus.metric_publisher()?;
    let listener = bus.wake_listener("replay")?;
    // Indexed by table: who waits for its batches.
    let wake_learners = [
        bus.wake_notifier("learner")?,
        bus.wake_notifier("high_learner")?,
    ];
    let wake_executor = bus.wake_notifier("executor")?;
    let mut pending: Vec<Option<ActiveSample>> = (0..server.tables.len()).map(|_| None).collect();
    let mut batch = Vec::with_capacity(messages::MAX_BATCH);
    let (mut foreign, mut last_accepting) = (0u64, None);
    let mut last_status = Instant::now() - Duration::from_secs(1);
    let (mut last_snapshot, mut snapshot_failing) = (Instant::now(), false);
    let mut beats = nodekit::Heartbeat::new();
    let mut last_stats = (server.skills().table.inserts, server.skills().table.samples);
    let (mut held, mut polls) = (0u64, 0u64);
    // Ticks whose transitions never arrived: each sender (the executor; the dqn planner) sends
    // one sample per tick it acts on.
    let (mut last_ticks, mut missed_ticks, mut received_ticks, mut duplicate_ticks) = (
        std::collections::HashMap::<u64, u64>::new(),
        0u64,
        0u64,
        0u64,
    );
    while bus.alive() {
        messages::wait(&listener, config.spin(), Duration::from_millis(50));
        while let Some(s) = transitions.receive()? {
            if s.user_header().run_id != bus.run_id {
                foreign += 1;
                continue;
            }
            // (Across hosts a sender is its host part and pid: pids repeat between hosts.)
            let (tick, sender) = (s.user_header().tick, s.user_header().sender());
            if let Some(&last) = last_ticks.get(&sender) {
                if tick == last {
                    // The same tick again (a sender's sample repeated): inserted once only.
                    duplicate_ticks += 1;
                    continue;
                }
                if tick > last + 1 {
                    missed_ticks += tick - last - 1;
                    let (origin, pid) = (sender >> 32, sender as u32);
                    tracing::warn!("transitions of ticks {}..{tick} from pid {pid} (host part {origin:#x}) never arrived", last + 1);
                }
            }
            if last_ticks.len() > 64 {
                // Senders come and go with restarts and swaps: forget the old ones.
                last_ticks.clear();
            }
            last_ticks.insert(sender, tick);
            received_ticks += 1;
            for t in s.payload() {
                server.insert(t);
            }
        }
        loop {
            let req = match sampling.receive() {
                Ok(Some(req)) => req,
                Ok(None) => break,
                Err(e) => {
                    // More requests in flight than the service lends out (a client flooding it):
                    // the rest wait for the next round; counted with the malformed.
                    if server.refused_requests == 0 {
                        tracing::warn!("sample requests refused for now ({e:?}): a client sends more than the service holds");
                    }
                    server.refused_requests += 1;
                    server.malformed += 1;
                    break;
                }
            };
            if req.payload().run_id != bus.run_id {
                foreign += 1;
                continue;
            }
            if !server.knows(req.payload()) {
                tracing::warn!(
                    "a request for table {}, which this server does not have, was dropped",
                    req.payload().table
                );
                continue;
            }
            server.apply_updates(req.payload());
            // The newest request of a table wins: an older one's client has given up on it.
            let table = req.payload().table as usize;
            pending[table] = Some(req);
        }
        for (table, slot) in pending.iter_mut().enumerate() {
            let Some(req) = slot.take() else { continue };
            if !req.is_connected() {
                // The learner went away (restart); its successor sends a new request.
            } else if server.try_sample(req.payload(), &mut batch) {
                let mut resp = req
                    .loan_slice_uninit(batch.len())
                    .map_err(|e| anyhow::anyhow!("loaning a batch: {e:?}"))?;
                // tick: the env steps the table has taken in (what budgets count); policy
                // version: its inserts (what sample ages count).
                let t = &server.tables[table].table;
                *resp.user_header_mut() = bus.header(t.env_steps, t.inserts);
                let resp = resp.write_from_slice(&batch);
                resp.send()
                    .map_err(|e| anyhow::anyhow!("sending a batch: {e:?}"))?;
                let _ = wake_learners[table.min(wake_learners.len() - 1)].notify();
            } else {
                *slot = Some(req);
            }
        }
        let accepting = server.accepting();
        polls += 1;
        if !accepting {
            held += 1;
        }
        if last_accepting != Some(accepting) || last_status.elapsed() >= Duration::from_millis(200)
        {
            send(
                &status_pub,
                bus.header(server.skills().table.inserts, 0),
                &[status(&server, accepting)],
            )?;
            if accepting {
                let _ = wake_executor.notify();
            }
            last_accepting = Some(accepting);
            last_status = Instant::now();
        }
        if config.replay.snapshot_every_s > 0.0
            && last_snapshot.elapsed().as_secs_f64() >= config.replay.snapshot_every_s
        {
            // Hold the actors while writing, so that no transition arrives faster than it is
            // taken in (they resume on the next status).
            send(
                &status_pub,
                bus.header(server.skills().table.inserts, 0),
                &[status(&server, false)],
            )?;
            snapshot_failing = write_snapshots(&server, &state_dir, snapshot_failing);
            last_snapshot = Instant::now();
            last_accepting = None;
        }
        if let Some(dt) = beats.due() {
            let (i0, s0) = last_stats;
            let s = server.skills();
            let beat = Record::Node(NodeRecord {
                pid: std::process::id(),
                tick: s.table.inserts,
                ticks: s.table.inserts,
                stale: server.stale_updates + duplicate_ticks,
                invalid: server.invalid(),
                foreign,
                detail: NodeDetail::Replay {
                    missed_ticks,
                    received_ticks,
                },
            });
            let figures = Record::Replay(ReplayRecord {
                pid: std::process::id(),
                inserts: s.table.inserts,
                samples: s.table.samples,
                size: s.table.len() as u64,
                over_inserts: s.over_inserts,
                inserts_per_s: ((s.table.inserts - i0) as f64 / dt) as f32,
                samples_per_s: ((s.table.samples - s0) as f64 / dt) as f32,
                actor_blocked: held as f32 / polls.max(1) as f32,
                high_size: server.tables[messages::TABLE_HIGH as usize].table.len() as u64,
            });
            send(
                &metric_pub,
                bus.header(s.table.inserts, 0),
                &[beat.encode(), figures.encode()],
            )?;
            last_stats = (s.table.inserts, s.table.samples);
            (held, polls) = (0, 0);
        }
    }
    if config.replay.snapshot_every_s > 0.0
        && write_snapshots(&server, &state_dir, snapshot_failing)
    {
        anyhow::bail!("the final replay snapshot could not be written to {} (is the disk full?); the previous snapshot is kept", state_dir.display());
    }
    Ok(())
}

fn status(server: &ReplayServer, accepting: bool) -> ReplayStatus {
    let t = &server.skills().table;
    let high_env_steps = server.tables[messages::TABLE_HIGH as usize].table.env_steps;
    ReplayStatus {
        inserts: t.inserts,
        samples: t.samples,
        size: t.len() as u64,
        unix_ms: messages::unix_ms(),
        high_env_steps,
        accepting: accepting as u8,
        _pad: [0; 7],
    }
}

/// Every table that holds something, each to its own file. A snapshot that cannot be written
/// (a full disk) keeps the previous one whole and is tried again at the next interval, while the
/// table goes on taking and serving transitions: said once per run of failures. Returns whether
/// a write failed.
fn write_snapshots(server: &ReplayServer, state_dir: &std::path::Path, was_failing: bool) -> bool {
    let mut failed = false;
    for (table, slot) in server.tables.iter().enumerate() {
        if slot.table.is_empty() || !server.active[table] {
            continue;
        }
        let path = snapshot_path(state_dir, table);
        let written = path
            .parent()
            .map_or(Ok(()), std::fs::create_dir_all)
            .and_then(|()| replay::snapshot::write_atomic(&path, &server.snapshot(table)));
        if let Err(e) = written {
            if !was_failing {
                tracing::warn!("cannot write the replay snapshot {}: {e}; the previous one is kept, the next try is in replay.snapshot_every_s", path.display());
            }
            failed = true;
        }
    }
    if was_failing && !failed {
        tracing::info!("replay snapshots written again");
    }
    failed
}
