//! The replay node: the prioritized experience replay server (DESIGN.md "replay").
//!
//! Subscribes to `transition` (executor) and inserts every one into the skills table; serves the
//! learner's `sample` requests (request/response): each request first applies the priorities of
//! the previous batch, then waits until the samples-per-insert rate limiter allows a batch;
//! publishes `replay_status` so the actors stop while sampling lags behind; snapshots the table
//! to disk every few seconds and on shutdown, and restores the newest snapshot at start.

pub mod io;

use std::path::{Path, PathBuf};

use agent::replay::{RateLimiter, ReplayConfig, Sampled, Table};
use messages::{SampleRequest, SampledTransition, Transition};
use sim::Rng;

/// Table ids carried by requests: skills now; a high-level table joins later.
pub const TABLE_SKILLS: u8 = 0;

pub struct ReplayServer {
    pub table: Table<Transition>,
    pub limiter: RateLimiter,
    rng: Rng,
    sampled: Vec<Sampled>,
    /// Priority updates dropped because their item had been evicted.
    pub stale_updates: u64,
    /// Inserts that arrived while the limiter asked actors to wait (actors stop within a tick).
    pub over_inserts: u64,
}

impl ReplayServer {
    pub fn new(config: ReplayConfig, limiter: RateLimiter, seed: u64) -> Self {
        ReplayServer { table: Table::new(config), limiter, rng: Rng::derived(seed, 0x4E9), sampled: Vec::new(), stale_updates: 0, over_inserts: 0 }
    }

    pub fn insert(&mut self, t: &Transition) {
        if !self.accepting() {
            self.over_inserts += 1;
        }
        self.table.insert(*t);
    }

    /// Whether actors may go on (the limiter allows the next insert).
    pub fn accepting(&self) -> bool {
        self.limiter.can_insert(self.table.inserts, self.table.samples)
    }

    pub fn apply_updates(&mut self, req: &SampleRequest) {
        for u in req.updates.iter().take((req.n_updates as usize).min(req.updates.len())) {
            if !self.table.update(u.slot as usize, u.key, u.td_abs as f64) {
                self.stale_updates += 1;
            }
        }
    }

    /// A batch for `req` if the limiter allows it now.
    pub fn try_sample(&mut self, req: &SampleRequest, out: &mut Vec<SampledTransition>) -> bool {
        let n = (req.batch as usize).clamp(1, messages::MAX_BATCH);
        if self.table.is_empty() || !self.limiter.can_sample(self.table.inserts, self.table.samples, n as u64) {
            return false;
        }
        self.table.sample(n, req.beta as f64, &mut self.rng, &mut self.sampled);
        out.clear();
        out.extend(self.sampled.iter().map(|s| SampledTransition { key: s.key, slot: s.slot as u32, weight: s.weight, transition: *self.table.item(s.slot) }));
        true
    }

    pub fn snapshot(&self) -> Vec<u8> {
        self.table.snapshot(|t, out| t.encode(out))
    }

    /// Replaces the table with a snapshot's; a damaged or foreign file is an error, never
    /// half-loaded.
    pub fn restore(&mut self, bytes: &[u8]) -> Result<(), agent::snapshot::SnapshotError> {
        let t = Table::restore(bytes, Transition::decode)?;
        if t.config.capacity != self.table.config.capacity {
            return Err(agent::snapshot::SnapshotError::Decode(format!("snapshot capacity {} differs from replay.capacity {}", t.config.capacity, self.table.config.capacity)));
        }
        self.table = t;
        Ok(())
    }
}

pub fn snapshot_path(state_dir: &Path) -> PathBuf {
    state_dir.join("replay").join("skills.snapshot")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transition(i: u64) -> Transition {
        Transition { episode: i, policy_version: 0, step: 1, action: (i % 7) as u8, chain: [0; 4], chain_len: 1, terminated: 0, truncated: 0, obs_len: 4, _pad: [0; 2], reward: 0.0, skill_rewards: [0.0; 6], s: [1; 256], s_next: [2; 256] }
    }

    fn request(batch: u32) -> SampleRequest {
        SampleRequest { run_id: 0, seq: 0, batch, n_updates: 0, beta: 0.4, table: 0, _pad: [0; 3], updates: [Default::default(); messages::MAX_BATCH] }
    }

    #[test]
    fn serves_batches_at_the_configured_ratio_and_restores_snapshots() {
        let limiter = RateLimiter { samples_per_insert: 8.0, min_size: 10, tolerance: 32.0 };
        let mut r = ReplayServer::new(ReplayConfig { capacity: 100, alpha: 0.5, eps: 1e-6 }, limiter, 1);
        let mut out = Vec::new();
        for i in 0..10 {
            assert!(!r.try_sample(&request(32), &mut out), "nothing before min_size");
            r.insert(&transition(i));
        }
        assert!(r.try_sample(&request(32), &mut out) && out.len() == 32);
        assert!(!r.try_sample(&request(32), &mut out), "one batch of 32 is owed 4 inserts first");
        let mut req = request(32);
        req.n_updates = 1;
        req.updates[0] = messages::PriorityUpdate { key: out[0].key, slot: out[0].slot, td_abs: 5.0 };
        r.apply_updates(&req);
        let bytes = r.snapshot();
        let mut back = ReplayServer::new(ReplayConfig { capacity: 100, alpha: 0.5, eps: 1e-6 }, limiter, 2);
        back.restore(&bytes).unwrap();
        assert_eq!((back.table.len(), back.table.inserts, back.table.samples), (10, 10, 32));
        let slot = out[0].slot as usize;
        assert_eq!(back.table.priority(slot), r.table.priority(slot));
        assert_eq!(back.table.item(slot).episode, r.table.item(slot).episode);
        assert!(back.restore(&bytes[..bytes.len() / 2]).is_err(), "a truncated snapshot is refused");
    }
}
