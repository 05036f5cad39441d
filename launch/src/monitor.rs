//! The monitor: what runs and how it does. The launcher feeds every metric record into an
//! `Aggregator` and writes its snapshot to `runs/<RUN>/status.json` a few times a second;
//! `sos monitor` attaches to a run by name and reads it, so attaching or detaching changes
//! nothing in the run.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use messages::{Metric, C_FOREIGN, C_INVALID, C_STALE, C_TICKS, METRIC_EPISODE, METRIC_LEARNER, METRIC_NODE, METRIC_REPLAY, NODE_ENV, NODE_NAMES};
use serde::Serialize;

use crate::runs::{self, NodeEntry};

/// The monitor's window: the last this many episodes that started after the newest swap or restart.
pub const WINDOW: usize = 50;

#[derive(Clone, Copy, Debug)]
struct EpisodeRec {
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
        Stats { episodes: n, success_rate: s as f64 / d, return_mean: r / d }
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
    pub task: String,
    pub nodes: Vec<NodeEntry>,
    pub episodes: usize,
    pub env_steps: u64,
    pub env_steps_per_s: f64,
    pub tick: u64,
    /// Env tick round trip over the last second (µs).
    pub tick_p50_us: u32,
    pub tick_p99_us: u32,
    pub window: Stats,
    pub by_task: BTreeMap<String, Stats>,
    pub by_order: BTreeMap<String, Stats>,
    pub dropped: BTreeMap<String, Dropped>,
    pub last_change_ms: u64,
    /// The training arm this node set runs (training runs only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arm: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub learner: Option<LearnerStats>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replay: Option<ReplayStats>,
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
}

pub struct Aggregator {
    task: String,
    skill_names: &'static [&'static str],
    learner: Option<LearnerStats>,
    replay: Option<ReplayStats>,
    episodes: VecDeque<EpisodeRec>,
    total_episodes: usize,
    env_steps: u64,
    rate: f64,
    last_rate_sample: Option<(u64, u64)>,
    tick: u64,
    tick_us: (u32, u32),
    dropped: BTreeMap<String, Dropped>,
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
        Aggregator { task: task.into(), skill_names: domain.skill_names(), learner: None, replay: None, episodes: VecDeque::new(), total_episodes: 0, env_steps: 0, rate: 0.0, last_rate_sample: None, tick: 0, tick_us: (0, 0), dropped: BTreeMap::new() }
    }

    pub fn add(&mut self, m: &Metric) {
        match m.kind {
            METRIC_EPISODE => {
                self.total_episodes += 1;
                self.episodes.push_back(EpisodeRec { start_ms: m.start_unix_ms, ret: m.ret, success: m.success != 0, order: m.order, task_skill: m.counters[0] as u8 });
                if self.episodes.len() > 20_000 {
                    self.episodes.pop_front();
                }
            }
            METRIC_NODE => {
                let name = NODE_NAMES.get(m.node as usize).copied().unwrap_or("?");
                self.dropped.insert(name.into(), Dropped { stale: m.counters[C_STALE], invalid: m.counters[C_INVALID], foreign: m.counters[C_FOREIGN] });
                if m.node == NODE_ENV {
                    let now = messages::unix_ms();
                    let steps = m.counters[C_TICKS];
                    if let Some((t0, s0)) = self.last_rate_sample {
                        if now > t0 && steps >= s0 {
                            self.rate = (steps - s0) as f64 * 1000.0 / (now - t0) as f64;
                        }
                    }
                    self.last_rate_sample = Some((now, steps));
                    self.env_steps = steps;
                    self.tick = m.tick;
                    if m.tick_p50_us > 0 {
                        self.tick_us = (m.tick_p50_us, m.tick_p99_us);
                    }
                }
            }
            METRIC_LEARNER => {
                self.learner = Some(LearnerStats { updates: m.counters[0], env_steps: m.counters[1], policy_version: m.counters[2], td_loss: m.values[0], mean_q: m.values[1], updates_per_s: m.values[2], sample_age: m.values[3] });
            }
            METRIC_REPLAY => {
                self.replay = Some(ReplayStats { inserts: m.counters[0], samples: m.counters[1], size: m.counters[2], inserts_per_s: m.values[0], samples_per_s: m.values[1], actor_blocked: m.values[2] });
            }
            _ => {}
        }
    }

    fn task_of(&self, e: &EpisodeRec) -> String {
        match self.skill_names.get(e.task_skill as usize) {
            Some(name) if e.task_skill != messages::NO_SKILL => name.to_string(),
            _ => self.task.clone(),
        }
    }

    pub fn snapshot(&self, run: &str, nodes: Vec<NodeEntry>, last_change_ms: u64) -> Snapshot {
        let recent: Vec<&EpisodeRec> = self.episodes.iter().filter(|e| e.start_ms > last_change_ms).collect();
        let window: Vec<&EpisodeRec> = recent[recent.len().saturating_sub(WINDOW)..].to_vec();
        let mut by_order: BTreeMap<String, Vec<&EpisodeRec>> = BTreeMap::new();
        let mut by_task: BTreeMap<String, Vec<&EpisodeRec>> = BTreeMap::new();
        for e in &window {
            by_order.entry(order_label(e.order)).or_default().push(e);
            by_task.entry(self.task_of(e)).or_default().push(e);
        }
        Snapshot {
            run: run.into(),
            task: self.task.clone(),
            nodes,
            episodes: self.total_episodes,
            env_steps: self.env_steps,
            env_steps_per_s: self.rate,
            tick: self.tick,
            tick_p50_us: self.tick_us.0,
            tick_p99_us: self.tick_us.1,
            window: Stats::of(window.iter().copied()),
            by_task: by_task.into_iter().map(|(k, v)| (k, Stats::of(v.into_iter()))).collect(),
            by_order: by_order.into_iter().map(|(k, v)| (k, Stats::of(v.into_iter()))).collect(),
            dropped: self.dropped.clone(),
            last_change_ms,
            arm: None,
            learner: self.learner.clone(),
            replay: self.replay.clone(),
        }
    }
}

