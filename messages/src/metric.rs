//! `metrics`: every node → launcher and monitors.

use iceoryx2::prelude::*;

pub const METRIC_EPISODE: u8 = 1;
pub const METRIC_NODE: u8 = 2;
/// Learner progress: counters [updates, env steps seen by the replay, policy version,
/// hand-over rows]; values [td loss, mean Q, updates per second, mean sample age in inserts].
pub const METRIC_LEARNER: u8 = 3;
/// Replay progress (the skills table): counters [inserts, samples, size, inserts that arrived
/// while the rate limiter held the actors]; values [inserts per second, samples per second,
/// blocked fraction of the actor, size of the high-level table].
pub const METRIC_REPLAY: u8 = 4;
pub const NODE_ENV: u8 = 0;
pub const NODE_PLANNER: u8 = 1;
pub const NODE_EXECUTOR: u8 = 2;
pub const NODE_REPLAY: u8 = 3;
pub const NODE_LEARNER: u8 = 4;
pub const NODE_HIGH_LEARNER: u8 = 5;
pub const NODE_NAMES: [&str; 6] = ["env", "planner", "executor", "replay", "learner", "high_learner"];

/// Counters in `Metric::counters` for METRIC_NODE.
pub const C_TICKS: usize = 0;
pub const C_STALE: usize = 1;
pub const C_INVALID: usize = 2;
pub const C_FOREIGN: usize = 3;

/// A metric record: an episode's end (from env) or a node's counters (every node, ~1/s).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.Metric.v3")]
pub struct Metric {
    pub kind: u8,
    pub node: u8,
    /// Episode: the order of the chains that ran it (0 = ∞).
    pub order: u8,
    pub success: u8,
    pub pid: u32,
    pub steps: u32,
    pub ret: f32,
    /// Episode: its id. Env node counters: the episodes it has ended since it started.
    pub episode: u64,
    pub tick: u64,
    pub start_unix_ms: u64,
    pub end_unix_ms: u64,
    /// Node: ticks processed, stale dropped, invalid dropped, foreign-run dropped.
    pub counters: [u64; 4],
    /// Env node: median and 99th percentile of the tick round trip (observation published →
    /// next action accepted) over the last second, in µs.
    pub tick_p50_us: u32,
    pub tick_p99_us: u32,
    /// Learner and replay figures (see METRIC_LEARNER, METRIC_REPLAY).
    pub values: [f32; 4],
}

impl Metric {
    /// A node's counters record (~1/s from every node).
    pub fn node_counters(node: u8, tick: u64, counters: [u64; 4]) -> Metric {
        Metric { kind: METRIC_NODE, node, pid: std::process::id(), tick, counters, ..Default::default() }
    }
}
