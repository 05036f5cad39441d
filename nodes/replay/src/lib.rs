//! The replay node: the prioritized experience replay server (docs/architecture.md).
//!
//! Subscribes to `transition` and inserts every one into the table it names: the skills' table
//! (the executor's transitions) or the high-level table (the planner's decisions, for the
//! high-level learner). Each table has its own capacity and samples-per-insert rate limiter.
//! Serves the learner's `sample` requests (request/response) from the table a request names:
//! each request first applies the priorities of the previous batch, then waits until that
//! table's limiter allows a batch; each table has its own pending request, so the skills'
//! learner and the high-level learner are served side by side. Publishes `replay_status` (its
//! `accepting` holds while every table that has a learner takes inserts; the executor obeys it)
//! so the actors stop while sampling lags behind; snapshots every table to disk
//! every few seconds and on shutdown, and restores the newest snapshots at start.

pub mod io;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use config::Lockstep;
use messages::{SampleRequest, SampledTransition, Transition, TABLE_NAMES, TABLE_SKILLS};
use replay::{RateLimiter, ReplayConfig, Sampled, Table};
use sim::Rng;

/// One table and the limiter that paces it.
pub struct Slot {
    pub table: Table<Transition>,
    pub limiter: RateLimiter,
    /// Inserts that arrived while the limiter asked actors to wait (actors stop within a tick).
    pub over_inserts: u64,
    /// The deterministic mode's hold on this table (`run.deterministic`), or None.
    pub gate: Option<Gate>,
}

/// Transitions a table queues in the deterministic mode before it asks actors to wait: far more
/// than the lockstep lets in flight (a few publish steps of updates).
pub const QUEUE_BOUND: usize = 1 << 16;

/// In the deterministic mode a table takes its transitions in the order they were sent and
/// stops taking them while a batch is due and not drawn: each batch is drawn from the table as
/// it stands after exactly the env steps its update is due at ([`Lockstep`]).
pub struct Gate {
    pub lockstep: Lockstep,
    /// Items per batch: `samples / batch` is the update the next batch serves.
    pub batch: u64,
    /// Transitions received and not yet taken in.
    pub queue: VecDeque<Transition>,
}

impl Slot {
    /// The update the table's next batch serves, in the deterministic mode.
    fn next_update(&self, gate: &Gate) -> u64 {
        self.table.samples / gate.batch.max(1)
    }

    /// Deterministic mode: whether the batch of the next update is due (and so inserts wait).
    pub fn batch_due(&self) -> bool {
        self.gate
            .as_ref()
            .is_some_and(|g| g.lockstep.updates_due(self.table.env_steps) > self.next_update(g))
    }

    /// Whether the limiter allows the next insert (limiters count env steps).
    pub fn accepting(&self) -> bool {
        self.limiter
            .can_insert(self.table.env_steps, self.table.samples)
    }
}

/// What this run's transitions look like: a transition from elsewhere (a damaged or foreign
/// sender) whose lengths, indices or values fall outside it is dropped and counted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    pub obs_len: usize,
    pub skills: usize,
    /// The high level's actions (0: no high-level table in use).
    pub high_actions: usize,
}

impl Shape {
    pub fn fits(&self, t: &Transition) -> bool {
        let len = t.chain_len as usize;
        let actions = if t.table == messages::TABLE_HIGH {
            self.high_actions
        } else {
            sim::NUM_ACTIONS
        };
        t.obs_len as usize == self.obs_len
            && (1..=t.chain.len()).contains(&len)
            && t.chain[..len].iter().all(|&g| (g as usize) < self.skills)
            && (t.action as usize) < actions
            && t.terminated <= 1
            && t.truncated <= 1
            && t.reward.is_finite()
            && t.skill_rewards.iter().all(|r| r.is_finite())
    }
}

pub struct ReplayServer {
    /// Indexed by table id (`messages::TABLE_*`).
    pub tables: Vec<Slot>,
    rng: Rng,
    sampled: Vec<Sampled>,
    /// Priority updates dropped because their item had been evicted.
    pub stale_updates: u64,
    /// Transitions and requests naming a table this server does not have (dropped).
    pub unknown_table: u64,
    /// What a well-formed transition looks like (None: not checked).
    pub shape: Option<Shape>,
    /// Malformed transitions and priority updates (dropped): counted with `unknown_table` as the
    /// node's `invalid`.
    pub malformed: u64,
    /// Rounds in which the sample service refused to lend more requests (a flooding client).
    pub refused_requests: u64,
    /// Per table: whether a learner samples it (only those tables hold the actors back).
    pub active: Vec<bool>,
    /// The share of each skills' batch drawn from the transitions where a skill succeeded
    /// (`replay.success_share`), and the reward a success passes (`executor.rho`).
    pub success_share: f64,
    pub rho: f32,
    seed: u64,
}