/// One line of training progress: env steps against the budget, episodes, recent success,
/// the learner's loss, Q and speed.
pub fn progress_line(s: &Snapshot, budget: u64) -> String {
    let steps = s.learner.as_ref().map_or(s.env_steps, |l| l.env_steps.max(s.env_steps));
    let pct = if budget > 0 { format!(" ({:.0}%)", 100.0 * steps as f64 / budget as f64) } else { String::new() };
    let mut line = format!("{steps} env steps{pct}, {:.0}/s, {} episodes, success {:.2} (last {})", s.env_steps_per_s, s.episodes, s.window.success_rate, s.window.episodes);
    if let Some(l) = &s.learner {
        line += &format!(", {} updates ({:.0}/s), td loss {:.5}, mean Q {:.3}", l.updates, l.updates_per_s, l.td_loss, l.mean_q);
    }
    if let Some(r) = &s.replay {
        line += &format!(", replay {} (actors held {:.0}%)", r.size, 100.0 * r.actor_blocked);
    }
    line
}

/// `sos monitor`: one JSON snapshot (`--once --json`), or a live view refreshed every second.
pub fn monitor(run: &str, once: bool, json: bool) -> Result<()> {
    let state = runs::live_state(run)?;
    let path = runs::run_dir(run).join("status.json");
    loop {
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let mut v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{} is not a snapshot", path.display()))?;
        if let Ok(s) = runs::live_state(run) {
            v["nodes"] = serde_json::to_value(&s.nodes)?;
        } else if !once {
            println!("run {run} has ended");
            return Ok(());
        }
        if json {
            println!("{}", serde_json::to_string(&v)?);
        } else {
            print_view(&v);
        }
        if once {
            return Ok(());
        }
        std::thread::sleep(Duration::from_secs(1));
        if !runs::pid_alive(state.launcher_pid) {
            bail!("run {run} has ended");
        }
    }
}

fn print_view(v: &serde_json::Value) {
    let f = |x: &serde_json::Value| x.as_f64().unwrap_or(0.0);
    println!(
        "run {}  task {}  tick {}  env steps {} ({:.0}/s)  episodes {}",
        v["run"].as_str().unwrap_or("?"),
        v["task"].as_str().unwrap_or("?"),
        v["tick"],
        v["env_steps"],
        f(&v["env_steps_per_s"]),
        v["episodes"]
    );
    for n in v["nodes"].as_array().into_iter().flatten() {
        println!("  {:<9} pid {:<8} {}  restarts {}", n["name"].as_str().unwrap_or("?"), n["pid"], if n["alive"] == true { "alive" } else { "DEAD " }, n["restarts"]);
    }
    let w = &v["window"];
    println!("  window (last {} episodes since the newest swap/restart): success {:.1}%  return {:.3}", w["episodes"], 100.0 * f(&w["success_rate"]), f(&w["return_mean"]));
    for (order, s) in v["by_order"].as_object().into_iter().flatten() {
        println!("    order {order:<4} {} episodes  success {:.1}%  return {:.3}", s["episodes"], 100.0 * f(&s["success_rate"]), f(&s["return_mean"]));
    }
    if v["by_task"].as_object().is_some_and(|t| t.len() > 1) {
        for (task, s) in v["by_task"].as_object().into_iter().flatten() {
            println!("    task {task:<10} {} episodes  success {:.1}%  return {:.3}", s["episodes"], 100.0 * f(&s["success_rate"]), f(&s["return_mean"]));
        }
    }
    if let Some(arm) = v["arm"].as_str() {
        println!("  training arm {arm}");
    }
    let l = &v["learner"];
    if l.is_object() {
        println!("  learner: {} updates ({:.0}/s), policy v{}, td loss {:.5}, mean Q {:.3}, sample age {:.0} inserts", l["updates"], f(&l["updates_per_s"]), l["policy_version"], f(&l["td_loss"]), f(&l["mean_q"]), f(&l["sample_age"]));
    }
    let r = &v["replay"];
    if r.is_object() {
        println!("  replay: {} transitions, {:.0} inserts/s, {:.0} samples/s, actors held {:.0}% of the time", r["size"], f(&r["inserts_per_s"]), f(&r["samples_per_s"]), 100.0 * f(&r["actor_blocked"]));
    }
    println!();
}
