//! What runs and how it does, from the stream of metric records: episodes (per task and per
//! order, over a window that starts at the newest swap or restart), env steps and their rate,
//! tick latency, dropped messages, and the learner's and replay server's figures. The monitor
//! node and the launcher (for `status.json` and its progress lines) both aggregate with this.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};

use messages::{LearnerNode, Metric, NodeDetail, Record, NODE_NAMES};
use serde::Serialize;

use crate::runs::NodeEntry;

/// The monitor's window: the last this many episodes that started after the newest swap or restart.
pub const WINDOW: usize = 50;

#[derive(Clone, Copy, Debug)]
struct EpisodeRec {
    /// Episode id, start and end (unix ms): unique in a run.
    key: (u64, u64, u64),
    start_ms: u64,
    ret: f32,
    success: bool,
    order: u8,
    task_skill: u8,
}

#[derive(Clone, Debug, Serialize, Default, PartialEq)]
pub struct Stats {
    pub episodes: usize,
    pub success_rate: f64,
    pub return_mean: f64,
}

impl Stats {
    fn of<'a>(eps: impl Iterator<Item = &'a EpisodeRec>) -> Stats {
        let (mut n, mut s, mut r) = (0usize, 0usize, 0f64);
        for e in eps {
            n += 1;
            s += e.success as usize;
            r += e.ret as f64;
        }
        let d = n.max(1) as f64;
        Stats {
            episodes: n,
            success_rate: s as f64 / d,
            return_mean: r / d,
        }
    }
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct Dropped {
    pub stale: u64,
    pub invalid: u64,
    pub foreign: u64,
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct Snapshot {
    pub run: String,
    /// False for a run that has ended: the snapshot is what its files hold.
    pub running: bool,
    pub task: String,
    pub nodes: Vec<NodeEntry>,
    pub episodes: usize,
    pub env_steps: u64,
    pub env_steps_per_s: f64,
    pub tick: u64,
    /// Env tick round trip over the last second (µs).
    pub tick_p50_us: u32,
    pub tick_p99_us: u32,
    /// The share of the last second the executor's ready ticks waited (on the replay's rate
    /// limiter, or in the deterministic mode on the weights): the actors waiting on the learner.
    pub actors_held: Option<f32>,
    pub window: Stats,
    pub by_task: BTreeMap<String, Stats>,
    pub by_order: BTreeMap<String, Stats>,
    pub dropped: BTreeMap<String, Dropped>,
    pub last_change_ms: u64,
    /// Episodes the current env process says it ended that no record arrived for (the metrics
    /// stream drops the oldest samples of a reader that falls 256 samples behind).
    pub episode_records_missed: u64,
    /// The training arm this node set runs (training runs only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arm: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub learner: Option<LearnerStats>,
    /// The high-level learner's figures (its env steps are those its SMDP transitions span).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub high_learner: Option<LearnerStats>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replay: Option<ReplayStats>,
    /// Nodes whose heartbeats arrive but that this launcher does not run: on a run split over
    /// hosts, the other hosts' nodes (their records cross the bridge).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub remote_nodes: Vec<RemoteNode>,
    /// The bridges heard from (this host's and, on the learner host, the actor hosts').
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub bridges: Vec<BridgeStats>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct RemoteNode {
    pub name: String,
    pub pid: u32,
    /// Seconds since its last heartbeat arrived.
    pub silent_s: f64,
}

/// A bridge's link, as its newest heartbeat says.
#[derive(Clone, Debug, Serialize, Default, PartialEq)]
pub struct BridgeStats {
    pub pid: u32,
    pub link_up: bool,
    pub outages: u32,
    pub sent: u64,
    pub received: u64,
    pub gaps: u64,
    pub duplicates: u32,
    pub reorders: u32,
    /// Frames an actor host's bridge holds while its link is down.
    pub spooled: u32,
    /// Seconds since its last heartbeat arrived.
    pub silent_s: f64,
}

#[derive(Clone, Debug, Serialize, Default, PartialEq)]
pub struct LearnerStats {
    pub updates: u64,
    pub env_steps: u64,
    pub policy_version: u64,
    pub td_loss: f32,
    pub mean_q: f32,
    pub updates_per_s: f32,
    pub sample_age: f32,
}

#[derive(Clone, Debug, Serialize, Default, PartialEq)]
pub struct ReplayStats {
    pub inserts: u64,
    pub samples: u64,
    pub size: u64,
    pub inserts_per_s: f32,
    pub samples_per_s: f32,
    /// Fraction of the last second the rate limiter held the actors.
    pub actor_blocked: f32,
    /// Transitions in the high-level table.
    pub high_size: u64,
}

pub struct Aggregator {
    task: String,
    skill_names: &'static [&'static str],
    learner: Option<LearnerStats>,
    high_learner: Option<LearnerStats>,
    replay: Option<ReplayStats>,
    episodes: VecDeque<EpisodeRec>,
    total_episodes: usize,
    env_steps: u64,
    rate: f64,
    last_rate_sample: Option<(u64, u64)>,
    tick: u64,
    tick_us: (u32, u32),
    dropped: BTreeMap<String, Dropped>,
    /// Episodes already counted (a monitor reads the run's file and the bus, which overlap).
    seen: HashSet<(u64, u64, u64)>,
    /// Episode records received per env process, and what the current env says it ended.
    received: HashMap<u32, u64>,
    env_reported: (u32, u64),
    /// The steps of the env processes before the current one (`env_reported.0`): a restarted
    /// env counts from 0 again.
    env_base: u64,
    /// Episodes the env processes before the current one said they ended.
    env_episodes_base: u64,
    /// The history before this monitor attached was read only in part (the file's tail).
    pub partial_history: bool,
    /// Metric samples that decode to no record (dropped).
    pub bad_records: u64,
    /// Every node heard (name, pid): when its newest heartbeat arrived (unix ms), and a
    /// bridge's figures.
    heard: BTreeMap<(&'static str, u32), (u64, Option<BridgeStats>)>,
    /// The executor's newest word on its waits: (pid, held µs, when it arrived, unix ms).
    executor_held: Option<(u32, u64, u64)>,
    /// The share of the last interval between executor heartbeats its ticks waited.
    actors_held: Option<f32>,
    /// Seconds the executor's ticks waited, over every executor process heard.
    pub held_s: f64,
}

fn order_label(o: u8) -> String {
    if o == 0 {
        "inf".into()
    } else {
        o.to_string()
    }
}

impl Aggregator {
    pub fn new(task: &str, domain: sim::Domain) -> Self {
        Aggregator {
            task: task.into(),
            skill_names: domain.skill_names(),
            learner: None,
            high_learner: None,
            replay: None,
            episodes: VecDeque::new(),
            total_episodes: 0,
            env_steps: 0,
            rate: 0.0,
            last_rate_sample: None,
            tick: 0,
            tick_us: (0, 0),
            dropped: BTreeMap::new(),
            seen: HashSet::new(),
            received: HashMap::new(),
            env_reported: (0, 0),
            env_base: 0,
            env_episodes_base: 0,
            partial_history: false,
            bad_records: 0,
            heard: BTreeMap::new(),
            executor_held: None,
            actors_held: None,
            held_s: 0.0,
        }
    }

    /// Adds one wire sample that arrived at `now_ms` and returns its record; one that no node
    /// sends is dropped and counted (`dropped.metrics.invalid`).
    pub fn add_metric(&mut self, m: &Metric, now_ms: u64) -> Option<Record> {
        let record = Record::decode(m);
        match &record {
            Some(r) => self.add(r, now_ms),
            None => self.bad_records += 1,
        }
        record
    }

    /// Adds one record that arrived at `now_ms`; a record seen before changes nothing.
    pub fn add(&mut self, r: &Record, now_ms: u64) {
        match r {
            Record::Episode(e) => {
                let key = (e.episode, e.start_unix_ms, e.end_unix_ms);
                if !self.seen.insert(key) {
                    return;
                }
                self.total_episodes += 1;
                *self.received.entry(e.pid).or_default() += 1;
                self.episodes.push_back(EpisodeRec {
                    key,
                    start_ms: e.start_unix_ms,
                    ret: e.ret,
                    success: e.success,
                    order: e.order,
                    task_skill: e.task_skill,
                });
                if self.episodes.len() > 20_000 {
                    if let Some(old) = self.episodes.pop_front() {
                        self.seen.remove(&old.key);
                    }
                }
            }
            Record::Node(n) => {
                let name = NODE_NAMES[n.detail.node() as usize];
                self.dropped.insert(
                    name.into(),
                    Dropped {
                        stale: n.stale,
                        invalid: n.invalid,
                        foreign: n.foreign,
                    },
                );
                let bridge = match n.detail {
                    NodeDetail::Bridge {
                        link_up,
                        outages,
                        sent,
                        received,
                        gaps,
                        duplicates,
                        reorders,
                        spooled,
                    } => Some(BridgeStats {
                        pid: n.pid,
                        link_up,
                        outages,
                        sent,
                        received,
                        gaps,
                        duplicates,
                        reorders,
                        spooled,
                        silent_s: 0.0,
                    }),
                    _ => None,
                };
                if self.heard.len() > 256 {
                    // Restarts leave old pids behind: keep the recent ones.
                    let cutoff = now_ms.saturating_sub(60_000);
                    self.heard.retain(|_, (t, _)| *t >= cutoff);
                }
                self.heard.insert((name, n.pid), (now_ms, bridge));
                if let NodeDetail::Executor { held_us, .. } = n.detail {
                    // Its count is the process's own: a new pid starts from 0.
                    let base = match self.executor_held {
                        Some((pid, us, _)) if pid == n.pid && held_us >= us => us,
                        Some((pid, _, _)) if pid == n.pid => return,
                        _ => 0,
                    };
                    let dt = held_us - base;
                    if let Some((pid, _, t0)) = self.executor_held {
                        if pid == n.pid && now_ms > t0 {
                            self.actors_held =
                                Some((dt as f64 / 1000.0 / (now_ms - t0) as f64).min(1.0) as f32);
                        }
                    }
                    self.held_s += dt as f64 / 1e6;
                    self.executor_held = Some((n.pid, held_us, now_ms));
                }
                let NodeDetail::Env {
                    episodes,
                    tick_p50_us,
                    tick_p99_us,
                } = n.detail
                else {
                    return;
                };
                if n.pid != self.env_reported.0 {
                    // A restarted env: its steps and ticks count from 0 again.
                    if self.env_reported.0 != 0 {
                        self.env_base = self.env_steps;
                        self.env_episodes_base += self.env_reported.1;
                    }
                    (self.tick, self.last_rate_sample) = (0, None);
                }
                // Only a newer env record counts (the bus's history repeats the file's last).
                if n.tick > self.tick || self.last_rate_sample.is_none() {
                    self.env_reported = (n.pid, episodes);
                    let steps = self.env_base + n.ticks;
                    if let Some((t0, s0)) = self.last_rate_sample {
                        if now_ms > t0 && steps >= s0 {
                            self.rate = (steps - s0) as f64 * 1000.0 / (now_ms - t0) as f64;
                        }
                    }
                    self.last_rate_sample = Some((now_ms, steps));
                    self.env_steps = steps;
                    self.tick = n.tick;
                    if tick_p50_us > 0 {
                        self.tick_us = (tick_p50_us, tick_p99_us);
                    }
                } else if n.tick == self.tick
                    && self
                        .last_rate_sample
                        .is_some_and(|(t0, _)| now_ms >= t0 + 1500)
                {
                    // The env reports, but its tick has not moved for 1.5 s: it steps nothing.
                    self.rate = 0.0;
                }
            }
            Record::Learner(l) => {
                let stats = Some(LearnerStats {
                    updates: l.updates,
                    env_steps: l.env_steps,
                    policy_version: l.policy_version,
                    td_loss: l.td_loss,
                    mean_q: l.mean_q,
                    updates_per_s: l.updates_per_s,
                    sample_age: l.sample_age,
                });
                match l.node {
                    LearnerNode::HighLearner => self.high_learner = stats,
                    LearnerNode::Learner => self.learner = stats,
                }
            }
            Record::Replay(r) => {
                self.replay = Some(ReplayStats {
                    inserts: r.inserts,
                    samples: r.samples,
                    size: r.size,
                    inserts_per_s: r.inserts_per_s,
                    samples_per_s: r.samples_per_s,
                    actor_blocked: r.actor_blocked,
                    high_size: r.high_size,
                });
            }
        }
    }

    fn task_of(&self, e: &EpisodeRec) -> String {
        match self.skill_names.get(e.task_skill as usize) {
            Some(name) if e.task_skill != messages::NO_SKILL => name.to_string(),
            _ => self.task.clone(),
        }
    }

    pub fn snapshot(&self, run: &str, nodes: Vec<NodeEntry>, last_change_ms: u64) -> Snapshot {
        // Heard within the last 10 s: a node gone longer than that is not listed.
        let now = messages::unix_ms();
        let recent = |t: u64| now.saturating_sub(t) <= 10_000;
        let silent = |t: u64| now.saturating_sub(t) as f64 / 1000.0;
        // Only a run split over hosts (a bridge on every host) hears other hosts' nodes, and
        // there each node but the bridge runs on one host alone: a heartbeat under the name of
        // a node of this host, from another pid, is that node's before a restart or a swap.
        let split = nodes.iter().any(|n| n.name == "bridge");
        let remote_nodes = self
            .heard
            .iter()
            .filter(|((name, pid), (t, _))| {
                split
                    && recent(*t)
                    && !nodes
                        .iter()
                        .any(|n| n.name == *name && (n.pid == *pid || n.name != "bridge"))
            })
            .map(|((name, pid), (t, _))| RemoteNode {
                name: name.to_string(),
                pid: *pid,
                silent_s: silent(*t),
            })
            .collect();
        let bridges = self
            .heard
            .values()
            .filter(|(t, _)| recent(*t))
            .filter_map(|(t, b)| {
                b.clone().map(|b| BridgeStats {
                    silent_s: silent(*t),
                    ..b
                })
            })
            .collect();
        // A silent env (the launcher's heartbeat watch) steps nothing: its last rate is stale.
        let env_silent = nodes
            .iter()
            .any(|n| n.name == "env" && n.silent_s.is_some());
        let recent: Vec<&EpisodeRec> = self
            .episodes
            .iter()
            .filter(|e| e.start_ms > last_change_ms)
            .collect();
        let window: Vec<&EpisodeRec> = recent[recent.len().saturating_sub(WINDOW)..].to_vec();
        let mut by_order: BTreeMap<String, Vec<&EpisodeRec>> = BTreeMap::new();
        let mut by_task: BTreeMap<String, Vec<&EpisodeRec>> = BTreeMap::new();
        for e in &window {
            by_order.entry(order_label(e.order)).or_default().push(e);
            by_task.entry(self.task_of(e)).or_default().push(e);
        }
        Snapshot {
            run: run.into(),
            running: true,
            task: self.task.clone(),
            nodes,
            // A monitor that read only the file's tail has seen fewer records than the env ended.
            episodes: self
                .total_episodes
                .max((self.env_episodes_base + self.env_reported.1) as usize),
            env_steps: self.env_steps,
            env_steps_per_s: if env_silent { 0.0 } else { self.rate },
            tick: self.tick,
            tick_p50_us: self.tick_us.0,
            tick_p99_us: self.tick_us.1,
            actors_held: self.actors_held,
            window: Stats::of(window.iter().copied()),
            by_task: by_task
                .into_iter()
                .map(|(k, v)| (k, Stats::of(v.into_iter())))
                .collect(),
            by_order: by_order
                .into_iter()
                .map(|(k, v)| (k, Stats::of(v.into_iter())))
                .collect(),
            dropped: {
                let mut d = self.dropped.clone();
                if self.bad_records > 0 {
                    d.insert(
                        "metrics".into(),
                        Dropped {
                            invalid: self.bad_records,
                            ..Default::default()
                        },
                    );
                }
                d
            },
            last_change_ms,
            // Unknown (0) when the history was read only in part.
            episode_records_missed: if self.partial_history {
                0
            } else {
                self.env_reported.1.saturating_sub(
                    self.received
                        .get(&self.env_reported.0)
                        .copied()
                        .unwrap_or(0),
                )
            },
            arm: None,
            learner: self.learner.clone(),
            high_learner: self.high_learner.clone(),
            replay: self.replay.clone(),
            remote_nodes,
            bridges,
        }
    }
}

/// One line of training progress: env steps against the budget, episodes, recent success,
/// the learner's loss, Q and speed.
pub fn progress_line(s: &Snapshot, budget: u64) -> String {
    let learner = s.learner.as_ref().or(s.high_learner.as_ref());
    let steps = learner.map_or(s.env_steps, |l| l.env_steps.max(s.env_steps));
    let pct = if budget > 0 {
        format!(" ({:.0}%)", 100.0 * steps as f64 / budget as f64)
    } else {
        String::new()
    };
    let mut line = format!(
        "{steps} env steps{pct}, {:.0}/s, {} episodes, success {:.2}, return {:.2} (last {})",
        s.env_steps_per_s,
        s.episodes,
        s.window.success_rate,
        s.window.return_mean,
        s.window.episodes
    );
    for (name, l) in [("", &s.learner), ("high level ", &s.high_learner)] {
        if let Some(l) = l {
            line += &format!(
                ", {name}{} updates ({:.0}/s), td loss {:.5}, mean Q {:.3}",
                l.updates, l.updates_per_s, l.td_loss, l.mean_q
            );
        }
    }
    if let Some(r) = &s.replay {
        line += &format!(
            ", replay {} (actors held {:.0}%)",
            r.size,
            100.0 * s.actors_held.unwrap_or(r.actor_blocked)
        );
        if r.high_size > 0 {
            line += &format!(", high-level table {}", r.high_size);
        }
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;
    use messages::NodeRecord;

    fn env_record(pid: u32, tick: u64, steps: u64) -> Record {
        Record::Node(NodeRecord {
            pid,
            tick,
            ticks: steps,
            stale: 0,
            invalid: 0,
            foreign: 0,
            detail: NodeDetail::Env {
                episodes: 0,
                tick_p50_us: 0,
                tick_p99_us: 0,
            },
        })
    }

    /// A restarted env counts its steps and ticks from 0 again: the total goes on from the old
    /// process's last count and the rate comes from the new one's records at once; an env whose
    /// tick stops moving steps nothing.
    #[test]
    fn env_steps_and_rate_across_a_restart_and_a_stall() {
        let mut a = Aggregator::new("both", sim::Domain::Placement);
        a.add(&env_record(10, 100, 1000), 0);
        a.add(&env_record(10, 200, 2000), 1000);
        assert_eq!((a.env_steps, a.rate), (2000, 1000.0));
        a.add(&env_record(11, 5, 50), 2000);
        assert_eq!(
            a.env_steps, 2050,
            "the new process's steps add to the old one's"
        );
        a.add(&env_record(11, 105, 1050), 3000);
        assert_eq!(
            (a.env_steps, a.rate),
            (3050, 1000.0),
            "the rate of the new process, without waiting for its tick to pass the old one's"
        );
        a.add(&env_record(11, 105, 1050), 4000);
        a.add(&env_record(11, 105, 1050), 4600);
        assert_eq!(a.rate, 0.0, "no tick for 1.6 s");
    }

    /// After a swap or a restart the old process's heartbeats are still recent: on one host they
    /// are this host's past, never a node "on another host"; split over hosts, the other hosts'
    /// nodes are listed and this host's old ones are not.
    #[test]
    fn an_old_pid_of_a_local_node_is_not_taken_for_a_remote_one() {
        let entry = |name: &str, pid| NodeEntry {
            name: name.into(),
            pid,
            alive: true,
            restarts: 0,
            silent_s: None,
        };
        let mut a = Aggregator::new("both", sim::Domain::Placement);
        let now = messages::unix_ms();
        a.add(&env_record(10, 100, 1000), now);
        a.add(&env_record(11, 5, 50), now);
        let executor = Record::Node(NodeRecord {
            pid: 12,
            tick: 1,
            ticks: 1,
            stale: 0,
            invalid: 0,
            foreign: 0,
            detail: NodeDetail::Executor {
                timed_out: 0,
                policy_version: 0,
                held_us: 0,
                without_policy: 0,
            },
        });
        a.add(&executor, now);
        assert_eq!(a.snapshot("x", vec![entry("env", 11)], 0).remote_nodes, []);
        let split = a.snapshot("x", vec![entry("env", 11), entry("bridge", 20)], 0);
        assert_eq!(
            split
                .remote_nodes
                .iter()
                .map(|n| (n.name.as_str(), n.pid))
                .collect::<Vec<_>>(),
            [("executor", 12)]
        );
    }
}
