//! Prioritized experience replay (Schaul et al. 2015): a table of fixed capacity with FIFO
//! eviction, priorities p = (|δ| + ε)^α in a sum tree (proportional sampling, stratified) and a
//! min tree (the largest importance weight), importance weights w = (N·P(i))^−β / max w; and the
//! samples-per-insert rate limiter (Reverb's SampleToInsertRatio) that blocks whichever side runs
//! ahead, so a run performs the configured number of updates per env step on any machine.
//! [`snapshot`]: the checksummed framing of its state files (the learner's checkpoints use it
//! too).
//!
//! The replay node and the in-process trainers use it; it needs no network, so the replay
//! node does not link candle.

pub mod snapshot;

use serde::{Deserialize, Serialize};
use sim::Rng;

use snapshot::SnapshotError;

/// Asks for a value's cache line ahead of its use.
#[inline(always)]
#[allow(unsafe_code)]
pub fn prefetch<T>(value: &T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is a hint that reads nothing; the pointer comes from a live reference
    // and SSE is part of the x86_64 baseline.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
            value as *const T as *const i8,
        )
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = value;
}

/// Children per node of the priority trees: eight f64 are one cache line, so a descent or an
/// update touches one line per level (7 levels for a million slots, against 20 for a binary tree).
const FANOUT: usize = 8;

/// The FANOUT values under one parent, aligned to a cache line.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
struct Node([f64; FANOUT]);

/// A sum or min tree of fan-out 8, stored level by level (`levels[0]` the slots, the last level
/// the root), each level a run of whole nodes padded with the neutral element.
#[derive(Clone, Debug)]
struct Tree {
    levels: Vec<Vec<Node>>,
    min: bool,
}

impl Tree {
    fn new(capacity: usize, min: bool) -> Tree {
        let neutral = Node([if min { f64::INFINITY } else { 0.0 }; FANOUT]);
        let mut levels = Vec::new();
        let mut n = capacity.max(1);
        loop {
            n = n.div_ceil(FANOUT);
            levels.push(vec![neutral; n]);
            if n == 1 {
                break;
            }
        }
        Tree { levels, min }
    }

    fn combine(&self, node: &Node) -> f64 {
        if self.min {
            node.0.iter().copied().fold(f64::INFINITY, f64::min)
        } else {
            node.0.iter().sum()
        }
    }

    fn set(&mut self, slot: usize, value: f64) {
        let mut i = slot;
        self.levels[0][i / FANOUT].0[i % FANOUT] = value;
        for l in 1..self.levels.len() {
            let v = self.combine(&self.levels[l - 1][i / FANOUT]);
            i /= FANOUT;
            // Nothing above changes when this node does not (a minimum often stays put).
            let cell = &mut self.levels[l][i / FANOUT].0[i % FANOUT];
            if *cell == v {
                break;
            }
            *cell = v;
        }
    }

    fn get(&self, slot: usize) -> f64 {
        self.levels[0][slot / FANOUT].0[slot % FANOUT]
    }

    fn root(&self) -> f64 {
        self.combine(&self.levels[self.levels.len() - 1][0])
    }

