//! `metrics`: every node → launcher and monitors.

use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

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
pub const NODE_BRIDGE: u8 = 6;
pub const NODE_NAMES: [&str; 7] = [
    "env",
    "planner",
    "executor",
    "replay",
    "learner",
    "high_learner",
    "bridge",
];

/// A metric record on the wire: an episode's end (from env) or a node's figures (every node,
/// ~1/s). Its slots mean different things by kind: nodes write and readers read a [`Record`],
/// whose `encode`/`decode` are the one mapping between names and slots.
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

/// What a metric record says, by kind, with its fields named: what nodes send, what the
/// launcher and monitors aggregate, and (as tagged JSON, `kind` and for node records `node`)
/// what a run's `metrics.jsonl` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Record {
    Episode(EpisodeRecord),
    Node(NodeRecord),
    Learner(LearnerRecord),
    Replay(ReplayRecord),
}

/// An episode's end (env).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub pid: u32,
    /// Run-wide episode id.
    pub episode: u64,
    /// The order of the chains that ran it (0 = ∞).
    pub order: u8,
    /// Its skill task (`NO_SKILL`: a composite task).
    pub task_skill: u8,
    pub success: bool,
    #[serde(rename = "return")]
    pub ret: f32,
    pub steps: u32,
    pub tick: u64,
    pub start_unix_ms: u64,
    pub end_unix_ms: u64,
    /// The env node's env steps (over all its environments) when the episode ended, counted
    /// from the process's start: a restarted env counts from 0 again, as its heartbeats do.
    #[serde(default)]
    pub env_step: u64,
}

/// A node's heartbeat (~1/s): what it processed and dropped, and what only its kind reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NodeRecord {
    pub pid: u32,
    pub tick: u64,
    /// Ticks processed (env: env steps; replay: inserts; learners: updates).
    pub ticks: u64,
    /// Dropped as stale (old ticks or episodes; replay: priority updates of evicted items, and
    /// transition samples of a tick it had already).
    pub stale: u64,
    /// Dropped as malformed: lengths, indices or values out of range.
    pub invalid: u64,
    /// Dropped as another run's.
    pub foreign: u64,
    #[serde(flatten)]
    pub detail: NodeDetail,
}

/// The figures of one kind of node.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "node", rename_all = "snake_case")]
pub enum NodeDetail {
    Env {
        /// Episodes ended since the process started.
        episodes: u64,
        /// Median and 99th percentile of the tick round trip (observation published → next
        /// action accepted) over the last second, in µs.
        tick_p50_us: u32,
        tick_p99_us: u32,
    },
    Planner {
        /// Chains cut by the skill step limit (dqn planner).
        timed_out: u32,
        policy_version: u64,
        decisions: u64,
        random_decisions: u64,
        epsilon: f32,
    },
    Executor {
        /// Skills cut by the step limit.
        timed_out: u32,
        policy_version: u64,
        /// Microseconds, since the executor started, that a tick ready to act on waited: on the
        /// replay's rate limiter, or in the deterministic mode on the weights the schedule names
        /// (the actors waiting on the learner).
        held_us: u64,
        /// Actions chosen before any policy arrived.
        without_policy: u64,
    },
    Replay {
        /// Ticks whose transitions never arrived (a sender's later tick did).
        missed_ticks: u64,
        /// Ticks whose transitions arrived (one sample each, empty or not), from every sender.
        received_ticks: u64,
    },
    Learner,
    HighLearner,
    /// A host part's bridge (runs split over hosts): what crossed, and what went wrong.
    Bridge {
        /// The other side is connected (Zenoh sees a peer).
        link_up: bool,
        /// Times the link was lost since the bridge started.
        outages: u32,
        /// Messages sent to the other side.
        sent: u64,
        /// Messages received from the other side and published here.
        received: u64,
        /// Messages the sequence numbers say never arrived.
        gaps: u64,
        /// Messages that arrived twice (dropped) or after a later one (published).
        duplicates: u32,
        reorders: u32,
        /// An actor host's bridge: frames it holds while the link is down
        /// (`bridge.on_link_loss = "continue"`).
        spooled: u32,
    },
}