impl ReplayServer {
    /// One table per (config, limiter), in table-id order.
    pub fn new(tables: &[(ReplayConfig, RateLimiter)], seed: u64) -> Self {
        let tables: Vec<Slot> = tables
            .iter()
            .map(|&(config, limiter)| Slot {
                table: Table::new(config),
                limiter,
                over_inserts: 0,
                gate: None,
            })
            .collect();
        let active = vec![true; tables.len()];
        ReplayServer {
            tables,
            rng: Rng::derived(seed, 0x4E9),
            sampled: Vec::new(),
            stale_updates: 0,
            unknown_table: 0,
            shape: None,
            malformed: 0,
            refused_requests: 0,
            active,
            success_share: 0.0,
            rho: 0.5,
            seed,
        }
    }

    /// The deterministic mode: each table with a learner takes its transitions in lockstep with
    /// that learner's updates (`gates[table]`: its schedule and batch size).
    pub fn with_lockstep(mut self, gates: &[Option<(Lockstep, u64)>]) -> Self {
        for (slot, gate) in self.tables.iter_mut().zip(gates) {
            slot.gate = gate.map(|(lockstep, batch)| Gate {
                lockstep,
                batch,
                queue: VecDeque::new(),
            });
        }
        self
    }

    /// Batches of the skills' table draw `share` of their items from its skill successes, those
    /// transitions whose skill rewards pass `rho` (marked as they arrive, and again on restore).
    pub fn with_success_share(mut self, share: f64, rho: f32) -> Self {
        self.success_share = share;
        self.rho = rho;
        self
    }

    /// Whether `t` is a skill success, for the skills' table's stratum.
    fn success(&self, t: &Transition) -> bool {
        self.success_share > 0.0
            && t.table == TABLE_SKILLS
            && t.skill_rewards.iter().any(|&r| r > self.rho)
    }

    /// Marks which tables a learner samples (the default: every table).
    pub fn with_active(mut self, active: &[bool]) -> Self {
        for (a, &b) in self.active.iter_mut().zip(active) {
            *a = b;
        }
        self
    }

    /// The skills' table, whose limiter the executor obeys.
    pub fn skills(&self) -> &Slot {
        &self.tables[TABLE_SKILLS as usize]
    }

    /// Everything dropped as malformed.
    pub fn invalid(&self) -> u64 {
        self.unknown_table + self.malformed
    }

    pub fn insert(&mut self, t: &Transition) {
        let Some(slot) = self.tables.get_mut(t.table as usize) else {
            self.unknown_table += 1;
            return;
        };
        if self.shape.is_some_and(|s| !s.fits(t)) {
            // The learner would index with it, or train on NaN: it never enters a table.
            self.malformed += 1;
            return;
        }
        if let Some(gate) = slot.gate.as_mut() {
            gate.queue.push_back(*t);
            self.take_queued(t.table as usize);
            return;
        }
        if !slot.accepting() {
            slot.over_inserts += 1;
        }
        self.put(t);
    }

    fn put(&mut self, t: &Transition) {
        // A high-level transition spans the k env steps of its chain.
        let span = if t.table == messages::TABLE_HIGH {
            t.steps.max(1) as u64
        } else {
            1
        };
        let success = self.success(t);
        self.tables[t.table as usize]
            .table
            .insert_marked(*t, span, success);
    }

    /// Deterministic mode: takes in a table's queued transitions up to the next due batch.
    fn take_queued(&mut self, table: usize) {
        while !self.tables[table].batch_due() {
            let Some(t) = self.tables[table]
                .gate
                .as_mut()
                .and_then(|g| g.queue.pop_front())
            else {
                break;
            };
            self.put(&t);
        }
    }

    /// Whether actors may go on: every table a learner samples allows the next insert. In the
    /// deterministic mode the weights they wait for pace them and the tables queue; an actor
    /// that left the lockstep (a restart) obeys this, and the queue's bound holds it.
    pub fn accepting(&self) -> bool {
        self.tables.iter().zip(&self.active).all(|(slot, &active)| {
            !active
                || match &slot.gate {
                    Some(g) => g.queue.len() < QUEUE_BOUND,
                    None => slot.accepting(),
                }
        })
    }

    pub fn apply_updates(&mut self, req: &SampleRequest) {
        let Some(slot) = self.tables.get_mut(req.table as usize) else {
            return;
        };
        for u in req
            .updates
            .iter()
            .take((req.n_updates as usize).min(req.updates.len()))
        {
            if !(u.td_abs >= 0.0 && u.td_abs.is_finite()) {
                self.malformed += 1;
            } else if !slot.table.update(u.slot as usize, u.key, u.td_abs as f64) {
                self.stale_updates += 1;
            }
        }
    }