    /// For each mass, the slot whose prefix-sum interval holds it (sum tree only). All descents
    /// advance one level at a time, so the cache misses of different masses overlap.
    fn find_many(&self, masses: &mut [f64], slots: &mut [usize]) {
        slots.fill(0);
        let depth = self.levels.len();
        for l in (0..depth).rev() {
            let level = &self.levels[l];
            let below_level = if l > 0 {
                Some(&self.levels[l - 1])
            } else {
                None
            };
            for (mass, node) in masses.iter_mut().zip(slots.iter_mut()) {
                let c = &level[*node].0;
                // Prefix sums in a shallow tree of additions, then branch-free: the child is the
                // number of inclusive prefix sums ≤ mass (a child of zero mass is never chosen
                // unless the mass overshoots the whole node).
                let (s01, s23, s45) = (c[0] + c[1], c[2] + c[3], c[4] + c[5]);
                let s03 = s01 + s23;
                let s05 = s03 + s45;
                let prefix = [0.0, c[0], s01, s01 + c[2], s03, s03 + c[4], s05, s05 + c[6]];
                let m = *mass;
                let child = prefix[1..]
                    .iter()
                    .map(|&p| (m >= p) as usize)
                    .sum::<usize>();
                let below = prefix[child];
                *mass -= below;
                *node = *node * FANOUT + child;
                // The next level reads this node a whole pass later: ask for its line now.
                if let Some(next) = below_level {
                    prefetch(&next[*node]);
                }
            }
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplayConfig {
    pub capacity: usize,
    /// Priority exponent α (paper: 0.5).
    pub alpha: f64,
    /// Added to |δ| so that no transition's priority is 0.
    pub eps: f64,
}

/// One sampled entry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sampled {
    pub slot: usize,
    /// The insert number of the item (unique for the table's life).
    pub key: u64,
    pub weight: f32,
}

#[derive(Clone, Debug)]
pub struct Table<T> {
    pub config: ReplayConfig,
    items: Vec<T>,
    keys: Vec<u64>,
    sum: Tree,
    min: Tree,
    next: usize,
    /// Items ever inserted.
    pub inserts: u64,
    /// Items ever handed out by `sample`.
    pub samples: u64,
    /// Env steps the inserted items span (1 per item, except `insert_spanning`'s): what a
    /// learner's budget, its learn start and the rate limiter count.
    pub env_steps: u64,
    max_priority: f64,
    /// Keys of the items inserted marked ([`Table::insert_marked`]), oldest first; the evicted
    /// ones are dropped from the front as sampling meets them.
    marked: std::collections::VecDeque<u64>,
    /// Scratch of `sample`.
    masses: Vec<f64>,
    slots: Vec<usize>,
}

/// The memory a table of `capacity` items of `T` takes (its items, keys and both trees).
pub fn table_bytes<T>(capacity: usize) -> u64 {
    let per_item = (std::mem::size_of::<T>() + std::mem::size_of::<u64>()) as u64;
    // Each tree: capacity / FANOUT nodes at its widest level, a little over that in all.
    let tree =
        (capacity.max(1).div_ceil(FANOUT) as u64 + 1) * std::mem::size_of::<Node>() as u64 * 8 / 7;
    capacity as u64 * per_item + 2 * tree
}

impl<T: Clone> Table<T> {
    pub fn new(config: ReplayConfig) -> Table<T> {
        assert!(config.capacity > 0, "replay capacity must be positive");
        // Reserved and committed up front: growing by doubling would copy the whole table
        // several times while it fills, and first touches of fresh pages would slow the fill.
        let (mut items, mut keys) = (
            Vec::with_capacity(config.capacity),
            Vec::with_capacity(config.capacity),
        );
        commit_memory(&mut items);
        commit_memory(&mut keys);
        Table {
            config,
            items,
            keys,
            sum: Tree::new(config.capacity, false),
            min: Tree::new(config.capacity, true),
            next: 0,
            inserts: 0,
            samples: 0,
            env_steps: 0,
            max_priority: 1.0,
            marked: Default::default(),
            masses: Vec::new(),
            slots: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Inserts at the highest priority seen so far, evicting the oldest item when full.
    pub fn insert(&mut self, item: T) -> u64 {
        self.insert_spanning(item, 1)
    }

    /// `insert` of an item that spans `env_steps` env steps (a high-level transition's k).
    pub fn insert_spanning(&mut self, item: T, env_steps: u64) -> u64 {
        self.env_steps += env_steps;
        let key = self.inserts;
        let slot = self.next;
        if slot == self.items.len() {
            self.items.push(item);
            self.keys.push(key);
        } else {
            self.items[slot] = item;
            self.keys[slot] = key;
        }
        let p = self.max_priority;
        self.sum.set(slot, p);
        self.min.set(slot, p);
        self.next = (slot + 1) % self.config.capacity;
        self.inserts += 1;
        key
    }

    pub fn item(&self, slot: usize) -> &T {
        &self.items[slot]
    }

    /// As [`Table::insert_spanning`], the item marked when `marked` (for [`Table::sample_mixed`]).
    pub fn insert_marked(&mut self, item: T, env_steps: u64, marked: bool) -> u64 {
        let key = self.insert_spanning(item, env_steps);
        if marked {
            self.marked.push_back(key);
        }
        key
    }

    /// Marks every item `pred` holds for, in key order (after a restore: marks are not part of
    /// the snapshot, they follow from the items).
    pub fn mark_where(&mut self, pred: impl Fn(&T) -> bool) {
        let mut keys: Vec<u64> = self
            .items
            .iter()
            .zip(&self.keys)
            .filter(|(it, _)| pred(it))
            .map(|(_, &k)| k)
            .collect();
        keys.sort_unstable();
        self.marked = keys.into();
    }

    /// Marked items still in the table.
    pub fn marked(&mut self) -> usize {
        let (inserts, capacity) = (self.inserts, self.config.capacity as u64);
        while self.marked.front().is_some_and(|&k| inserts - k > capacity) {
            self.marked.pop_front();
        }
        self.marked.len()
    }

    /// `n` items: round(n·`share`) uniformly among the marked ones (when there are any), with
    /// importance weight 1, the largest `sample` gives; the rest by priority, as `sample` draws.
    /// A stratum of rare items (a skill's successes) then reaches every batch, whatever their
    /// priorities.
    pub fn sample_mixed(
        &mut self,
        n: usize,
        share: f64,
        beta: f64,
        rng: &mut Rng,
        out: &mut Vec<Sampled>,
    ) {
        let marked = self.marked();
        let k = if marked == 0 {
            0
        } else {
            ((n as f64 * share).round() as usize).min(n)
        };
        self.sample(n - k, beta, rng, out);
        for _ in 0..k {
            let key = self.marked[rng.below(marked)];
            let slot = (key % self.config.capacity as u64) as usize;
            debug_assert_eq!(
                self.keys[slot], key,
                "a live key sits at its insert number modulo the capacity"
            );
            out.push(Sampled {
                slot,
                key,
                weight: 1.0,
            });
        }
        self.samples += k as u64;
    }

    /// An item to mend in place (its priority and key stay).
    pub fn item_mut(&mut self, slot: usize) -> &mut T {
        &mut self.items[slot]
    }

    /// `n` items, proportionally to priority, one from each of n equal slices of the total mass.
    pub fn sample(&mut self, n: usize, beta: f64, rng: &mut Rng, out: &mut Vec<Sampled>) {
        out.clear();
        let len = self.items.len();
        if len == 0 || n == 0 {
            return;
        }
        let total = self.sum.root();
        let segment = total / n as f64;
        let max_w = (len as f64 * self.min.root() / total).powf(-beta);
        self.masses.clear();
        self.masses.extend(
            (0..n).map(|i| ((i as f64 + rng.unit_f64()) * segment).min(total * (1.0 - 1e-12))),
        );
        self.slots.resize(n, 0);
        self.sum.find_many(&mut self.masses, &mut self.slots);
        for &slot in &self.slots {
            prefetch(&self.keys[slot.min(len - 1)]);
        }
        for &slot in &self.slots {
            let slot = slot.min(len - 1);
            let p = self.sum.get(slot);
            let w = (len as f64 * p / total).powf(-beta) / max_w;
            out.push(Sampled {
                slot,
                key: self.keys[slot],
                weight: w as f32,
            });
        }
        self.samples += n as u64;
    }

    /// Sets the priority of item `key` from its new |TD error|; false when it was evicted since.
    pub fn update(&mut self, slot: usize, key: u64, td_abs: f64) -> bool {
        if slot >= self.items.len() || self.keys[slot] != key || !td_abs.is_finite() {
            return false;
        }
        let p = (td_abs + self.config.eps).powf(self.config.alpha);
        self.max_priority = self.max_priority.max(p);
        self.sum.set(slot, p);
        self.min.set(slot, p);
        true
    }

    pub fn priority(&self, slot: usize) -> f64 {
        self.sum.get(slot)
    }

    /// The whole table as a checksummed snapshot; `encode` appends one item's bytes.
    pub fn snapshot(&self, encode: impl Fn(&T, &mut Vec<u8>)) -> Vec<u8> {
        let mut records = Vec::new();
        let mut offsets = Vec::with_capacity(self.items.len());
        for it in &self.items {
            offsets.push(records.len() as u64);
            encode(it, &mut records);
        }
        let state = TableState {
            config: self.config,
            next: self.next as u64,
            inserts: self.inserts,
            samples: self.samples,
            env_steps: self.env_steps,
            max_priority: self.max_priority,
            keys: self.keys.clone(),
            priorities: (0..self.items.len()).map(|s| self.sum.get(s)).collect(),
            offsets,
            records,
        };
        let payload = bincode::serde::encode_to_vec(&state, bincode::config::standard())
            .expect("replay state encodes");
        snapshot::frame(MAGIC, FORMAT, &payload)
    }

    /// Restores a snapshot; `decode` reads one item from its bytes.
    pub fn restore(
        bytes: &[u8],
        decode: impl Fn(&[u8]) -> Option<T>,
    ) -> Result<Table<T>, SnapshotError> {
        let decode_err = |e: bincode::error::DecodeError| SnapshotError::Decode(e.to_string());
        let state: TableState = match snapshot::unframe(MAGIC, FORMAT, bytes) {
            Ok(payload) => {
                bincode::serde::decode_from_slice(payload, bincode::config::standard())
                    .map_err(decode_err)?
                    .0
            }
            // Format 2 had no env-step count: every item spanned one step then.
            Err(SnapshotError::Version { found: 2, .. }) => {
                let payload = snapshot::unframe(MAGIC, 2, bytes)?;
                let (v2, _): (TableStateV2, usize) =
                    bincode::serde::decode_from_slice(payload, bincode::config::standard())
                        .map_err(decode_err)?;
                TableState {
                    config: v2.config,
                    next: v2.next,
                    inserts: v2.inserts,
                    samples: v2.samples,
                    env_steps: v2.inserts,
                    max_priority: v2.max_priority,
                    keys: v2.keys,
                    priorities: v2.priorities,
                    offsets: v2.offsets,
                    records: v2.records,
                }
            }
            Err(e) => return Err(e),
        };
        let n = state.keys.len();
        if state.priorities.len() != n || state.offsets.len() != n || n > state.config.capacity {
            return Err(SnapshotError::Decode("inconsistent table sizes".into()));
        }
        let mut t = Table::new(state.config);
        for i in 0..n {
            let start = state.offsets[i] as usize;
            let end = state
                .offsets
                .get(i + 1)
                .map_or(state.records.len(), |&e| e as usize);
            let rec = state
                .records
                .get(start..end)
                .ok_or_else(|| SnapshotError::Decode(format!("record {i} out of range")))?;
            t.items.push(
                decode(rec)
                    .ok_or_else(|| SnapshotError::Decode(format!("record {i} undecodable")))?,
            );
            t.sum.set(i, state.priorities[i]);
            t.min.set(i, state.priorities[i]);
        }
        t.keys = state.keys;
        t.next = state.next as usize % state.config.capacity;
        t.inserts = state.inserts;
        t.samples = state.samples;
        t.env_steps = state.env_steps;
        t.max_priority = state.max_priority;
        Ok(t)
    }
}

const MAGIC: &[u8; 8] = b"SOSRPLY\0";
/// 2: transitions carry how many env steps they span; 3: the table counts the env steps its
/// items span (format 2 is still read, as one step per item).
const FORMAT: u32 = 3;

#[derive(Serialize, Deserialize)]
struct TableState {
    config: ReplayConfig,
    next: u64,
    inserts: u64,
    samples: u64,
    env_steps: u64,
    max_priority: f64,
    keys: Vec<u64>,
    priorities: Vec<f64>,
    offsets: Vec<u64>,
    records: Vec<u8>,
}

#[derive(Deserialize)]
struct TableStateV2 {
    config: ReplayConfig,
    next: u64,
    inserts: u64,
    samples: u64,
    max_priority: f64,
    keys: Vec<u64>,
    priorities: Vec<f64>,
    offsets: Vec<u64>,
    records: Vec<u8>,
}

/// Samples per insert with a tolerance (Reverb's SampleToInsertRatio): below `min_size` inserts
/// only inserting is allowed; after, the counted samples stay within `tolerance` of
/// (inserts − min_size)·`samples_per_insert`, by blocking inserts when sampling lags and
/// sampling when inserts lag.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RateLimiter {
    pub samples_per_insert: f64,
    pub min_size: u64,
    /// In samples.
    pub tolerance: f64,
}

impl RateLimiter {
    fn diff(&self, inserts: u64, samples: u64) -> f64 {
        inserts.saturating_sub(self.min_size) as f64 * self.samples_per_insert - samples as f64
    }

    pub fn can_insert(&self, inserts: u64, samples: u64) -> bool {
        inserts < self.min_size || self.diff(inserts + 1, samples) <= self.tolerance
    }

    pub fn can_sample(&self, inserts: u64, samples: u64, n: u64) -> bool {
        inserts >= self.min_size && self.diff(inserts, samples + n) >= -self.tolerance
    }
}

/// Commits a vector's reserved memory now, writing one item per page of its spare capacity.
/// The first write to a fresh page costs a page fault and, in this VM, ~1.4 ns per byte on the
/// host side (measured: 0.84 s for 600 MB in 4 KiB pages, 1.4 s in 2 MiB ones): paid while the
/// table first fills, it held inserts to ~0.7 M/s; paid here, at the server's start, inserts run
/// at full speed from the first, and a table that does not fit fails at once, not mid-run.
fn commit_memory<T>(v: &mut Vec<T>) {
    let stride = (4096 / std::mem::size_of::<T>().max(1)).max(1);
    for slot in v.spare_capacity_mut().iter_mut().step_by(stride) {
        *slot = std::mem::MaybeUninit::zeroed();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(capacity: usize) -> Table<u32> {
        Table::new(ReplayConfig {
            capacity,
            alpha: 0.5,
            eps: 1e-6,
        })
    }

    #[test]
    fn a_mixed_batch_draws_its_share_from_the_marked_items_and_forgets_evicted_ones() {
        let mut t = table(100);
        // Items 0..250 into a table of 100; every tenth marked.
        for i in 0..250u32 {
            t.insert_marked(i, 1, i % 10 == 0);
        }
        assert_eq!(
            t.marked(),
            10,
            "the marks of the 150 evicted items are gone"
        );
        let mut rng = Rng::new(9);
        let mut out = Vec::new();
        let mut from_marked = 0;
        for _ in 0..1000 {
            t.sample_mixed(32, 0.25, 0.4, &mut rng, &mut out);
            assert_eq!(out.len(), 32);
            for (j, s) in out.iter().enumerate() {
                assert_eq!(t.keys[s.slot], s.key);
                if j >= 24 {
                    assert!(
                        *t.item(s.slot) % 10 == 0 && s.weight == 1.0,
                        "the last 8 are marked: {s:?}"
                    );
                    from_marked += 1;
                }
            }
        }
        assert_eq!(from_marked, 8000);
        assert_eq!(t.samples, 32_000);
        // Restored, the table marks its items again from what they are.
        let bytes = t.snapshot(|it, out| out.extend_from_slice(&it.to_le_bytes()));
        let mut r: Table<u32> =
            Table::restore(&bytes, |b| Some(u32::from_le_bytes(b.try_into().ok()?))).unwrap();
        assert_eq!(r.marked(), 0);
        r.mark_where(|it| it % 10 == 0);
        assert_eq!(r.marked(), 10);
        r.sample_mixed(8, 0.5, 0.4, &mut rng, &mut out);
        assert!(out[4..].iter().all(|s| *r.item(s.slot) % 10 == 0));
        // Nothing marked: the whole batch by priority.
        let mut plain = table(10);
        for i in 0..10u32 {
            plain.insert(i);
        }
        plain.sample_mixed(8, 0.5, 0.4, &mut rng, &mut out);
        assert_eq!(out.len(), 8);
    }

    #[test]
    fn sampling_follows_priorities_and_weights_correct_for_it() {
        let mut t = table(4);
        for i in 0..4 {
            t.insert(i);
        }
        // priorities (|δ|+ε)^0.5: 1, 2, 3, 4 → probabilities 0.1 … 0.4.
        for (slot, td) in [1.0f64, 4.0, 9.0, 16.0].iter().enumerate() {
            assert!(t.update(slot, slot as u64, td - 1e-6));
        }
        let mut rng = Rng::new(7);
        let mut counts = [0usize; 4];
        let mut out = Vec::new();
        for _ in 0..20_000 {
            t.sample(4, 0.4, &mut rng, &mut out);
            for s in &out {
                counts[s.slot] += 1;
                // w = (N·P)^-β / max w, max at the smallest priority.
                let expect =
                    ((4.0 * (s.slot as f64 + 1.0) / 10.0).powf(-0.4) / (0.4f64).powf(-0.4)) as f32;
                assert!((s.weight - expect).abs() < 1e-4);
            }
        }
        let total: usize = counts.iter().sum();
        for (i, c) in counts.iter().enumerate() {
            let p = *c as f64 / total as f64;
            assert!((p - (i as f64 + 1.0) / 10.0).abs() < 0.01, "slot {i}: {p}");
        }
    }

    #[test]
    fn tree_descents_and_minimum_match_a_linear_scan() {
        let mut rng = Rng::new(11);
        for capacity in [1usize, 7, 8, 9, 100, 1000, 4097] {
            let mut sum = Tree::new(capacity, false);
            let mut min = Tree::new(capacity, true);
            let mut p: Vec<f64> = (0..capacity).map(|_| 0.0).collect();
            for _ in 0..3 * capacity {
                let slot = rng.below(capacity);
                // Some zeros: a slot of no mass must never be drawn.
                let v = if rng.below(5) == 0 {
                    0.0
                } else {
                    rng.unit_f64() * 3.0
                };
                p[slot] = v;
                sum.set(slot, v);
                min.set(slot, v);
            }
            let total: f64 = p.iter().sum();
            assert!(
                (sum.root() - total).abs() < 1e-9 * total.max(1.0),
                "capacity {capacity}"
            );
            assert_eq!(min.root(), p.iter().copied().fold(f64::INFINITY, f64::min));
            if total == 0.0 {
                continue;
            }
            let mut masses: Vec<f64> = (0..64)
                .map(|_| rng.unit_f64() * total * (1.0 - 1e-12))
                .collect();
            let expect: Vec<usize> = masses
                .iter()
                .map(|&m| {
                    let mut acc = 0.0;
                    p.iter()
                        .position(|&x| {
                            acc += x;
                            m < acc
                        })
                        .unwrap()
                })
                .collect();
            let mut slots = vec![0; masses.len()];
            sum.find_many(&mut masses, &mut slots);
            for (got, want) in slots.iter().zip(&expect) {
                assert!(
                    got == want || (p[*got] > 0.0 && got.abs_diff(*want) <= 1),
                    "capacity {capacity}: slot {got}, scan {want}"
                );
                assert!(p[*got] > 0.0, "a slot of no mass was drawn");
            }
        }
    }

    #[test]
    fn fifo_eviction_and_stale_updates() {
        let mut t = table(3);
        for i in 0..5 {
            t.insert(i);
        }
        assert_eq!(t.len(), 3);
        assert_eq!(
            (*t.item(0), *t.item(1), *t.item(2)),
            (3, 4, 2),
            "the oldest went first"
        );
        assert!(
            !t.update(0, 0, 1.0),
            "item 0 was evicted: its update is dropped"
        );
        assert!(t.update(0, 3, 1.0));
    }

    #[test]
    fn snapshots_round_trip() {
        let mut t = table(8);
        for i in 0..11u32 {
            t.insert(i * 7);
        }
        t.insert_spanning(77, 5);
        t.update(2, 10, 3.0);
        let bytes = t.snapshot(|x, out| out.extend_from_slice(&x.to_le_bytes()));
        let r =
            Table::<u32>::restore(&bytes, |b| b.try_into().ok().map(u32::from_le_bytes)).unwrap();
        assert_eq!(
            (r.len(), r.inserts, r.env_steps, r.priority(2), *r.item(2)),
            (8, 12, 16, t.priority(2), 70)
        );
        assert!(Table::<u32>::restore(&bytes[..bytes.len() - 3], |_| Some(0)).is_err());
    }

    #[test]
    fn rate_limiter_blocks_whichever_side_runs_ahead() {
        let rl = RateLimiter {
            samples_per_insert: 8.0,
            min_size: 100,
            tolerance: 64.0,
        };
        assert!(
            rl.can_insert(50, 0) && !rl.can_sample(50, 0, 32),
            "before min_size: inserts only"
        );
        assert!(rl.can_insert(100, 0) && rl.can_sample(100, 0, 32));
        assert!(
            !rl.can_insert(120, 0),
            "20 inserts = 160 samples owed > tolerance: actors wait"
        );
        assert!(
            !rl.can_sample(104, 32 * 3, 32),
            "sampling ahead of inserts: learner waits"
        );
        // A whole run keeps the ratio: interleave greedily and count.
        let (mut ins, mut smp) = (0u64, 0u64);
        for _ in 0..100_000 {
            if rl.can_sample(ins, smp, 32) {
                smp += 32;
            } else if rl.can_insert(ins, smp) {
                ins += 1;
            } else {
                panic!("deadlock at {ins} / {smp}");
            }
        }
        assert!(((smp as f64) / ((ins - 100) as f64) - 8.0).abs() < 0.1);
    }
}