impl NodeDetail {
    /// The node's id (`NODE_*`).
    pub fn node(&self) -> u8 {
        match self {
            NodeDetail::Env { .. } => NODE_ENV,
            NodeDetail::Planner { .. } => NODE_PLANNER,
            NodeDetail::Executor { .. } => NODE_EXECUTOR,
            NodeDetail::Replay { .. } => NODE_REPLAY,
            NodeDetail::Learner => NODE_LEARNER,
            NodeDetail::HighLearner => NODE_HIGH_LEARNER,
            NodeDetail::Bridge { .. } => NODE_BRIDGE,
        }
    }
}

/// Which learner a learner record is from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LearnerNode {
    Learner,
    HighLearner,
}

/// A learner's progress (~1/s).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerRecord {
    pub node: LearnerNode,
    pub pid: u32,
    pub updates: u64,
    /// Env steps the replay had seen at the newest batch.
    pub env_steps: u64,
    pub policy_version: u64,
    /// Hand-over rows (a first skill's success valued by the next) in the last second.
    pub handovers: u64,
    pub td_loss: f32,
    pub mean_q: f32,
    pub updates_per_s: f32,
    /// Mean age of the sampled transitions, in inserts.
    pub sample_age: f32,
}

/// The replay server's figures for the skills' table (~1/s).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplayRecord {
    pub pid: u32,
    pub inserts: u64,
    pub samples: u64,
    pub size: u64,
    /// Inserts that arrived while the rate limiter held the actors.
    pub over_inserts: u64,
    pub inserts_per_s: f32,
    pub samples_per_s: f32,
    /// Fraction of the last second the actors were held.
    pub actor_blocked: f32,
    /// Size of the high-level table.
    pub high_size: u64,
}

impl Record {
    /// The wire form: every field in its slot.
    pub fn encode(&self) -> Metric {
        match self {
            Record::Episode(e) => Metric {
                kind: METRIC_EPISODE,
                node: NODE_ENV,
                order: e.order,
                success: e.success as u8,
                pid: e.pid,
                steps: e.steps,
                ret: e.ret,
                episode: e.episode,
                tick: e.tick,
                start_unix_ms: e.start_unix_ms,
                end_unix_ms: e.end_unix_ms,
                counters: [e.task_skill as u64, e.env_step, 0, 0],
                ..Default::default()
            },
            Record::Node(n) => {
                let mut m = Metric {
                    kind: METRIC_NODE,
                    node: n.detail.node(),
                    pid: n.pid,
                    tick: n.tick,
                    counters: [n.ticks, n.stale, n.invalid, n.foreign],
                    ..Default::default()
                };
                match n.detail {
                    NodeDetail::Env {
                        episodes,
                        tick_p50_us,
                        tick_p99_us,
                    } => {
                        (m.episode, m.tick_p50_us, m.tick_p99_us) =
                            (episodes, tick_p50_us, tick_p99_us)
                    }
                    NodeDetail::Planner {
                        timed_out,
                        policy_version,
                        decisions,
                        random_decisions,
                        epsilon,
                    } => {
                        (
                            m.steps,
                            m.episode,
                            m.start_unix_ms,
                            m.end_unix_ms,
                            m.values[0],
                        ) = (
                            timed_out,
                            policy_version,
                            decisions,
                            random_decisions,
                            epsilon,
                        )
                    }
                    NodeDetail::Executor {
                        timed_out,
                        policy_version,
                        held_us,
                        without_policy,
                    } => {
                        (m.steps, m.episode, m.start_unix_ms, m.end_unix_ms) =
                            (timed_out, policy_version, held_us, without_policy)
                    }
                    NodeDetail::Replay {
                        missed_ticks,
                        received_ticks,
                    } => (m.episode, m.start_unix_ms) = (missed_ticks, received_ticks),
                    NodeDetail::Learner | NodeDetail::HighLearner => {}
                    NodeDetail::Bridge {
                        link_up,
                        outages,
                        sent,
                        received,
                        gaps,
                        duplicates,
                        reorders,
                        spooled,
                    } => {
                        (
                            m.success,
                            m.steps,
                            m.episode,
                            m.start_unix_ms,
                            m.end_unix_ms,
                            m.tick_p50_us,
                            m.tick_p99_us,
                        ) = (
                            link_up as u8,
                            outages,
                            sent,
                            received,
                            gaps,
                            duplicates,
                            reorders,
                        );
                        // A spool holds far fewer than 2^24 frames: exact in an f32.
                        m.values[0] = spooled as f32;
                    }
                }
                m
            }
            Record::Learner(l) => Metric {
                kind: METRIC_LEARNER,
                node: if l.node == LearnerNode::HighLearner {
                    NODE_HIGH_LEARNER
                } else {
                    NODE_LEARNER
                },
                pid: l.pid,
                tick: l.env_steps,
                counters: [l.updates, l.env_steps, l.policy_version, l.handovers],
                values: [l.td_loss, l.mean_q, l.updates_per_s, l.sample_age],
                ..Default::default()
            },
            Record::Replay(r) => Metric {
                kind: METRIC_REPLAY,
                node: NODE_REPLAY,
                pid: r.pid,
                tick: r.inserts,
                episode: r.high_size,
                counters: [r.inserts, r.samples, r.size, r.over_inserts],
                values: [r.inserts_per_s, r.samples_per_s, r.actor_blocked, 0.0],
                ..Default::default()
            },
        }
    }