    /// Whether a request names a table of this server (one that does not is dropped, counted).
    pub fn knows(&mut self, req: &SampleRequest) -> bool {
        let known = (req.table as usize) < self.tables.len();
        if !known {
            self.unknown_table += 1;
        }
        known
    }

    /// A batch for `req` if its table's limiter allows it now.
    pub fn try_sample(&mut self, req: &SampleRequest, out: &mut Vec<SampledTransition>) -> bool {
        let n = (req.batch as usize).clamp(1, messages::MAX_BATCH);
        let table = req.table as usize;
        let Some(slot) = self.tables.get_mut(table) else {
            return false;
        };
        let mut seeded;
        let rng = match &slot.gate {
            Some(gate) => {
                if slot.table.is_empty() || !slot.batch_due() {
                    return false;
                }
                // Each update's draw has its own stream: the same batch whatever was drawn
                // from the other tables in between.
                let update = slot.next_update(gate);
                seeded = Rng::derived(self.seed ^ (0x5A3F_0000 + table as u64), update);
                &mut seeded
            }
            None => {
                if slot.table.is_empty()
                    || !slot
                        .limiter
                        .can_sample(slot.table.env_steps, slot.table.samples, n as u64)
                {
                    return false;
                }
                &mut self.rng
            }
        };
        // Only the skills table holds marked items (`success`), and with none marked this is `sample`.
        slot.table.sample_mixed(
            n,
            self.success_share,
            req.beta as f64,
            rng,
            &mut self.sampled,
        );
        out.clear();
        out.extend(self.sampled.iter().map(|s| SampledTransition {
            key: s.key,
            slot: s.slot as u32,
            weight: s.weight,
            transition: *slot.table.item(s.slot),
        }));
        if slot.gate.is_some() {
            self.take_queued(table);
        }
        true
    }

    pub fn snapshot(&self, table: usize) -> Vec<u8> {
        self.tables[table].table.snapshot(|t, out| t.encode(out))
    }

    /// Replaces a table with a snapshot's; a damaged or foreign file is an error, never
    /// half-loaded.
    pub fn restore(
        &mut self,
        table: usize,
        bytes: &[u8],
    ) -> Result<(), replay::snapshot::SnapshotError> {
        let mut t = Table::restore(bytes, Transition::decode)?;
        let slot = &mut self.tables[table];
        if t.config.capacity != slot.table.config.capacity {
            return Err(replay::snapshot::SnapshotError::Decode(format!(
                "snapshot capacity {} differs from the configured {}",
                t.config.capacity, slot.table.config.capacity
            )));
        }
        // Snapshot bytes do not carry the table id: it is the file's.
        for i in 0..t.len() {
            t.item_mut(i).table = table as u8;
        }
        t.mark_where(|x| self.success(x));
        self.tables[table].table = t;
        Ok(())
    }
}