    /// The record a wire sample holds; None for one no node sends (an unknown kind or node),
    /// which readers drop and count.
    pub fn decode(m: &Metric) -> Option<Record> {
        let [c0, c1, c2, c3] = m.counters;
        Some(match m.kind {
            METRIC_EPISODE if m.node == NODE_ENV => Record::Episode(EpisodeRecord {
                pid: m.pid,
                episode: m.episode,
                order: m.order,
                task_skill: u8::try_from(c0).ok()?,
                success: m.success != 0,
                ret: m.ret,
                steps: m.steps,
                tick: m.tick,
                start_unix_ms: m.start_unix_ms,
                end_unix_ms: m.end_unix_ms,
                env_step: c1,
            }),
            METRIC_NODE => {
                let detail = match m.node {
                    NODE_ENV => NodeDetail::Env {
                        episodes: m.episode,
                        tick_p50_us: m.tick_p50_us,
                        tick_p99_us: m.tick_p99_us,
                    },
                    NODE_PLANNER => NodeDetail::Planner {
                        timed_out: m.steps,
                        policy_version: m.episode,
                        decisions: m.start_unix_ms,
                        random_decisions: m.end_unix_ms,
                        epsilon: m.values[0],
                    },
                    NODE_EXECUTOR => NodeDetail::Executor {
                        timed_out: m.steps,
                        policy_version: m.episode,
                        held_us: m.start_unix_ms,
                        without_policy: m.end_unix_ms,
                    },
                    NODE_REPLAY => NodeDetail::Replay {
                        missed_ticks: m.episode,
                        received_ticks: m.start_unix_ms,
                    },
                    NODE_LEARNER => NodeDetail::Learner,
                    NODE_HIGH_LEARNER => NodeDetail::HighLearner,
                    NODE_BRIDGE => NodeDetail::Bridge {
                        link_up: m.success != 0,
                        outages: m.steps,
                        sent: m.episode,
                        received: m.start_unix_ms,
                        gaps: m.end_unix_ms,
                        duplicates: m.tick_p50_us,
                        reorders: m.tick_p99_us,
                        spooled: m.values[0] as u32,
                    },
                    _ => return None,
                };
                Record::Node(NodeRecord {
                    pid: m.pid,
                    tick: m.tick,
                    ticks: c0,
                    stale: c1,
                    invalid: c2,
                    foreign: c3,
                    detail,
                })
            }
            METRIC_LEARNER => Record::Learner(LearnerRecord {
                node: match m.node {
                    NODE_LEARNER => LearnerNode::Learner,
                    NODE_HIGH_LEARNER => LearnerNode::HighLearner,
                    _ => return None,
                },
                pid: m.pid,
                updates: c0,
                env_steps: c1,
                policy_version: c2,
                handovers: c3,
                td_loss: m.values[0],
                mean_q: m.values[1],
                updates_per_s: m.values[2],
                sample_age: m.values[3],
            }),
            METRIC_REPLAY if m.node == NODE_REPLAY => Record::Replay(ReplayRecord {
                pid: m.pid,
                inserts: c0,
                samples: c1,
                size: c2,
                over_inserts: c3,
                inserts_per_s: m.values[0],
                samples_per_s: m.values[1],
                actor_blocked: m.values[2],
                high_size: m.episode,
            }),
            _ => return None,
        })
    }
}

/// A line of `metrics.jsonl`: a record and when it arrived (unix ms; the rate of env steps is
/// computed from arrival times).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RecordLine {
    pub unix_ms: u64,
    #[serde(flatten)]
    pub record: Record,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kind of record, every kind of node: through the wire and through JSON, nothing
    /// lost; a sample no node sends decodes to nothing.
    #[test]
    fn every_record_round_trips_through_the_wire_and_json() {
        let node = |detail| {
            Record::Node(NodeRecord {
                pid: 10,
                tick: 77,
                ticks: 70,
                stale: 1,
                invalid: 2,
                foreign: 3,
                detail,
            })
        };
        let records = [
            Record::Episode(EpisodeRecord {
                pid: 7,
                episode: 12,
                order: 2,
                task_skill: 1,
                success: true,
                ret: 0.75,
                steps: 31,
                tick: 900,
                start_unix_ms: 5,
                end_unix_ms: 9,
                env_step: 14_400,
            }),
            node(NodeDetail::Env {
                episodes: 40,
                tick_p50_us: 40,
                tick_p99_us: 90,
            }),
            node(NodeDetail::Planner {
                timed_out: 4,
                policy_version: 1 << 40,
                decisions: 900,
                random_decisions: 80,
                epsilon: 0.25,
            }),
            node(NodeDetail::Executor {
                timed_out: 5,
                policy_version: 123_456_789,
                held_us: 17,
                without_policy: 3,
            }),
            node(NodeDetail::Replay {
                missed_ticks: 6,
                received_ticks: 60,
            }),
            node(NodeDetail::Learner),
            node(NodeDetail::HighLearner),
            node(NodeDetail::Bridge {
                link_up: true,
                outages: 2,
                sent: 1 << 40,
                received: 77,
                gaps: 3,
                duplicates: 4,
                reorders: 5,
                spooled: 8192,
            }),
            Record::Learner(LearnerRecord {
                node: LearnerNode::HighLearner,
                pid: 11,
                updates: 50,
                env_steps: 900,
                policy_version: 51,
                handovers: 2,
                td_loss: 0.1,
                mean_q: 0.5,
                updates_per_s: 900.0,
                sample_age: 3.0,
            }),
            Record::Replay(ReplayRecord {
                pid: 9,
                inserts: 4000,
                samples: 3200,
                size: 4000,
                over_inserts: 8,
                inserts_per_s: 50.0,
                samples_per_s: 400.0,
                actor_blocked: 0.125,
                high_size: 3,
            }),
        ];
        for r in records {
            assert_eq!(Record::decode(&r.encode()).as_ref(), Some(&r));
            let line = RecordLine {
                unix_ms: 1234,
                record: r,
            };
            let text = serde_json::to_string(&line).unwrap();
            assert_eq!(
                serde_json::from_str::<RecordLine>(&text).unwrap(),
                line,
                "{text}"
            );
        }
        for bad in [
            Metric {
                kind: 0,
                ..Default::default()
            },
            Metric {
                kind: METRIC_NODE,
                node: 9,
                ..Default::default()
            },
            Metric {
                kind: METRIC_LEARNER,
                node: NODE_ENV,
                ..Default::default()
            },
            Metric {
                kind: METRIC_EPISODE,
                node: NODE_PLANNER,
                ..Default::default()
            },
        ] {
            assert_eq!(Record::decode(&bad), None);
        }
        assert!(
            serde_json::from_str::<RecordLine>("{\"kind\": \"episode\"").is_err(),
            "half a line is not a record"
        );
    }
}