/// `<state dir>/replay/<table>.snapshot`.
pub fn snapshot_path(state_dir: &Path, table: usize) -> PathBuf {
    state_dir
        .join("replay")
        .join(format!("{}.snapshot", TABLE_NAMES[table]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transition(i: u64) -> Transition {
        Transition {
            episode: i,
            policy_version: 0,
            step: 1,
            action: (i % 7) as u8,
            chain: [0; 4],
            chain_len: 1,
            terminated: 0,
            truncated: 0,
            obs_len: 4,
            table: messages::TABLE_SKILLS,
            steps: 1,
            reward: 0.0,
            skill_rewards: [0.0; 6],
            s: [1; 256],
            s_next: [2; 256],
        }
    }

    fn request(batch: u32) -> SampleRequest {
        SampleRequest {
            run_id: 0,
            seq: 0,
            batch,
            n_updates: 0,
            beta: 0.4,
            table: 0,
            _pad: [0; 3],
            updates: [Default::default(); messages::MAX_BATCH],
        }
    }

    #[test]
    fn serves_batches_at_the_configured_ratio_and_restores_snapshots() {
        let limiter = RateLimiter {
            samples_per_insert: 8.0,
            min_size: 10,
            tolerance: 32.0,
        };
        let tables = [(
            ReplayConfig {
                capacity: 100,
                alpha: 0.5,
                eps: 1e-6,
            },
            limiter,
        )];
        let mut r = ReplayServer::new(&tables, 1);
        let mut out = Vec::new();
        for i in 0..10 {
            assert!(
                !r.try_sample(&request(32), &mut out),
                "nothing before min_size"
            );
            r.insert(&transition(i));
        }
        assert!(r.try_sample(&request(32), &mut out) && out.len() == 32);
        assert!(
            !r.try_sample(&request(32), &mut out),
            "one batch of 32 is owed 4 inserts first"
        );
        let mut req = request(32);
        req.n_updates = 1;
        req.updates[0] = messages::PriorityUpdate {
            key: out[0].key,
            slot: out[0].slot,
            td_abs: 5.0,
        };
        r.apply_updates(&req);
        let bytes = r.snapshot(0);
        let mut back = ReplayServer::new(&tables, 2);
        back.restore(0, &bytes).unwrap();
        let (t, b) = (&r.skills().table, &back.skills().table);
        assert_eq!((b.len(), b.inserts, b.samples), (10, 10, 32));
        let slot = out[0].slot as usize;
        assert_eq!(b.priority(slot), t.priority(slot));
        assert_eq!(b.item(slot).episode, t.item(slot).episode);
        assert!(
            back.restore(0, &bytes[..bytes.len() / 2]).is_err(),
            "a truncated snapshot is refused"
        );
    }

    #[test]
    fn skill_successes_reach_every_batch_at_their_share_and_after_a_restore() {
        let limiter = RateLimiter {
            samples_per_insert: 100.0,
            min_size: 10,
            tolerance: 1e9,
        };
        let tables = [(
            ReplayConfig {
                capacity: 1000,
                alpha: 0.5,
                eps: 1e-6,
            },
            limiter,
        )];
        let mut r = ReplayServer::new(&tables, 1).with_success_share(0.25, 0.5);
        for i in 0..200 {
            let mut t = transition(i);
            // One success in 50; a distance bonus (0.025) is no success.
            t.skill_rewards[3] = if i % 50 == 7 { 1.0 } else { 0.025 };
            r.insert(&t);
        }
        let mut out = Vec::new();
        let success = |o: &[SampledTransition]| {
            o.iter()
                .filter(|s| s.transition.skill_rewards[3] > 0.5)
                .count()
        };
        assert!(r.try_sample(&request(32), &mut out));
        assert!(
            success(&out) >= 8,
            "8 of 32 from the 4 successes, besides any by priority: {}",
            success(&out)
        );
        let bytes = r.snapshot(0);
        let mut back = ReplayServer::new(&tables, 2).with_success_share(0.25, 0.5);
        back.restore(0, &bytes).unwrap();
        assert!(back.try_sample(&request(32), &mut out));
        assert!(
            success(&out) >= 8,
            "the restored table finds its successes again"
        );
        // Without the share, successes come by priority alone: about 2 % of a batch here.
        let mut plain = ReplayServer::new(&tables, 3);
        plain.restore(0, &bytes).unwrap();
        let mut n = 0;
        for _ in 0..20 {
            assert!(plain.try_sample(&request(32), &mut out));
            n += success(&out);
        }
        assert!(
            n < 8 * 20 / 2,
            "{n} successes in 20 batches of 32 by priority"
        );
    }

    #[test]
    fn each_table_takes_its_own_transitions_and_keeps_its_own_pace() {
        let config = ReplayConfig {
            capacity: 100,
            alpha: 0.5,
            eps: 1e-6,
        };
        let skills = RateLimiter {
            samples_per_insert: 8.0,
            min_size: 10,
            tolerance: 32.0,
        };
        let high = RateLimiter {
            samples_per_insert: 1.0,
            min_size: 2,
            tolerance: 4.0,
        };
        let mut r = ReplayServer::new(&[(config, skills), (config, high)], 1);
        for i in 0..10 {
            r.insert(&transition(i));
        }
        for i in 100..103 {
            let mut t = transition(i);
            t.table = messages::TABLE_HIGH;
            r.insert(&t);
        }
        let mut bad = transition(999);
        bad.table = 7;
        r.insert(&bad);
        assert_eq!(
            (
                r.tables[0].table.len(),
                r.tables[1].table.len(),
                r.unknown_table
            ),
            (10, 3, 1)
        );
        let mut out = Vec::new();
        let mut req = request(4);
        req.table = messages::TABLE_HIGH;
        assert!(r.try_sample(&req, &mut out));
        assert!(
            out.iter().all(|s| s.transition.episode >= 100),
            "a high-level batch holds only high-level transitions"
        );
        assert_eq!(
            (r.tables[0].table.samples, r.tables[1].table.samples),
            (0, 4)
        );
        assert!(
            !r.try_sample(&req, &mut out),
            "the high table's limiter: 4 samples for 3 inserts past min_size 2 is its limit"
        );
        assert!(
            r.try_sample(&request(32), &mut out),
            "the skills table is paced on its own"
        );
        req.table = 9;
        assert!(!r.knows(&req) && r.unknown_table == 2);
        let bytes = r.snapshot(1);
        let mut back = ReplayServer::new(&[(config, skills), (config, high)], 2);
        back.restore(1, &bytes).unwrap();
        assert!(
            back.tables[1].table.len() == 3
                && back.tables[1].table.item(0).table == messages::TABLE_HIGH
        );
    }
}
